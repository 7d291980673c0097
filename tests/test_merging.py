import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from lerobot_egox import layout
from lerobot_egox.egox_meta import UNRECORDED_SOURCE
from lerobot_egox.errors import EgoXDataError
from lerobot_egox.merging import merge_datasets
from lerobot_egox.scripts.merge import EXIT_INTERRUPTED
from lerobot_egox.scripts.merge import main as merge_main
from lerobot_egox.synthetic import write_synthetic_dataset
from lerobot_egox.validation import validate_dataset

VIDEO_FILE = f"videos/{layout.IMAGE_KEY}/chunk-000/file-000.mp4"
STARTUP_TIMEOUT_S = 120  # importing torch and LeRobot in a fresh interpreter on a loaded 2-core machine


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """Two small EgoX datasets: z1 alone, and locoman plus z1."""
    base = tmp_path_factory.mktemp("inputs")
    a = write_synthetic_dataset(base / "a", embodiments=("z1",), episodes=1, frames=10, seed=1)
    b = write_synthetic_dataset(base / "b", embodiments=("locoman", "z1"), episodes=1, frames=12, seed=2)
    return a, b


def test_merge_keeps_egox_meta_and_validates(inputs, tmp_path):
    a, b = inputs
    assert merge_main(["--roots", str(a), str(b), "--out", str(tmp_path / "m")]) == 0
    meta = json.loads((tmp_path / "m" / layout.EGOX_META_FILE).read_text())
    assert meta["episodes"] == {"z1": {"episodes": 2, "frames": 22}, "locoman": {"episodes": 1, "frames": 12}}
    assert sorted(meta["embodiments"]) == ["locoman", "z1"] and len(meta["sources"]) == 2
    assert validate_dataset(tmp_path / "m") == []


def test_merge_derives_what_stock_tools_drop_from_an_input(inputs, tmp_path):
    """An input without meta/egox.json and per-embodiment statistics (as lerobot-edit-dataset split leaves it)."""
    a, b = inputs
    stripped = shutil.copytree(b, tmp_path / "stripped")
    (stripped / layout.EGOX_META_FILE).unlink()
    stats_path = stripped / "meta" / "stats.json"
    stats_path.write_text(json.dumps({k: v for k, v in json.loads(stats_path.read_text()).items() if "@" not in k}))
    assert merge_main(["--roots", str(a), str(stripped), "--out", str(tmp_path / "m")]) == 0
    meta = json.loads((tmp_path / "m" / layout.EGOX_META_FILE).read_text())
    assert meta["episodes"] == {"z1": {"episodes": 2, "frames": 22}, "locoman": {"episodes": 1, "frames": 12}}
    a_sources = json.loads((a / layout.EGOX_META_FILE).read_text())["sources"]
    assert meta["sources"] == [*a_sources, UNRECORDED_SOURCE]
    assert validate_dataset(tmp_path / "m") == []


def test_merge_refuses_mixed_image_sizes_and_leaves_nothing(inputs, tmp_path):
    a, _ = inputs
    b = write_synthetic_dataset(tmp_path / "b48", episodes=1, frames=5, image_size=(48, 48))
    with pytest.raises(EgoXDataError, match=r"image sizes differ .* is \[32, 32\], .*b48 is \[48, 48\]"):
        merge_datasets([a, b], tmp_path / "m")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b48"]


def _broken_copy(inputs, tmp_path, damage):
    root = tmp_path / "broken"
    shutil.copytree(inputs[1], root)
    damage(root)
    return root


@pytest.mark.parametrize(
    ("damage", "reason"),
    [
        (lambda root: (root / "meta" / "tasks.parquet").unlink(), "meta/tasks.parquet: missing"),
        (lambda root: (root / VIDEO_FILE).write_bytes(b""), "video empty"),
        (lambda root: shutil.rmtree(root / "meta"), "not a LeRobotDataset v3.0 root"),
    ],
    ids=["tasks-missing", "video-empty", "not-a-dataset"],
)
def test_a_bad_input_is_one_line_naming_the_dataset(inputs, tmp_path, capsys, damage, reason):
    broken = _broken_copy(inputs, tmp_path, damage)
    out = tmp_path / "m"
    assert merge_main(["--roots", str(inputs[0]), str(broken), "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith(f"egox-merge: error: file {broken}: not a valid EgoX dataset")
    assert reason in err and f"egox-validate --root {broken}" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["broken"], "nothing may be left under or beside --out"


def test_an_existing_out_or_an_unwritable_parent_is_one_line(inputs, tmp_path, capsys):
    (tmp_path / "m").mkdir()
    assert merge_main(["--roots", *map(str, inputs), "--out", str(tmp_path / "m")]) == 1
    assert (
        capsys.readouterr().err.strip()
        == f"egox-merge: error: file {tmp_path / 'm'}: already exists; merge into a new directory"
    )
    (tmp_path / "a_file").write_text("")
    assert merge_main(["--roots", *map(str, inputs), "--out", str(tmp_path / "a_file" / "m")]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("egox-merge: error:") and "a_file" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file", "m"] and not any((tmp_path / "m").iterdir())


# egox-merge whose LeRobot aggregation is followed by a Ctrl-C of its own, while the merged dataset is complete in
# its staging directory and not yet published: the interruption lands there on every run, however loaded the machine.
INTERRUPTED_MERGE = """
import os, signal, sys
from pathlib import Path
from lerobot.datasets import aggregate
from lerobot_egox.scripts.merge import main

aggregate_datasets = aggregate.aggregate_datasets

def aggregate_then_ctrl_c(*args, aggr_root, **kwargs):
    aggregate_datasets(*args, aggr_root=aggr_root, **kwargs)
    print("staged:", Path(aggr_root).is_dir() and any(Path(aggr_root).iterdir()), file=sys.stderr, flush=True)
    os.kill(os.getpid(), signal.SIGINT)

aggregate.aggregate_datasets = aggregate_then_ctrl_c
sys.exit(main(sys.argv[1:]))
"""


def test_an_interrupted_merge_leaves_nothing(inputs, tmp_path):
    out = tmp_path / "m"
    env = dict(
        os.environ, PYTHONPATH=os.pathsep.join([str(Path(__file__).parents[1]), os.environ.get("PYTHONPATH", "")])
    )
    command = [sys.executable, "-c", INTERRUPTED_MERGE, "--roots", *map(str, inputs), "--out", str(out)]
    merge = subprocess.run(command, env=env, capture_output=True, text=True, timeout=STARTUP_TIMEOUT_S)
    err = merge.stderr
    assert "staged: True" in err, err
    assert merge.returncode == EXIT_INTERRUPTED, err
    assert err.strip().splitlines()[-1] == f"egox-merge: interrupted; nothing was written to {out}"
    assert "Traceback" not in err
    assert not list(tmp_path.iterdir()), "the staging directory must be removed"

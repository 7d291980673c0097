"""Stock ``lerobot-edit-dataset`` outputs of EgoX datasets (LeRobot's own tool, run through its Python entry): what
they drop, what egox-validate says about it, how ``egox-validate --repair`` and ``egox-merge`` restore it, and MXT+
training on the result through ``lerobot-train``."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from lerobot_egox import layout
from lerobot_egox.commands import lerobot_train_command
from lerobot_egox.egox_meta import UNRECORDED_SOURCE
from lerobot_egox.embodiments import embodiment_by_id
from lerobot_egox.scripts.merge import main as merge_main
from lerobot_egox.scripts.validate import main as validate_main
from lerobot_egox.statistics import embodiments_in_stats
from lerobot_egox.synthetic import write_synthetic_dataset
from lerobot_egox.validation import validate_dataset

REPO_ID = "local/xarm7_g1"  # two_embodiment_dataset: episodes 0-1 xarm7, 2-3 g1
PER_EMBODIMENT_KEYS = (layout.STATE_KEY, layout.ACTION_KEY, layout.STATE_MASK_KEY, layout.ACTION_MASK_KEY)
TRAIN_TIMEOUT_S = 600


def stock_edit(operation, **paths: str) -> None:
    """``lerobot-edit-dataset`` with ``operation``, through the entry its console script calls."""
    from lerobot.scripts.lerobot_edit_dataset import EditDatasetConfig, edit_dataset

    edit_dataset(EditDatasetConfig(operation=operation, **paths))


@pytest.fixture(scope="module")
def stock_outputs(two_embodiment_dataset, tmp_path_factory) -> dict[str, Path]:
    """The stock tool's delete_episodes, split and merge outputs of EgoX datasets (never modified by the tests)."""
    from lerobot.scripts.lerobot_edit_dataset import DeleteEpisodesConfig, MergeConfig, SplitConfig

    base = tmp_path_factory.mktemp("stock")
    src = str(two_embodiment_dataset)
    z1 = write_synthetic_dataset(base / "z1", embodiments=("z1",), episodes=1, frames=20, seed=3)
    stock_edit(
        DeleteEpisodesConfig(episode_indices=[0]),
        repo_id=REPO_ID,
        root=src,
        new_repo_id="local/deleted",
        new_root=str(base / "deleted"),
    )
    stock_edit(SplitConfig(splits={"train": [0, 2], "val": [1, 3]}), repo_id=REPO_ID, root=src, new_root=str(base))
    complete = MergeConfig(repo_ids=[REPO_ID, "local/z1"], roots=[src, str(z1)])
    stock_edit(complete, new_repo_id="local/merged", new_root=str(base / "merged"))
    with_split = MergeConfig(repo_ids=[REPO_ID, "local/val"], roots=[src, str(base / "val")])
    stock_edit(with_split, new_repo_id="local/merged_split", new_root=str(base / "merged_split"))
    names = ("deleted", "train", "val", "merged", "merged_split")
    return {name: base / name for name in names}


def copy_of(root: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(root, tmp_path / root.name))


def stats_of(root: Path) -> dict:
    return json.loads((root / "meta" / "stats.json").read_text())


def frames_by_embodiment(root: Path) -> dict[str, dict[str, np.ndarray]]:
    """Per embodiment name: its rows' episode indices and stored state, read straight from the data files."""
    tables = [pq.read_table(path) for path in sorted((root / "data").glob("*/*.parquet"))]
    table = pa.concat_tables(tables)
    ids = table.column(layout.EMBODIMENT_ID_KEY).to_numpy().reshape(-1)
    episodes = table.column("episode_index").to_numpy()
    state = np.stack(table.column(layout.STATE_KEY).to_numpy(zero_copy_only=False))
    rows = {embodiment_by_id(int(i)).name: ids == i for i in np.unique(ids)}
    return {name: {"episodes": episodes[mask], "state": state[mask]} for name, mask in rows.items()}


def test_stock_tools_drop_what_the_contract_derives(stock_outputs):
    """What LeRobot 0.6.1's tools keep: no output has meta/egox.json; delete_episodes and split drop every
    per-embodiment statistic; merge keeps them. (If a LeRobot upgrade changes this, the repair may become moot.)"""
    for name, root in stock_outputs.items():
        assert not (root / layout.EGOX_META_FILE).exists(), name
    for name in ("deleted", "train", "val"):
        assert embodiments_in_stats(stats_of(stock_outputs[name])) == [], name
    assert embodiments_in_stats(stats_of(stock_outputs["merged"])) == ["g1", "xarm7", "z1"]


def test_a_stock_merge_of_egox_datasets_conforms_as_it_is(stock_outputs):
    """The merged statistics are LeRobot's aggregation of the inputs' and equal those of the merged data; the
    missing meta/egox.json is derived from the data."""
    assert validate_dataset(stock_outputs["merged"]) == []


@pytest.mark.parametrize("name", ["deleted", "train", "merged_split"])
def test_every_message_about_a_loss_names_the_repair_command(stock_outputs, name, capsys):
    root = stock_outputs[name]
    violations = validate_dataset(root)
    command = f"egox-validate --root {root} --repair"
    assert violations and all(v.repairable and command in v.message for v in violations), violations
    fields = {v.field for v in violations}
    if name == "merged_split":  # the xarm7 entries count only the complete input's xarm7 episodes
        assert fields == {f"{key}@xarm7" for key in PER_EMBODIMENT_KEYS} | {f"{key}@g1" for key in PER_EMBODIMENT_KEYS}
        assert all("differ from those of the" in v.message and "'count'" in v.message for v in violations)
    else:
        assert fields == {f"{key}@{e}" for key in PER_EMBODIMENT_KEYS for e in ("g1", "xarm7")}
    assert validate_main(["--root", str(root)]) == 1
    assert capsys.readouterr().out.strip().splitlines()[-1] == f"every one is restored from the data by `{command}`"


@pytest.mark.parametrize("name", ["deleted", "train", "merged_split"])
def test_repair_restores_statistics_and_egox_meta_from_the_data(stock_outputs, name, tmp_path, capsys):
    root = copy_of(stock_outputs[name], tmp_path)
    assert validate_main(["--root", str(root), "--repair"]) == 0
    assert "conforms to the EgoX contract" in capsys.readouterr().out
    assert validate_dataset(root) == []
    frames = frames_by_embodiment(root)
    stats = stats_of(root)
    for embodiment, rows in frames.items():
        entry = stats[layout.embodiment_stats_key(layout.STATE_KEY, embodiment)]
        assert entry["count"] == [len(rows["state"])]
        assert np.allclose(entry["mean"], rows["state"].mean(axis=0), atol=1e-6)
        assert np.allclose(entry["std"], rows["state"].std(axis=0), atol=1e-5)
    meta = json.loads((root / layout.EGOX_META_FILE).read_text())
    assert meta["episodes"] == {
        e: {"episodes": len(np.unique(rows["episodes"])), "frames": len(rows["state"])} for e, rows in frames.items()
    }
    assert sorted(meta["embodiments"]) == sorted(frames) and meta["image_size"] == [32, 32]
    assert meta["sources"] == [UNRECORDED_SOURCE]


def test_repair_keeps_recorded_sources(two_embodiment_dataset, tmp_path):
    """A stale meta/egox.json (here: the original copied next to a stock split) is rewritten, its sources kept."""
    root = copy_of(two_embodiment_dataset, tmp_path)
    sources = json.loads((root / layout.EGOX_META_FILE).read_text())["sources"]
    stats = stats_of(root)
    stats.pop(f"{layout.ACTION_KEY}@g1")
    (root / "meta" / "stats.json").write_text(json.dumps(stats))
    assert validate_main(["--root", str(root), "--repair"]) == 0
    assert json.loads((root / layout.EGOX_META_FILE).read_text())["sources"] == sources
    assert f"{layout.ACTION_KEY}@g1" in stats_of(root)


def test_repair_refuses_what_it_cannot_fix_and_writes_nothing(stock_outputs, tmp_path, capsys):
    root = copy_of(stock_outputs["deleted"], tmp_path)
    path = next((root / "data").glob("*/*.parquet"))
    table = pq.read_table(path)
    state = np.stack(table.column(layout.STATE_KEY).to_numpy(zero_copy_only=False))
    state[3, 0] = np.nan
    column = pa.FixedSizeListArray.from_arrays(pa.array(state.reshape(-1), pa.float32()), layout.STATE.size)
    pq.write_table(table.set_column(table.column_names.index(layout.STATE_KEY), layout.STATE_KEY, column), path)
    before = {p: p.read_bytes() for p in (root / "meta").rglob("*") if p.is_file()}
    assert validate_main(["--root", str(root), "--repair"]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "not a valid EgoX dataset" in err and "non-finite value" in err, err
    assert {p: p.read_bytes() for p in (root / "meta").rglob("*") if p.is_file()} == before


def test_egox_merge_accepts_stock_outputs(stock_outputs, tmp_path):
    inputs = [stock_outputs[name] for name in ("deleted", "val", "merged_split")]
    out = tmp_path / "m"
    assert merge_main(["--roots", *map(str, inputs), "--out", str(out)]) == 0
    assert validate_dataset(out) == []
    meta = json.loads((out / layout.EGOX_META_FILE).read_text())
    # deleted: xarm7 ep 1, g1 eps 2-3; val: xarm7 ep 1, g1 ep 3; merged_split: all four and val's two again
    assert meta["episodes"] == {"xarm7": {"episodes": 5, "frames": 150}, "g1": {"episodes": 6, "frames": 180}}
    assert meta["sources"] == [UNRECORDED_SOURCE] * 3


@pytest.mark.slow
def test_mxt_plus_trains_on_a_stock_split_as_it_is_and_after_the_repair(stock_outputs, tmp_path):
    """lerobot-train trains MXT+ on the split as the stock tool leaves it (no per-embodiment statistics: the policy
    derives them from the data), and on it after the repair command."""
    root = copy_of(stock_outputs["train"], tmp_path)
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl"}

    def train(out: str) -> subprocess.CompletedProcess:
        command = lerobot_train_command(
            root, tmp_path / out, ["--policy.type=mxt_plus"], 2, 2, repo_id="local/train", num_workers=0, log_freq=1
        )
        return subprocess.run(command, capture_output=True, text=True, timeout=TRAIN_TIMEOUT_S, env=env)

    for out in ("as_is", "after"):
        if out == "after":
            assert validate_main(["--root", str(root), "--repair"]) == 0
        trained = train(out)
        assert trained.returncode == 0, (trained.stdout + trained.stderr)[-4000:]
        assert (tmp_path / out / "checkpoints" / "last" / "pretrained_model" / "model.safetensors").is_file()

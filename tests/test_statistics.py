import json
import subprocess
import sys

import numpy as np
import pyarrow.parquet as pq
import pytest

from lerobot_egox import layout
from lerobot_egox.statistics import embodiments_in_stats, valid_stats
from lerobot_egox.synthetic import write_synthetic_dataset


def frames_of(root):
    tables = [pq.read_table(p) for p in sorted((root / "data").glob("chunk-*/file-*.parquet"))]
    out = {}
    for key, size in ((layout.STATE_KEY, layout.STATE.size), (layout.STATE_MASK_KEY, layout.STATE.size)):
        out[key] = np.concatenate(
            [t.column(key).combine_chunks().flatten().to_numpy().reshape(-1, size) for t in tables]
        )
    out["id"] = np.concatenate([t.column(layout.EMBODIMENT_ID_KEY).to_numpy() for t in tables])
    return out


def numpy_valid_stats(values, mask):
    valid = mask > 0
    count = valid.sum(0)
    mean = np.where(count > 0, (values * valid).sum(0) / np.maximum(count, 1), 0.0)
    var = np.where(count > 0, ((values - mean) ** 2 * valid).sum(0) / np.maximum(count, 1), 1.0)
    return mean, np.sqrt(var), count


def load_stats(root):
    from lerobot.datasets.io_utils import load_stats as lerobot_load_stats

    return lerobot_load_stats(root)


def test_valid_stats_match_numpy_over_valid_entries(two_embodiment_dataset):
    stats = load_stats(two_embodiment_dataset)
    assert embodiments_in_stats(stats) == ["g1", "xarm7"]
    data = frames_of(two_embodiment_dataset)
    for name, emb_id in (("xarm7", 3), ("g1", 1)):
        rows = data["id"] == emb_id
        mean, std, count = numpy_valid_stats(data[layout.STATE_KEY][rows], data[layout.STATE_MASK_KEY][rows])
        got = valid_stats(stats, layout.STATE_KEY, name)
        valid = count > 0
        assert np.allclose(got["mean"][valid], mean[valid], atol=1e-4)
        assert np.allclose(got["std"][valid], np.maximum(std[valid], 1e-6), atol=1e-4)
        assert np.array_equal(got["valid_count"], count)
        assert np.all(got["mean"][~valid] == 0) and np.all(got["std"][~valid] == 1)


def test_missing_embodiment_statistics_say_what_to_do(two_embodiment_dataset):
    with pytest.raises(KeyError, match="has them for"):
        valid_stats(load_stats(two_embodiment_dataset), layout.STATE_KEY, "z1")


@pytest.mark.xdist_group("lerobot_cli")
def test_statistics_survive_lerobot_merge_exactly(tmp_path):
    """Merge three datasets (two share an embodiment) with the stock CLI and compare against the raw frames."""
    roots = [
        write_synthetic_dataset(
            tmp_path / "a", embodiments=("xarm7",), episodes=1, frames=20, image_size=(32, 32), seed=3
        ),
        write_synthetic_dataset(
            tmp_path / "b", embodiments=("human",), episodes=1, frames=25, image_size=(32, 32), seed=4
        ),
        write_synthetic_dataset(
            tmp_path / "c", embodiments=("xarm7",), episodes=2, frames=15, image_size=(32, 32), seed=5
        ),
    ]
    merged = tmp_path / "merged"
    cmd = [
        sys.executable.replace("python", "lerobot-edit-dataset"),
        "--new_repo_id=local/merged",
        f"--new_root={merged}",
        "--operation.type=merge",
        "--operation.repo_ids=['local/a', 'local/b', 'local/c']",
        f"--operation.roots=['{roots[0]}', '{roots[1]}', '{roots[2]}']",
    ]
    subprocess.run(cmd, check=True, capture_output=True)
    stats = load_stats(merged)
    data = frames_of(merged)
    assert embodiments_in_stats(stats) == ["human", "xarm7"]
    for name, emb_id in (("xarm7", 3), ("human", 0)):
        rows = data["id"] == emb_id
        mean, std, count = numpy_valid_stats(data[layout.STATE_KEY][rows], data[layout.STATE_MASK_KEY][rows])
        got = valid_stats(stats, layout.STATE_KEY, name)
        valid = count > 0
        assert np.allclose(got["mean"][valid], mean[valid], atol=1e-4)
        assert np.allclose(got["std"][valid], np.maximum(std[valid], 1e-6), atol=1e-4)
    assert json.loads((merged / "meta" / "info.json").read_text())["total_episodes"] == 4

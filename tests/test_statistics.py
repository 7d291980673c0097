import json
import subprocess
import sys

import numpy as np
import pyarrow.parquet as pq
import pytest

from lerobot_egox import layout
from lerobot_egox.embodiments import get_embodiment
from lerobot_egox.statistics import MIN_STD, embodiments_in_stats, frame_count, valid_stats
from lerobot_egox.synthetic import write_synthetic_dataset


def frames_of(root):
    tables = [pq.read_table(p) for p in sorted((root / "data").glob("chunk-*/file-*.parquet"))]
    out = {}
    for key, size in (
        (layout.STATE_KEY, layout.STATE.size),
        (layout.STATE_MASK_KEY, layout.STATE.size),
        (layout.ACTION_KEY, layout.ACTION.size),
        (layout.ACTION_MASK_KEY, layout.ACTION.size),
    ):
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


def assert_valid_stats_match_frames(root, embodiments):
    """The stored per-embodiment statistics equal valid-only statistics computed from the raw frames."""
    stats, data = load_stats(root), frames_of(root)
    assert embodiments_in_stats(stats) == sorted(embodiments)
    for name in embodiments:
        rows = data["id"] == get_embodiment(name).id
        for key, mask_key in ((layout.STATE_KEY, layout.STATE_MASK_KEY), (layout.ACTION_KEY, layout.ACTION_MASK_KEY)):
            mean, std, count = numpy_valid_stats(data[key][rows], data[mask_key][rows])
            got = valid_stats(stats, key, name)
            valid = count > 0
            assert np.allclose(got["mean"][valid], mean[valid], atol=1e-4)
            assert np.allclose(got["std"][valid], np.maximum(std[valid], MIN_STD), atol=1e-4)
            assert np.array_equal(got["valid_count"], count)
            assert np.all(got["mean"][~valid] == 0) and np.all(got["std"][~valid] == 1)


def test_valid_stats_match_numpy_over_valid_entries(two_embodiment_dataset):
    assert_valid_stats_match_frames(two_embodiment_dataset, ["xarm7", "g1"])


def test_near_constant_dimensions_are_not_blown_up():
    """A dimension that barely moves (a fixed camera's body pose, a rigid tool's keypoints) normalises with the
    1 cm / 0.01 rad floor, so a deviation of 1e-4 at evaluation stays a small input, not a 100-sigma one."""
    frames, dims = 50, 3
    rng = np.random.default_rng(0)
    values = np.stack([np.zeros(frames), 1.0 + 3e-6 * rng.standard_normal(frames), rng.normal(0, 0.2, frames)], 1)
    mean, std = values.mean(0), values.std(0)
    stats = {
        layout.embodiment_stats_key(layout.STATE_KEY, "z1"): {"mean": mean, "std": std, "count": np.array([frames])},
        layout.embodiment_stats_key(layout.STATE_MASK_KEY, "z1"): {
            "mean": np.ones(dims),
            "std": np.zeros(dims),
            "count": np.array([frames]),
        },
    }
    for key in ("min", "max"):
        for entry in stats.values():
            entry[key] = np.zeros(dims)
    got = valid_stats(stats, layout.STATE_KEY, "z1")
    assert MIN_STD == 1e-2
    assert np.allclose(got["std"][:2], MIN_STD) and got["std"][2] == pytest.approx(std[2], rel=1e-5)
    deviation = (values[0] + 1e-4 - got["mean"]) / got["std"]
    assert np.all(np.abs(deviation[:2]) < 0.05)
    assert frame_count(stats, "z1") == frames


def test_missing_embodiment_statistics_say_what_to_do(two_embodiment_dataset):
    with pytest.raises(KeyError, match="has them for"):
        valid_stats(load_stats(two_embodiment_dataset), layout.STATE_KEY, "z1")


@pytest.mark.xdist_group("lerobot_cli")
def test_statistics_survive_lerobot_merge_exactly(tmp_path):
    """Merge three datasets (two share an embodiment, one has hands dropping out) with the stock CLI."""
    roots = [
        write_synthetic_dataset(tmp_path / "a", embodiments=("human",), episodes=1, frames=20, seed=3, dropout=0.3),
        write_synthetic_dataset(tmp_path / "b", embodiments=("xarm7",), episodes=1, frames=25, seed=4),
        write_synthetic_dataset(tmp_path / "c", embodiments=("human",), episodes=2, frames=15, seed=5, dropout=0.1),
    ]
    data = frames_of(roots[0])
    assert 0 < data[layout.STATE_MASK_KEY][:, layout.STATE.offsets["left_ee_pose"]].mean() < 1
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
    assert_valid_stats_match_frames(merged, ["human", "xarm7"])
    assert json.loads((merged / "meta" / "info.json").read_text())["total_episodes"] == 4

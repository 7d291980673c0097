"""The column-view dataset reader gives exactly LeRobot's own items, and is installed only where verified."""

from __future__ import annotations

import pickle
import subprocess
import sys
from pathlib import Path

import pyarrow as pa
import pytest
import torch
from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
from lerobot.datasets.dataset_reader import DatasetReader
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.datasets.io_utils import hf_transform_to_torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import make_policy_config

from lerobot_egox import fast_delta_query, layout, lerobot_versions
from lerobot_egox.synthetic import write_synthetic_dataset

REPO_ID = "local/xarm7_g1"


@pytest.fixture
def stock_reader_first():
    """Tests start with LeRobot's reader and leave the package's installation as they found it."""
    was_installed = fast_delta_query.is_installed()
    fast_delta_query.uninstall()
    yield
    if was_installed:
        assert fast_delta_query.install()
    else:
        fast_delta_query.uninstall()


@pytest.fixture(scope="module")
def image_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The two embodiments with PNG images in the parquet files instead of video."""
    root = tmp_path_factory.mktemp("datasets") / "xarm7_g1_png"
    return write_synthetic_dataset(root, embodiments=("xarm7", "g1"), episodes=2, frames=30, seed=2, use_videos=False)


def _delta_timestamps(policy_type: str, root: Path) -> dict[str, list[float]]:
    kwargs = {"pretrained_backbone_weights": None} if policy_type == "act" else {}
    config = make_policy_config(policy_type, device="cpu", push_to_hub=False, **kwargs)
    return resolve_delta_timestamps(config, LeRobotDatasetMetadata(REPO_ID, root=root))


def _datasets(root: Path, **kwargs) -> tuple[LeRobotDataset, LeRobotDataset]:
    """The same dataset read by LeRobot's reader and by the column-view reader."""
    stock = LeRobotDataset(REPO_ID, root=root, **kwargs)
    assert fast_delta_query.install()
    fast = LeRobotDataset(REPO_ID, root=root, **kwargs)
    assert type(stock.reader) is DatasetReader
    assert type(fast.reader) is fast_delta_query.ColumnViewDatasetReader
    return stock, fast


def _assert_same_item(expected: dict, actual: dict, idx: int) -> None:
    assert actual.keys() == expected.keys(), f"item {idx}"
    for key, value in expected.items():
        if isinstance(value, torch.Tensor):
            assert actual[key].dtype == value.dtype, f"item {idx} {key}"
            assert torch.equal(actual[key], value), f"item {idx} {key}"
        else:
            assert actual[key] == value, f"item {idx} {key}"


def _assert_same_items(stock: LeRobotDataset, fast: LeRobotDataset) -> None:
    assert len(fast) == len(stock)
    for idx in range(len(stock)):
        _assert_same_item(stock[idx], fast[idx], idx)


def _padded_keys(dataset: LeRobotDataset) -> set[str]:
    """The ``*_is_pad`` keys that mark at least one padded step somewhere in the dataset."""
    return {k for idx in range(len(dataset)) for k, v in dataset[idx].items() if k.endswith("_is_pad") and v.any()}


@pytest.mark.parametrize("policy_type", ["mxt_plus", "act"])
def test_items_equal_lerobot_on_video_dataset(two_embodiment_dataset, stock_reader_first, policy_type):
    delta_timestamps = _delta_timestamps(policy_type, two_embodiment_dataset)
    stock, fast = _datasets(two_embodiment_dataset, delta_timestamps=delta_timestamps, return_uint8=True)
    _assert_same_items(stock, fast)
    # the inputs reach past every episode end, for the future observations (MXT+) and the action chunk (both)
    expected_padded = {f"{key}_is_pad" for key in delta_timestamps if len(delta_timestamps[key]) > 1}
    assert _padded_keys(stock) == expected_padded
    assert (policy_type == "mxt_plus") == (f"{layout.IMAGE_KEY}_is_pad" in expected_padded)


def test_items_equal_lerobot_on_an_episode_subset(two_embodiment_dataset, stock_reader_first):
    delta_timestamps = _delta_timestamps("mxt_plus", two_embodiment_dataset)
    stock, fast = _datasets(two_embodiment_dataset, episodes=[1, 2], delta_timestamps=delta_timestamps)
    assert stock.absolute_to_relative_idx is not None  # absolute frame indices differ from row positions
    _assert_same_items(stock, fast)


def test_items_equal_lerobot_on_a_table_with_an_indices_mapping(two_embodiment_dataset, stock_reader_first):
    """A table whose rows go through an indices mapping (``select``, ``shuffle``): here reversed, so a query that
    read the underlying rows directly would get other frames than LeRobot's."""
    delta_timestamps = _delta_timestamps("mxt_plus", two_embodiment_dataset)
    stock, fast = _datasets(two_embodiment_dataset, delta_timestamps=delta_timestamps, return_uint8=True)
    for dataset in (stock, fast):
        table = dataset.reader.hf_dataset
        dataset.reader.hf_dataset = table.select(range(len(table) - 1, -1, -1))
        assert dataset.reader.hf_dataset._indices is not None
    _assert_same_items(stock, fast)


def test_items_equal_lerobot_on_image_dataset(image_dataset, stock_reader_first):
    delta_timestamps = _delta_timestamps("mxt_plus", image_dataset)
    stock, fast = _datasets(image_dataset, delta_timestamps=delta_timestamps)
    assert stock.meta.video_keys == [] and stock.meta.image_keys == [layout.IMAGE_KEY]
    _assert_same_items(stock, fast)


def test_items_equal_lerobot_without_delta_timestamps(two_embodiment_dataset, stock_reader_first):
    stock, fast = _datasets(two_embodiment_dataset)
    _assert_same_items(stock, fast)


def _action_plus_frame_index(batch: dict) -> dict:
    """A transform that reads two columns at once, which single-column views cannot reproduce."""
    batch = hf_transform_to_torch(batch)
    if "frame_index" in batch and layout.ACTION_KEY in batch:
        batch[layout.ACTION_KEY] = [a + f for a, f in zip(batch[layout.ACTION_KEY], batch["frame_index"], strict=True)]
    return batch


def test_another_transform_is_queried_as_lerobot_does(two_embodiment_dataset, stock_reader_first):
    stock, fast = _datasets(two_embodiment_dataset, delta_timestamps=_delta_timestamps("act", two_embodiment_dataset))
    for dataset in (stock, fast):
        dataset.hf_dataset.set_transform(_action_plus_frame_index)
    _assert_same_items(stock, fast)
    # and back to LeRobot's transform: the views are rebuilt for it
    for dataset in (stock, fast):
        dataset.hf_dataset.set_transform(hf_transform_to_torch)
    _assert_same_items(stock, fast)


NUMERIC_COLUMNS = {
    "float32": pa.array([0.1, -2.5, 3e-8], pa.float32()),
    "float64": pa.array([0.1, -2.5, 1e-300]),  # converted to float32 by torch.tensor, rounding as it does
    "int32": pa.array([1, -7, 2**31 - 1], pa.int32()),
    "uint8": pa.array([0, 7, 255], pa.uint8()),
    "bool": pa.array([True, False, True]),
    "fixed_size_list_float32": pa.array([[0.1, 0.2], [0.3, 0.4], [-1.0, 2.0]], pa.list_(pa.float32(), 2)),
    "fixed_size_list_float64": pa.array([[0.1, 0.2], [0.3, 0.4], [-1.0, 2.0]], pa.list_(pa.float64(), 2)),
    "fixed_size_list_int16": pa.array([[1, 2], [3, 4], [5, -6]], pa.list_(pa.int16(), 2)),
    "two_chunks_with_an_offset": pa.chunked_array(
        [
            pa.array([[9.0], [0.5]], pa.list_(pa.float32(), 1)).slice(1),
            pa.array([[1.5], [2.5]], pa.list_(pa.float32(), 1)),
        ]
    ),
}
OTHER_COLUMNS = {
    "string": pa.array(["a", "b"]),
    "variable_length_list": pa.array([[0.1], [0.2, 0.3]], pa.list_(pa.float32())),
    "null_row": pa.array([1.0, None], pa.float32()),
    "null_value": pa.array([[1.0], [None]], pa.list_(pa.float32(), 1)),
    "nested_list": pa.array([[[1.0]], [[2.0]]], pa.list_(pa.list_(pa.float32(), 1), 1)),
    "uint64": pa.array([1, 2], pa.uint64()),
}


@pytest.mark.parametrize("name", NUMERIC_COLUMNS)
def test_numeric_rows_equal_the_transforms_rows(name):
    """Read from arrow's buffers, the rows are what LeRobot's transform makes of their Python values, stacked."""
    table = pa.table({"x": NUMERIC_COLUMNS[name]})
    expected = torch.stack(hf_transform_to_torch({"x": table.column("x").to_pylist()})["x"])
    rows = fast_delta_query.numeric_rows(table, "x")
    assert rows.dtype == expected.dtype and rows.shape == expected.shape
    assert torch.equal(rows, expected)


def test_the_reader_reads_every_numeric_delta_column_from_arrow(
    two_embodiment_dataset, stock_reader_first, monkeypatch
):
    """The arrow path is the one taken: items equal to LeRobot's through the transform would hide its loss."""
    delta_timestamps = _delta_timestamps("mxt_plus", two_embodiment_dataset)
    _, fast = _datasets(two_embodiment_dataset, delta_timestamps=delta_timestamps)
    read, real = [], fast_delta_query.numeric_rows

    def counted(table, key):
        rows = real(table, key)
        read.append((key, rows is not None))
        return rows

    monkeypatch.setattr(fast_delta_query, "numeric_rows", counted)
    fast[3]
    asked = {key for key in delta_timestamps if key not in fast.meta.video_keys} | {"timestamp"}
    assert {key for key, from_arrow in read if from_arrow} == asked


@pytest.mark.parametrize("name", OTHER_COLUMNS)
def test_other_columns_keep_the_transforms_path(name):
    assert fast_delta_query.numeric_rows(pa.table({"x": OTHER_COLUMNS[name]}), "x") is None


def test_spawned_worker_unpickles_the_column_view_reader(two_embodiment_dataset, stock_reader_first):
    """A DataLoader worker started with spawn (lerobot-train's default) imports nothing of this package itself."""
    delta_timestamps = _delta_timestamps("mxt_plus", two_embodiment_dataset)
    stock, fast = _datasets(two_embodiment_dataset, delta_timestamps=delta_timestamps)
    fast[0]  # fills the view cache, which is not pickled
    script = (
        "import pickle, sys\n"
        "assert 'lerobot_egox' not in sys.modules\n"
        "dataset = pickle.load(sys.stdin.buffer)\n"
        "print(type(dataset.reader).__module__, type(dataset.reader).__name__)\n"
        "sys.stdout.flush()\n"
        "pickle.dump([dataset[i] for i in (0, 29, 30)], sys.stdout.buffer)\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", script], input=pickle.dumps(fast), capture_output=True, timeout=300, check=False
    )
    assert result.returncode == 0, result.stderr.decode()[-3000:]
    header, _, payload = result.stdout.partition(b"\n")
    assert header.decode() == "lerobot_egox.fast_delta_query ColumnViewDatasetReader"
    for idx, item in zip((0, 29, 30), pickle.loads(payload), strict=True):
        _assert_same_item(stock[idx], item, idx)


@pytest.mark.parametrize(("lerobot_version", "installed"), [("0.6.1", True), ("0.6.3", True), ("0.7.0", False)])
def test_installed_only_on_verified_lerobot_versions(stock_reader_first, monkeypatch, lerobot_version, installed):
    monkeypatch.setattr(lerobot_versions, "version", lambda _: lerobot_version)
    assert fast_delta_query.install() is installed
    assert fast_delta_query.is_installed() is installed


def test_stock_reader_kept_on_request(stock_reader_first, monkeypatch):
    monkeypatch.setenv(fast_delta_query.STOCK_READER_ENV, "1")
    assert not fast_delta_query.install()
    assert not fast_delta_query.is_installed()


def test_another_replacement_reader_is_kept(stock_reader_first, monkeypatch):
    from lerobot.datasets import lerobot_dataset

    class OtherReader(DatasetReader):
        pass

    monkeypatch.setattr(lerobot_dataset, "DatasetReader", OtherReader)
    assert not fast_delta_query.install()
    assert lerobot_dataset.DatasetReader is OtherReader


def test_importing_the_package_installs_it():
    script = "import lerobot_egox; from lerobot_egox import fast_delta_query; print(fast_delta_query.is_installed())"
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300, check=False)
    assert result.returncode == 0, result.stderr[-3000:]
    assert result.stdout.strip() == "True"

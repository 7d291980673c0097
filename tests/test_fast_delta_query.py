"""The column-view dataset reader gives exactly LeRobot's own items, and is installed only where verified."""

from __future__ import annotations

import pickle
import subprocess
import sys
from pathlib import Path

import datasets
import pyarrow as pa
import pytest
import torch
from datasets.table import InMemoryTable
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
    fast[0]  # the reader's columns of the table before the swap are kept; they must not serve the new table
    for dataset in (stock, fast):
        table = dataset.reader.hf_dataset
        dataset.reader.hf_dataset = table.select(range(len(table) - 1, -1, -1))
        assert dataset.reader.hf_dataset._indices is not None
    _assert_same_items(stock, fast)


def _rechunked(table: datasets.Dataset, rows_per_chunk: int) -> datasets.Dataset:
    """``table`` with its arrow table cut into chunks of ``rows_per_chunk`` rows, LeRobot's transform set."""
    arrow = pa.Table.from_batches(table.data.table.to_batches(max_chunksize=rows_per_chunk))
    rechunked = datasets.Dataset(InMemoryTable(arrow), info=table.info.copy(), split=table.split)
    rechunked.set_transform(hf_transform_to_torch)
    return rechunked


def test_items_equal_lerobot_on_a_table_of_small_chunks(two_embodiment_dataset, stock_reader_first):
    """Chunks of 7 rows: action chunks and future frames cross chunk boundaries inside one query."""
    delta_timestamps = _delta_timestamps("mxt_plus", two_embodiment_dataset)
    stock, fast = _datasets(two_embodiment_dataset, delta_timestamps=delta_timestamps, return_uint8=True)
    for dataset in (stock, fast):
        dataset.reader.hf_dataset = _rechunked(dataset.reader.hf_dataset, 7)
    assert fast.reader.hf_dataset.data.column(layout.ACTION_KEY).num_chunks > 4
    _assert_same_items(stock, fast)
    assert all(isinstance(view, fast_delta_query.NumericColumn) for view in fast.reader._columns_for_format().values())


def test_a_transform_over_some_columns_is_queried_as_lerobot_does(two_embodiment_dataset, stock_reader_first):
    """LeRobot's transform on every column but the action: not the format that single columns stand in for (a
    numeric column read from the buffers would be a tensor), so LeRobot's own query answers, with its outcome."""
    stock, fast = _datasets(two_embodiment_dataset, delta_timestamps=_delta_timestamps("act", two_embodiment_dataset))
    outcomes = []
    for dataset in (stock, fast):
        others = [key for key in dataset.hf_dataset.column_names if key != layout.ACTION_KEY]
        dataset.hf_dataset.set_transform(hf_transform_to_torch, columns=others)
        try:
            outcomes.append(dataset[3])
        except Exception as error:
            outcomes.append(type(error))
    assert fast.reader._columns_for_format() is None
    if isinstance(outcomes[0], dict):
        _assert_same_item(outcomes[0], outcomes[1], 3)
    else:
        assert outcomes[1] is outcomes[0]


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
    "empty_int_list": pa.array([[], []], pa.list_(pa.int32(), 0)),  # the transform makes float tensors of them
    "empty_bool_list": pa.array([[], []], pa.list_(pa.bool_(), 0)),
}


def _transform_rows(column: pa.ChunkedArray | pa.Array, positions: list[int]) -> torch.Tensor:
    """What LeRobot's query makes of rows ``positions``: the transform's tensor of each row's Python value, stacked."""
    values = column.to_pylist()
    return torch.stack(hf_transform_to_torch({"x": [values[p] for p in positions]})["x"])


@pytest.mark.parametrize("name", NUMERIC_COLUMNS)
def test_numeric_rows_equal_the_transforms_rows(name):
    """Read from arrow's buffers, the rows are what LeRobot's transform makes of their Python values, stacked."""
    column = (
        pa.chunked_array(NUMERIC_COLUMNS[name])
        if isinstance(NUMERIC_COLUMNS[name], pa.Array)
        else NUMERIC_COLUMNS[name]
    )
    positions = [2, 0, 1, 1] if len(column) == 3 else [1, 0, 2]
    expected = _transform_rows(column, positions)
    rows = fast_delta_query.NumericColumn.of("x", column).rows(positions)
    assert rows.dtype == expected.dtype and rows.shape == expected.shape
    assert torch.equal(rows, expected)


def test_numeric_rows_gathered_across_chunks():
    """Chunks of other lengths, an empty one and a sliced one: each row is found in its own chunk, also in one
    query that spans several, and the result owns its memory (the chunks are read-only views of arrow's buffers)."""
    lengths = [3, 0, 5, 1, 4]
    rows = pa.array([[float(i), -float(i)] for i in range(1 + sum(lengths))], pa.list_(pa.float32(), 2)).slice(1)
    offsets = [sum(lengths[:i]) for i in range(len(lengths))]
    column = pa.chunked_array([rows.slice(o, n) for o, n in zip(offsets, lengths, strict=True)])
    numeric = fast_delta_query.NumericColumn.of("x", column)
    for positions in ([0], [2, 3], [3, 4, 5, 6, 7], [7, 8, 9, 12], [12, 0, 8, 3], list(range(len(column)))):
        gathered = numeric.rows(positions)
        assert torch.equal(gathered, _transform_rows(column, positions)), positions
    for positions in ([3, 4, 5], list(range(len(column)))):  # within one chunk, and spanning chunks
        gathered = numeric.rows(positions)
        gathered += 100  # writable, and not the table's memory
        assert torch.equal(numeric.rows(positions), _transform_rows(column, positions))


@pytest.mark.parametrize("positions", [[-1], [13], [0, 13], []])
def test_numeric_rows_out_of_range_name_the_column(positions):
    """A position outside the table raises, naming the column: a negative one would otherwise index from a chunk's
    end."""
    chunks = [pa.array([1.0, 2.0, 3.0], pa.float32()), pa.array([], pa.float32()), pa.array([4.0] * 10, pa.float32())]
    numeric = fast_delta_query.NumericColumn.of("observation.state", pa.chunked_array(chunks))
    with pytest.raises(IndexError, match=r"column 'observation.state': the table has 13 rows"):
        numeric.rows(positions)


def test_numeric_rows_follow_the_default_dtype_of_each_call():
    """LeRobot's transform asks torch for its default dtype on every call; so does the buffer path."""
    column = pa.chunked_array([pa.array([0.1, 0.2], pa.float64())])
    numeric = fast_delta_query.NumericColumn.of("x", column)
    assert numeric.rows([0]).dtype == torch.float32
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        rows, expected = numeric.rows([0, 1]), _transform_rows(column, [0, 1])
    finally:
        torch.set_default_dtype(previous)
    assert rows.dtype == expected.dtype == torch.float64 and torch.equal(rows, expected)


@pytest.mark.parametrize("episodes", [None, [1, 2]])
def test_the_reader_reads_every_numeric_delta_column_from_arrow(
    two_embodiment_dataset, stock_reader_first, monkeypatch, episodes
):
    """The buffer path is the one taken: items equal to LeRobot's through the transform would hide its loss."""
    delta_timestamps = _delta_timestamps("mxt_plus", two_embodiment_dataset)
    _, fast = _datasets(two_embodiment_dataset, episodes=episodes, delta_timestamps=delta_timestamps)
    read, real = [], fast_delta_query.NumericColumn.of

    def counted(name, column):
        numeric = real(name, column)
        read.append(numeric is not None)
        return numeric

    monkeypatch.setattr(fast_delta_query.NumericColumn, "of", staticmethod(counted))
    fast[3]
    asked = {key for key in delta_timestamps if key not in fast.meta.video_keys} | {"timestamp"}
    assert len(read) == len(asked) and all(read)
    views = fast.reader._columns_for_format()
    assert set(views) == asked
    assert all(isinstance(view, fast_delta_query.NumericColumn) for view in views.values())


@pytest.mark.parametrize("name", OTHER_COLUMNS)
def test_other_columns_keep_the_transforms_path(name):
    assert fast_delta_query.NumericColumn.of("x", pa.chunked_array([OTHER_COLUMNS[name]])) is None


class _CountingEpisodes:
    """``meta.episodes`` with its row reads counted."""

    def __init__(self, episodes) -> None:
        self.episodes, self.reads = episodes, 0

    def __len__(self) -> int:
        return len(self.episodes)

    def __getitem__(self, index):
        self.reads += 1
        return self.episodes[index]


def test_each_episode_row_is_read_once(two_embodiment_dataset, stock_reader_first):
    """LeRobot formats an episode's metadata row three times per item; the reader keeps LeRobot's own reads of it
    (bounds, video start time and path) and reads them again once ``meta.episodes`` is replaced."""
    delta_timestamps = _delta_timestamps("mxt_plus", two_embodiment_dataset)
    stock, fast = _datasets(two_embodiment_dataset, delta_timestamps=delta_timestamps, return_uint8=True)
    counting = _CountingEpisodes(fast.meta.episodes)
    fast.meta.episodes = counting
    _assert_same_items(stock, fast)
    reads_per_episode = 1 + len(fast.meta.video_keys)  # the row, and LeRobot's get_video_file_path
    assert counting.reads == reads_per_episode * fast.meta.total_episodes
    # a replaced table of episodes is read anew
    replaced = _CountingEpisodes(counting.episodes)
    fast.meta.episodes = replaced
    _assert_same_item(stock[0], fast[0], 0)
    assert replaced.reads == reads_per_episode


def test_the_copied_lerobot_methods_match_the_installed_lerobot():
    """The overrides that keep episode reads copy LeRobot 0.6.1's code; a LeRobot whose methods differ turns them
    off (and this test red, to copy the new code)."""
    assert fast_delta_query.EPISODE_READS_KEPT
    assert fast_delta_query._lerobot_methods_are_as_copied()


def test_lerobot_methods_unlike_the_copies_run_as_lerobot_does(two_embodiment_dataset, stock_reader_first, monkeypatch):
    monkeypatch.setattr(fast_delta_query, "EPISODE_READS_KEPT", False)
    delta_timestamps = _delta_timestamps("mxt_plus", two_embodiment_dataset)
    stock, fast = _datasets(two_embodiment_dataset, delta_timestamps=delta_timestamps, return_uint8=True)
    counting = _CountingEpisodes(fast.meta.episodes)
    fast.meta.episodes = counting
    _assert_same_items(stock, fast)
    assert counting.reads == 3 * len(fast)  # LeRobot's three reads per item


@pytest.mark.parametrize("case", ["depth", "two cameras"])
def test_depth_and_several_cameras_keep_lerobots_video_query(
    two_embodiment_dataset, stock_reader_first, monkeypatch, case
):
    _, fast = _datasets(two_embodiment_dataset, delta_timestamps=_delta_timestamps("mxt_plus", two_embodiment_dataset))
    lerobots = []
    monkeypatch.setattr(DatasetReader, "_query_videos", lambda self, query, ep_idx: lerobots.append(query) or {})
    query = {layout.IMAGE_KEY: [0.0]}
    if case == "depth":
        monkeypatch.setattr(type(fast.meta), "depth_keys", property(lambda meta: [layout.IMAGE_KEY]))
    else:
        query["observation.images.second"] = [0.0]
    assert fast.reader._query_videos(query, 0) == {}
    assert lerobots == [query]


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

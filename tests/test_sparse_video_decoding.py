"""Sparse pyav decoding returns exactly LeRobot's own frames and items, and is installed only where verified."""

from __future__ import annotations

import functools
import pickle
import random
import subprocess
import sys
from pathlib import Path

import av
import numpy as np
import pytest
import torch
from lerobot.configs.video import VideoEncoderConfig
from lerobot.datasets import dataset_reader
from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.datasets.video_utils import FrameTimestampError, decode_video_frames_pyav, encode_video_frames
from lerobot.policies.factory import make_policy_config
from PIL import Image

from lerobot_egox import decoded_frame_cache, fast_delta_query, lerobot_versions, sparse_video_decoding
from lerobot_egox.sparse_video_decoding import decode_video_frames_pyav_sparse

FPS = 15
FRAMES = 60
TOLERANCE_S = 1e-4  # LeRobot's default tolerance


@pytest.fixture(autouse=True)
def no_open_containers():
    """Every test opens its own containers: one kept open by an earlier test would hide what a test counts."""
    sparse_video_decoding.close_open_containers()
    yield
    sparse_video_decoding.close_open_containers()


def _encode_grey_video(tmp_path: Path, name: str, shade_step: int, gop: int = 2) -> Path:
    """A 32x32 AV1 video of ``FRAMES`` flat frames, frame ``i`` of grey level ``shade_step * i``."""
    folder = tmp_path / f"{name}_frames"
    folder.mkdir()
    for index in range(FRAMES):
        image = np.full((32, 32, 3), shade_step * index, dtype=np.uint8)
        Image.fromarray(image).save(folder / f"frame-{index:06d}.png")
    path = tmp_path / f"{name}.mp4"
    encode_video_frames(folder, path, FPS, VideoEncoderConfig(vcodec="libsvtav1", g=gop))
    return path


@pytest.fixture
def stock_decoder_first():
    """Tests start with LeRobot's decoding and leave the package's installation as they found it."""
    was_installed = sparse_video_decoding.is_installed()
    sparse_video_decoding.uninstall()
    yield
    if was_installed:
        assert sparse_video_decoding.install()
    else:
        sparse_video_decoding.uninstall()


@pytest.fixture(
    scope="module",
    params=[("libsvtav1", 2), ("libsvtav1", 12), ("h264", 7), ("hevc", 10)],
    ids=lambda p: f"{p[0]}-g{p[1]}",
)
def video(request, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A video written by LeRobot's encoder, each frame different (its grey level and a white square's place), with
    keyframes every ``g`` frames: LeRobot's default (AV1, 2), a longer AV1 GOP, H.264 (with B-frames: decode order is
    not presentation order) and HEVC (x265's open GOPs: after a seek the decoder drops the frames that precede a
    keyframe on screen but follow it in the file)."""
    vcodec, gop = request.param
    folder = tmp_path_factory.mktemp(f"frames_{vcodec}_{gop}")
    for index in range(FRAMES):
        image = np.full((32, 32, 3), (index * 37) % 200, dtype=np.uint8)
        row, column = divmod(index % 16, 4)
        image[8 * row : 8 * row + 8, 8 * column : 8 * column + 8] = 255
        Image.fromarray(image).save(folder / f"frame-{index:06d}.png")
    path = folder / "video.mp4"
    encode_video_frames(folder, path, FPS, VideoEncoderConfig(vcodec=vcodec, g=gop))
    with av.open(str(path)) as container:
        keyframes = [frame.key_frame for frame in container.decode(video=0)]
    assert len(keyframes) == FRAMES and FRAMES // gop <= sum(keyframes) <= FRAMES / 2  # x264 adds some at cuts
    return path


def _query_sets() -> list[tuple[list[float], float]]:
    """(timestamps, tolerance): MXT+'s offsets [0, 5, 10] and ACT's single frame from random starts, both ends of the
    video, the clamped repeats LeRobot queries next to an episode's end, unsorted queries, queries between frames
    (within LeRobot's tolerance, and beyond it with a tolerance of half a second, where a missing neighbour would
    give another frame instead of an error), before the first frame and past the last, and runs that cross several
    keyframes."""
    rng = random.Random(0)
    last = (FRAMES - 1) / FPS
    sets = [[(start + offset) / FPS for offset in (0, 5, 10)] for start in rng.sample(range(FRAMES - 10), 12)]
    sets += [[start / FPS] for start in rng.sample(range(FRAMES), 6)]
    sets += [[0.0], [last], [0.0, last], [last, last, last], [50 / FPS, last, last], [40 / FPS, 3 / FPS, 20 / FPS]]
    sets += [[(7 + 0.4e-4 * FPS) / FPS], [offset / FPS for offset in range(20, 50, 3)]]
    query_sets = [(timestamps, TOLERANCE_S) for timestamps in sets]
    between = [[(start + offset + 0.3) / FPS for offset in (0, 5, 10)] for start in rng.sample(range(FRAMES - 11), 12)]
    query_sets += [
        (timestamps, 0.5) for timestamps in [*between, [-0.2, 4 / FPS], [last + 0.2], [30.4 / FPS, last + 0.3]]
    ]
    return query_sets


def _outcome(decode, video: Path, timestamps: list[float], tolerance_s: float, return_uint8: bool):
    """The decoded tensor, or the type of the error raised."""
    try:
        return decode(video, timestamps, tolerance_s, return_uint8=return_uint8)
    except FrameTimestampError as error:
        return type(error)


@pytest.mark.parametrize("return_uint8", [True, False])
def test_frames_identical_to_lerobot_pyav(video: Path, return_uint8: bool):
    """The same frames, or the same error where LeRobot's own decoder raises (its first seek can land past an open-GOP
    keyframe's leading frames too)."""
    for timestamps, tolerance_s in _query_sets():
        expected = _outcome(decode_video_frames_pyav, video, timestamps, tolerance_s, return_uint8)
        actual = _outcome(decode_video_frames_pyav_sparse, video, timestamps, tolerance_s, return_uint8)
        if isinstance(expected, type):
            assert actual is expected, timestamps
        else:
            assert isinstance(actual, torch.Tensor) and actual.dtype == expected.dtype, timestamps
            assert torch.equal(actual, expected), timestamps
    # the frames differ from each other, so a wrong pick would show
    frames = decode_video_frames_pyav_sparse(video, [i / FPS for i in range(FRAMES)], TOLERANCE_S, return_uint8=True)
    assert all(not torch.equal(frames[i], frames[i + 1]) for i in range(FRAMES - 1))


def test_timestamp_between_frames_beyond_tolerance_raises_as_lerobot_does(video: Path):
    timestamps = [3 / FPS, 3.5 / FPS]
    with pytest.raises(FrameTimestampError):
        decode_video_frames_pyav(video, timestamps, TOLERANCE_S)
    with pytest.raises(FrameTimestampError, match="violate the tolerance"):
        decode_video_frames_pyav_sparse(video, timestamps, TOLERANCE_S)


def _delta_timestamps(policy_type: str, root: Path) -> dict[str, list[float]]:
    kwargs = {"pretrained_backbone_weights": None} if policy_type == "act" else {}
    config = make_policy_config(policy_type, device="cpu", push_to_hub=False, **kwargs)
    return resolve_delta_timestamps(config, LeRobotDatasetMetadata("local/xarm7_g1", root=root))


@pytest.mark.parametrize("policy_type", ["mxt_plus", "act"])
def test_dataset_items_identical_to_lerobot_decoding(two_embodiment_dataset, stock_decoder_first, policy_type):
    """Every item of a two-episode-per-embodiment dataset, delta timestamps clamped at both episode ends included."""
    delta_timestamps = _delta_timestamps(policy_type, two_embodiment_dataset)
    dataset = LeRobotDataset("local/xarm7_g1", root=two_embodiment_dataset, delta_timestamps=delta_timestamps)
    key = "observation.images.main"
    expected = [dataset[i][key] for i in range(len(dataset))]
    assert sparse_video_decoding.install()
    assert dataset_reader.decode_video_frames is sparse_video_decoding.decode_video_frames_sparse
    for i in range(len(dataset)):
        assert torch.equal(dataset[i][key], expected[i]), i


def test_other_backends_and_depth_go_to_lerobot(monkeypatch):
    calls = []
    monkeypatch.setattr(sparse_video_decoding, "decode_video_frames", lambda *args: calls.append(args) or "lerobot")
    sparse_calls = []

    def through_cache(path, timestamps, tolerance_s, decode):
        sparse_calls.append(decode)
        return torch.full((len(timestamps), 3, 2, 2), 51, dtype=torch.uint8)

    monkeypatch.setattr(sparse_video_decoding, "frames_through_cache", through_cache)
    assert sparse_video_decoding.decode_video_frames_sparse("v.mp4", [0.0], 1e-4, "torchcodec") == "lerobot"
    assert sparse_video_decoding.decode_video_frames_sparse("v.mp4", [0.0], 1e-4, "pyav", is_depth=True) == "lerobot"
    assert [call[3] for call in calls] == ["torchcodec", "pyav"]
    frames = sparse_video_decoding.decode_video_frames_sparse("v.mp4", [0.0], 1e-4, "pyav")
    assert frames.dtype == torch.float32 and torch.equal(frames, torch.full((1, 3, 2, 2), 0.2))
    assert sparse_calls == [sparse_video_decoding.decode_frames_uint8]


@pytest.mark.parametrize(("lerobot_version", "installed"), [("0.6.1", True), ("0.7.0", False)])
def test_installed_only_on_verified_lerobot_versions(stock_decoder_first, monkeypatch, lerobot_version, installed):
    monkeypatch.setattr(lerobot_versions, "version", lambda _: lerobot_version)
    assert sparse_video_decoding.install() is installed
    assert sparse_video_decoding.is_installed() is installed


def test_stock_decoder_kept_on_request(stock_decoder_first, monkeypatch):
    monkeypatch.setenv(sparse_video_decoding.STOCK_DECODER_ENV, "1")
    assert not sparse_video_decoding.install()
    assert not sparse_video_decoding.is_installed()


def test_another_replacement_decoder_is_kept(stock_decoder_first, monkeypatch):
    def other_decoder(*args, **kwargs):
        raise AssertionError("not called")

    monkeypatch.setattr(dataset_reader, "decode_video_frames", other_decoder)
    assert not sparse_video_decoding.install()
    assert dataset_reader.decode_video_frames is other_decoder


def test_spawned_worker_decodes_sparsely(two_embodiment_dataset):
    """A DataLoader worker started with spawn imports this package by unpickling the column-view reader."""
    assert fast_delta_query.is_installed() and sparse_video_decoding.is_installed()
    dataset = LeRobotDataset("local/xarm7_g1", root=two_embodiment_dataset)
    script = (
        "import pickle, sys\n"
        "assert 'lerobot_egox' not in sys.modules\n"
        "dataset = pickle.load(sys.stdin.buffer)\n"
        "from lerobot.datasets import dataset_reader\n"
        "print(dataset_reader.decode_video_frames.__module__, dataset_reader.decode_video_frames.__name__)\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", script], input=pickle.dumps(dataset), capture_output=True, timeout=300, check=False
    )
    assert result.returncode == 0, result.stderr.decode()[-3000:]
    assert result.stdout.decode().split() == ["lerobot_egox.sparse_video_decoding", "decode_video_frames_sparse"]


def test_decoder_runs_on_one_thread(video: Path, monkeypatch):
    streams, av_open = [], av.open

    def open_and_record(path):
        container = av_open(path)
        streams.append(container.streams.video[0])
        return container

    monkeypatch.setattr(sparse_video_decoding.av, "open", open_and_record)
    decode_video_frames_pyav_sparse(video, [0.0, 5 / FPS], TOLERANCE_S)
    assert [stream.codec_context.thread_count for stream in streams] == [sparse_video_decoding.DECODER_THREADS] == [1]


class _CountingFrame:
    """A decoded frame that counts its conversions to an array."""

    def __init__(self, frame: av.VideoFrame, counts: dict[str, int]) -> None:
        self._frame, self._counts = frame, counts

    def __getattr__(self, name: str):
        return getattr(self._frame, name)

    def to_ndarray(self, *args, **kwargs):
        self._counts["converted"] += 1
        return self._frame.to_ndarray(*args, **kwargs)


class _CountingContainer:
    """``av.open``'s container, counting the frames its decoders yield."""

    def __init__(self, container, counts: dict[str, int]) -> None:
        self._container, self._counts = container, counts

    def __getattr__(self, name: str):
        return getattr(self._container, name)

    def __enter__(self):
        self._container.__enter__()
        return self

    def __exit__(self, *exc):
        return self._container.__exit__(*exc)

    def decode(self, *args, **kwargs):
        for frame in self._container.decode(*args, **kwargs):
            self._counts["decoded"] += 1
            yield _CountingFrame(frame, self._counts)


def test_far_apart_timestamps_decode_few_frames_and_convert_only_the_returned_ones(monkeypatch, tmp_path):
    """Keyframes every 12 frames, three timestamps 25 frames apart: LeRobot decodes and converts every frame from the
    first to the last, the sparse decoder one run of at most a GOP per timestamp and converts three frames."""
    gop = 12
    path = _encode_grey_video(tmp_path, "video", shade_step=3, gop=gop)
    counts = {"decoded": 0, "converted": 0}
    real_open = av.open
    monkeypatch.setattr(av, "open", lambda *args, **kwargs: _CountingContainer(real_open(*args, **kwargs), counts))
    timestamps = [5 / FPS, 30 / FPS, 55 / FPS]

    def frames_used(decode) -> tuple[dict[str, int], torch.Tensor]:
        counts.update(decoded=0, converted=0)
        frames = decode(path, timestamps, TOLERANCE_S, return_uint8=True)
        return dict(counts), frames

    stock, stock_frames = frames_used(decode_video_frames_pyav)
    sparse, sparse_frames = frames_used(decode_video_frames_pyav_sparse)
    assert torch.equal(sparse_frames, stock_frames)
    assert stock == {"decoded": 56, "converted": 56}  # frames 0 (the keyframe before the first) to 55
    assert sparse["converted"] == len(timestamps)
    assert sparse["decoded"] <= len(timestamps) * gop


def _count_opens(monkeypatch) -> list[str]:
    opened, real_open = [], av.open

    def open_and_count(path, *args, **kwargs):
        opened.append(path)
        return real_open(path, *args, **kwargs)

    monkeypatch.setattr(av, "open", open_and_count)
    return opened


def test_a_container_is_opened_once_and_decodes_every_query_as_lerobot_does(video: Path, monkeypatch):
    expected = [_outcome(decode_video_frames_pyav, video, ts, tolerance_s, True) for ts, tolerance_s in _query_sets()]
    opened = _count_opens(monkeypatch)
    fallbacks = []  # open-GOP seeks that hand the call to LeRobot's decoder, which opens the file itself
    monkeypatch.setattr(
        sparse_video_decoding,
        "decode_video_frames_pyav",
        lambda *args, **kwargs: fallbacks.append(args) or decode_video_frames_pyav(*args, **kwargs),
    )
    for (timestamps, tolerance_s), frames in zip(_query_sets(), expected, strict=True):
        outcome = _outcome(decode_video_frames_pyav_sparse, video, timestamps, tolerance_s, True)
        if isinstance(frames, torch.Tensor):
            assert torch.equal(outcome, frames), timestamps
        else:
            assert outcome == frames, timestamps  # the same error type
    assert len(opened) == 1 + len(fallbacks) < len(expected)


def test_a_rewritten_video_is_opened_again(monkeypatch, tmp_path):
    """A file written again at the same path (a dataset re-recorded) is decoded from its new content."""
    first = _encode_grey_video(tmp_path, "first", shade_step=1)
    second = _encode_grey_video(tmp_path, "second", shade_step=4)
    path = tmp_path / "video.mp4"
    path.write_bytes(first.read_bytes())
    timestamps = [10 / FPS, 20 / FPS]
    before = decode_video_frames_pyav_sparse(path, timestamps, TOLERANCE_S, return_uint8=True)
    path.write_bytes(second.read_bytes())
    after = decode_video_frames_pyav_sparse(path, timestamps, TOLERANCE_S, return_uint8=True)
    assert torch.equal(after, decode_video_frames_pyav(second, timestamps, TOLERANCE_S, return_uint8=True))
    assert not torch.equal(after, before)


def test_only_the_latest_containers_stay_open(monkeypatch, tmp_path):
    source = _encode_grey_video(tmp_path, "source", shade_step=2)
    copies = [tmp_path / f"copy{index}.mp4" for index in range(3)]
    for copy in copies:
        copy.write_bytes(source.read_bytes())
    monkeypatch.setattr(sparse_video_decoding, "OPEN_CONTAINERS", 2)
    opened = _count_opens(monkeypatch)
    for copy in [*copies, copies[2], copies[0]]:
        decode_video_frames_pyav_sparse(copy, [0.0], TOLERANCE_S)
    # copy0 was pushed out by copy2 and is opened again; copy2 was still open
    assert opened == [str(copies[0]), str(copies[1]), str(copies[2]), str(copies[0])]
    assert [key[0] for key in sparse_video_decoding._open_containers.opened_keys()] == [str(copies[2]), str(copies[0])]


def test_a_container_whose_decoding_raised_is_not_kept(monkeypatch, tmp_path):
    path = _encode_grey_video(tmp_path, "video", shade_step=2)
    real_open = av.open

    closed = []

    class Broken(RuntimeError):
        pass

    class BrokenContainer:
        """A container whose seek fails (a damaged file) and that records its closing."""

        def __init__(self, container) -> None:
            self._container = container

        def __getattr__(self, name: str):
            return getattr(self._container, name)

        def seek(self, *args, **kwargs):
            raise Broken

        def close(self) -> None:
            closed.append(self)
            self._container.close()

    monkeypatch.setattr(av, "open", lambda *args, **kwargs: BrokenContainer(real_open(*args, **kwargs)))
    with pytest.raises(Broken):
        decode_video_frames_pyav_sparse(path, [0.0], TOLERANCE_S)
    assert len(closed) == 1 and not sparse_video_decoding._open_containers.opened_keys()
    monkeypatch.setattr(av, "open", real_open)
    frames = decode_video_frames_pyav_sparse(path, [1 / FPS], TOLERANCE_S, return_uint8=True)
    assert torch.equal(frames, decode_video_frames_pyav(path, [1 / FPS], TOLERANCE_S, return_uint8=True))


def _decode_in_forked_child(path: Path, timestamps: list[float], results) -> None:
    inherited = len(sparse_video_decoding._open_containers.opened_keys())
    frames = decode_video_frames_pyav_sparse(path, timestamps, TOLERANCE_S, return_uint8=True)
    results.put((inherited, frames.numpy()))


def test_a_forked_child_opens_its_own_containers(tmp_path):
    """A forked DataLoader worker must not read through the parent's open files, whose offsets the two share."""
    import multiprocessing

    path = _encode_grey_video(tmp_path, "video", shade_step=3)
    timestamps = [30 / FPS]
    decode_video_frames_pyav_sparse(path, [0.0], TOLERANCE_S)
    assert len(sparse_video_decoding._open_containers.opened_keys()) == 1
    context = multiprocessing.get_context("fork")
    results = context.Queue()
    child = context.Process(target=_decode_in_forked_child, args=(path, timestamps, results))
    child.start()
    inherited, frames = results.get(timeout=60)
    child.join(timeout=60)
    assert child.exitcode == 0 and inherited == 0
    expected = decode_video_frames_pyav(path, timestamps, TOLERANCE_S, return_uint8=True)
    assert torch.equal(torch.from_numpy(frames), expected)
    assert torch.equal(decode_video_frames_pyav_sparse(path, timestamps, TOLERANCE_S, return_uint8=True), expected)


def test_threads_decoding_one_video_at_once_each_get_lerobots_frames(tmp_path):
    """LeRobot decodes several cameras in threads: a container is never used by two threads at once."""
    import concurrent.futures

    path = _encode_grey_video(tmp_path, "video", shade_step=3)
    queries = [[index / FPS, (index + 5) / FPS] for index in range(0, 50, 2)]
    expected = [decode_video_frames_pyav(path, q, TOLERANCE_S, return_uint8=True) for q in queries]
    with concurrent.futures.ThreadPoolExecutor(max_workers=4) as pool:
        decoded = list(pool.map(lambda q: decode_video_frames_pyav_sparse(path, q, TOLERANCE_S, True), queries * 4))
    assert all(torch.equal(frames, expected[i % len(queries)]) for i, frames in enumerate(decoded))
    assert len(sparse_video_decoding._open_containers.opened_keys()) == 1  # the copies checked in together: one kept


@pytest.mark.parametrize("tolerance_s", [TOLERANCE_S, 0.5])
def test_frames_kept_by_the_cache_are_lerobots_whatever_the_call_order(video: Path, monkeypatch, tolerance_s):
    """Calls around frames 24 and 25, in both orders, each sequence through a fresh cache, on every codec of the
    fixture with HEVC listed among the closed-GOP codecs: every call gets LeRobot's own outcome. On the HEVC video a
    seek lands past an open-GOP keyframe there and the frames depend on the call's first timestamp, so only the seek
    checks keep the cache from serving another call's frame."""
    monkeypatch.setattr(sparse_video_decoding, "CLOSED_GOP_CODECS", frozenset({"av1", "h264", "hevc"}))
    sparse_through_cache = functools.partial(sparse_video_decoding.decode_video_frames_sparse, backend="pyav")
    cache = decoded_frame_cache.process_cache()
    for sequence in ([[0.0, 24 / FPS], [24 / FPS]], [[24 / FPS], [0.0, 24 / FPS]], [[25 / FPS], [0.0, 25 / FPS]]):
        cache.clear()
        for timestamps in sequence:
            expected = _outcome(decode_video_frames_pyav, video, timestamps, tolerance_s, True)
            actual = _outcome(sparse_through_cache, video, timestamps, tolerance_s, True)
            if isinstance(expected, type):
                assert actual is expected, (sequence, timestamps)
            else:
                assert torch.equal(actual, expected), (sequence, timestamps)
    cache.clear()

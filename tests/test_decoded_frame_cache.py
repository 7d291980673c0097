"""The decoded-frame cache returns exactly what decoding returns, decodes only what it lacks, and stays in budget."""

from __future__ import annotations

import concurrent.futures
import math
import multiprocessing
import random
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from lerobot.configs.video import VideoEncoderConfig
from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.datasets.video_utils import FrameTimestampError, decode_video_frames_pyav, encode_video_frames
from lerobot.policies.factory import make_policy_config
from PIL import Image

from lerobot_egox import decoded_frame_cache, sparse_video_decoding
from lerobot_egox.decoded_frame_cache import DecodedFrameCache, DecodedFrames, frames_through_cache

FPS = 15
FRAMES = 30
TOLERANCE_S = 1e-4  # LeRobot's default tolerance
FRAME_BYTES = 3 * 8 * 8
LOCK_HELD_S = 1.0


@pytest.fixture(autouse=True)
def empty_cache():
    """Every test starts with an empty process cache of the default budget and leaves one behind."""
    cache = decoded_frame_cache.process_cache()
    budget = cache.budget_bytes
    cache.clear()
    yield cache
    cache.clear()
    cache.budget_bytes = budget


def _encode_video(path: Path, shade_step: int, vcodec: str = "libsvtav1", gop: int = 2) -> Path:
    """A 32x32 video (by default LeRobot's encoding: AV1, a keyframe every 2 frames) of ``FRAMES`` flat frames,
    frame ``i`` of grey level ``shade_step * i``."""
    folder = path.parent / f"{path.stem}_frames"
    folder.mkdir()
    for index in range(FRAMES):
        image = np.full((32, 32, 3), shade_step * index, dtype=np.uint8)
        Image.fromarray(image).save(folder / f"frame-{index:06d}.png")
    encode_video_frames(folder, path, FPS, VideoEncoderConfig(vcodec=vcodec, g=gop))
    return path


@pytest.fixture
def video(tmp_path: Path) -> Path:
    return _encode_video(tmp_path / "video.mp4", shade_step=7)


class RecordingDecoder:
    """The sparse decoder (uint8), recording the timestamps of every call."""

    def __init__(self) -> None:
        self.calls: list[list[float]] = []

    def __call__(self, video_path: str, timestamps, tolerance_s: float) -> DecodedFrames:
        self.calls.append(list(timestamps))
        return sparse_video_decoding.decode_frames_uint8(video_path, timestamps, tolerance_s)


def _frame(value: int) -> torch.Tensor:
    return torch.full((3, 8, 8), value, dtype=torch.uint8)


def _key(index: int) -> tuple:
    return (("v.mp4", 1, 2, 3), index / FPS, TOLERANCE_S)


def test_only_the_missing_timestamps_are_decoded_and_every_call_returns_lerobots_frames(video: Path):
    decode = RecordingDecoder()
    queries = [[0, 5, 10], [5, 10, 15], [10, 15, 20], [20, 20, 3], [3, 0, 29]]
    for frames in queries:
        timestamps = [index / FPS for index in frames]
        expected = decode_video_frames_pyav(video, timestamps, TOLERANCE_S, return_uint8=True)
        assert torch.equal(frames_through_cache(str(video), timestamps, TOLERANCE_S, decode), expected), frames
    assert decode.calls == [[i / FPS for i in frames] for frames in ([0, 5, 10], [15], [20], [3], [29])]
    counts = decoded_frame_cache.process_cache().counts()
    assert (counts.hits, counts.misses, counts.frames) == (7, 7, 7)


def test_a_returned_batch_is_the_callers_own(video: Path):
    """Writing into a returned batch (a transform working in place) leaves the kept frames as they were."""
    decode = RecordingDecoder()
    timestamps = [2 / FPS, 4 / FPS]
    first = frames_through_cache(str(video), timestamps, TOLERANCE_S, decode)
    expected = first.clone()
    first.zero_()
    assert torch.equal(frames_through_cache(str(video), timestamps, TOLERANCE_S, decode), expected)
    assert len(decode.calls) == 1


def test_a_query_beyond_the_tolerance_raises_the_decoders_error_for_the_whole_call(video: Path):
    decode = RecordingDecoder()
    frames_through_cache(str(video), [3 / FPS], TOLERANCE_S, decode)
    with pytest.raises(FrameTimestampError, match=r"queried timestamps: tensor\(\[0\.2000, 0\.2333\]\)"):
        frames_through_cache(str(video), [3 / FPS, 3.5 / FPS], TOLERANCE_S, decode)
    assert decode.calls[-1] == [3 / FPS, 3.5 / FPS]
    assert decoded_frame_cache.process_cache().counts().frames == 1  # nothing kept from the failed call


def test_another_tolerance_is_another_query(video: Path):
    """A timestamp between frames gets a frame within half a second's tolerance but an error within LeRobot's."""
    between = 3.5 / FPS
    decode = RecordingDecoder()
    expected = decode_video_frames_pyav(video, [between], 0.5, return_uint8=True)
    assert torch.equal(frames_through_cache(str(video), [between], 0.5, decode), expected)
    with pytest.raises(FrameTimestampError):
        frames_through_cache(str(video), [between], TOLERANCE_S, decode)


def test_a_rewritten_video_is_decoded_again(tmp_path: Path):
    path = _encode_video(tmp_path / "video.mp4", shade_step=7)
    timestamps = [5 / FPS]
    before = frames_through_cache(str(path), timestamps, TOLERANCE_S, RecordingDecoder())
    rewritten = _encode_video(tmp_path / "other.mp4", shade_step=3)
    rewritten.replace(path)
    after = frames_through_cache(str(path), timestamps, TOLERANCE_S, RecordingDecoder())
    assert torch.equal(after, decode_video_frames_pyav(path, timestamps, TOLERANCE_S, return_uint8=True))
    assert not torch.equal(after, before)


def test_a_video_rewritten_in_place_is_decoded_again(tmp_path: Path):
    """The same file (same inode) with new contents of another size is a new video."""
    path = _encode_video(tmp_path / "video.mp4", shade_step=7)
    timestamps = [5 / FPS]
    before = frames_through_cache(str(path), timestamps, TOLERANCE_S, RecordingDecoder())
    other = _encode_video(tmp_path / "other.mp4", shade_step=3, gop=5)
    inode = path.stat().st_ino
    with open(path, "r+b") as file:
        file.truncate(0)
        file.write(other.read_bytes())
    assert path.stat().st_ino == inode and path.stat().st_size != before.numel()
    after = frames_through_cache(str(path), timestamps, TOLERANCE_S, RecordingDecoder())
    assert torch.equal(after, decode_video_frames_pyav(path, timestamps, TOLERANCE_S, return_uint8=True))
    assert not torch.equal(after, before)


def _outcome(decode, *args, **kwargs):
    """What ``decode`` returns, or the type of the error it raises."""
    try:
        return decode(*args, **kwargs)
    except FrameTimestampError as error:
        return type(error)


@pytest.mark.parametrize("tolerance_s", [TOLERANCE_S, 0.5])
def test_an_open_gop_video_is_never_served_from_the_cache(tmp_path: Path, tolerance_s: float):
    """x265's open GOPs: a seek that lands past a keyframe's leading frames makes a call's frames depend on its first
    timestamp (LeRobot's decoder then returns another frame, or raises), so a frame kept from one call would be
    wrong for another. HEVC is not among the closed-GOP codecs: every call gets exactly LeRobot's outcome, and the
    video is excluded from the cache. (The seek checks that exclude a listed codec's open-GOP file are pinned in
    ``test_sparse_video_decoding.py``, on a video where the seeks land past.)"""
    path = _encode_video(tmp_path / "video.mp4", shade_step=7, vcodec="hevc", gop=10)
    calls = [[24 / FPS], [0.0, 24 / FPS], [25 / FPS], [0.0, 25 / FPS], [24 / FPS, 28 / FPS], [3 / FPS, 24 / FPS]]
    calls += [[index / FPS] for index in range(FRAMES)] + [[0.0, index / FPS] for index in range(FRAMES)]
    for timestamps in calls:
        expected = _outcome(decode_video_frames_pyav, path, timestamps, tolerance_s, return_uint8=True)
        actual = _outcome(frames_through_cache, str(path), timestamps, tolerance_s, RecordingDecoder())
        if isinstance(expected, type):
            assert actual is expected, timestamps
        else:
            assert isinstance(actual, torch.Tensor) and torch.equal(actual, expected), timestamps
    cache = decoded_frame_cache.process_cache()
    assert cache.is_excluded(decoded_frame_cache.video_file_identity(str(path)))
    assert cache.counts().frames == 0


def test_a_closed_gop_video_is_kept(video: Path):
    frames_through_cache(str(video), [24 / FPS], TOLERANCE_S, RecordingDecoder())
    cache = decoded_frame_cache.process_cache()
    assert not cache.is_excluded(decoded_frame_cache.video_file_identity(str(video)))
    assert cache.counts().frames == 1


def test_the_least_recently_used_frames_go_first_and_the_budget_holds():
    cache = DecodedFrameCache(budget_bytes=3 * FRAME_BYTES)
    for index in range(3):
        cache.put(_key(index), _frame(index))
    assert cache.get(_key(0)) is not None  # 1 is now the least recently used
    cache.put(_key(3), _frame(3))
    assert cache.get(_key(1)) is None
    assert [int(cache.get(_key(i))[0, 0, 0]) for i in (0, 2, 3)] == [0, 2, 3]
    assert cache.counts().frame_bytes == 3 * FRAME_BYTES
    cache.put(_key(9), torch.zeros((10, 8, 8), dtype=torch.uint8))  # larger than the budget: not kept
    assert cache.get(_key(9)) is None and cache.counts().frames == 3
    cache.put(_key(0), _frame(5))  # replacing a frame counts its bytes once
    assert cache.counts().frame_bytes == 3 * FRAME_BYTES and int(cache.get(_key(0))[0, 0, 0]) == 5


def test_a_kept_frame_owns_its_memory():
    """A frame kept from a row of a decoded batch does not keep the whole batch alive, nor change with it."""
    batch = torch.stack([_frame(1), _frame(2)])
    cache = DecodedFrameCache(budget_bytes=10 * FRAME_BYTES)
    cache.put(_key(0), batch[1])
    batch.zero_()
    kept = cache.get(_key(0))
    assert int(kept[0, 0, 0]) == 2 and kept.untyped_storage().nbytes() == FRAME_BYTES


def test_only_uint8_frames_are_kept():
    with pytest.raises(TypeError, match="uint8"):
        DecodedFrameCache(budget_bytes=FRAME_BYTES).put(_key(0), torch.zeros((3, 8, 8)))


def test_budget_zero_decodes_every_call(video: Path, empty_cache):
    empty_cache.budget_bytes = 0
    decode = RecordingDecoder()
    for _ in range(2):
        frames_through_cache(str(video), [1 / FPS], TOLERANCE_S, decode)
    assert decode.calls == [[1 / FPS], [1 / FPS]]


@pytest.mark.parametrize(("value", "budget"), [(None, 1024 * 1024 * 1024), ("0", 0), ("2.5", 2621440)])
def test_budget_from_the_environment(monkeypatch, value, budget):
    if value is None:
        monkeypatch.delenv(decoded_frame_cache.BUDGET_ENV, raising=False)
    else:
        monkeypatch.setenv(decoded_frame_cache.BUDGET_ENV, value)
    assert decoded_frame_cache.budget_bytes_from_env() == budget


@pytest.mark.parametrize("value", ["lots", "-1", "nan"])
def test_a_bad_budget_names_the_variable(monkeypatch, value):
    monkeypatch.setenv(decoded_frame_cache.BUDGET_ENV, value)
    with pytest.raises(ValueError, match=decoded_frame_cache.BUDGET_ENV):
        decoded_frame_cache.budget_bytes_from_env()


@pytest.mark.parametrize("policy_type", ["mxt_plus", "act"])
def test_dataset_items_served_from_the_cache_are_lerobots(two_embodiment_dataset: Path, policy_type: str):
    """Every item of a dataset read twice, the second time from the cache alone, equals LeRobot's own decoding."""
    kwargs = {"pretrained_backbone_weights": None} if policy_type == "act" else {}
    config = make_policy_config(policy_type, device="cpu", push_to_hub=False, **kwargs)
    meta = LeRobotDatasetMetadata("local/xarm7_g1", root=two_embodiment_dataset)
    dataset = LeRobotDataset(
        "local/xarm7_g1",
        root=two_embodiment_dataset,
        delta_timestamps=resolve_delta_timestamps(config, meta),
        video_backend="pyav",
    )
    key = "observation.images.main"
    was_installed = sparse_video_decoding.is_installed()
    sparse_video_decoding.uninstall()
    try:
        expected = [dataset[i][key] for i in range(len(dataset))]
    finally:
        if was_installed:
            sparse_video_decoding.install()
    assert sparse_video_decoding.is_installed()
    cache = decoded_frame_cache.process_cache()
    for _ in range(2):
        for i in range(len(dataset)):
            assert torch.equal(dataset[i][key], expected[i]), i
    counts = cache.counts()
    assert counts.frames == len(dataset)  # every frame decoded once, and once only
    assert counts.misses == len(dataset)


def _get_in_forked_child(results) -> None:
    cache = decoded_frame_cache.process_cache()
    grandchild = multiprocessing.get_context("fork").Process(target=cache.get, args=(_key(0),))
    grandchild.start()  # the fork hooks work in a forked child too
    grandchild.join(timeout=30)
    results.put((cache.counts().frames, int(cache.get(_key(0))[0, 0, 0]), grandchild.exitcode))


def test_a_fork_waits_for_the_lock_and_the_child_keeps_its_parents_frames():
    """Forked while another thread holds the cache's lock, a DataLoader worker still gets a cache it can use: the
    fork waits for the lock (without that, the child's copy of the lock stays held and its first lookup hangs)."""
    cache = decoded_frame_cache.process_cache()
    cache.put(_key(0), _frame(4))
    held = threading.Event()

    def hold_the_lock():
        with cache._lock:
            held.set()
            time.sleep(LOCK_HELD_S)

    holder = threading.Thread(target=hold_the_lock)
    holder.start()
    held.wait(timeout=60)
    held_at = time.monotonic()
    context = multiprocessing.get_context("fork")
    results = context.Queue()
    child = context.Process(target=_get_in_forked_child, args=(results,))
    child.start()
    assert time.monotonic() - held_at >= LOCK_HELD_S * 0.9  # the fork waited for the holder
    holder.join()
    child.join(timeout=60)
    if child.is_alive():
        child.kill()
    assert child.exitcode == 0
    assert results.get(timeout=10) == (1, 4, 0)


def test_threads_putting_and_getting_at_once_keep_the_counts_and_the_frames_right():
    budget_frames = 50
    cache = DecodedFrameCache(budget_bytes=budget_frames * FRAME_BYTES)
    errors = []

    def work(seed: int) -> None:
        rng = random.Random(seed)
        for _ in range(3000):
            index = rng.randrange(200)
            if rng.random() < 0.5:
                cache.put(_key(index), _frame(index))
            else:
                frame = cache.get(_key(index))
                if frame is not None and int(frame[0, 0, 0]) != index:
                    errors.append((index, int(frame[0, 0, 0])))

    switch_interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # threads switch between almost every bytecode, as they would on many cores
    try:
        with concurrent.futures.ThreadPoolExecutor(max_workers=8) as pool:
            list(pool.map(work, range(8)))
    finally:
        sys.setswitchinterval(switch_interval)
    counts = cache.counts()
    assert errors == []
    assert counts.frames <= budget_frames
    assert counts.frame_bytes == counts.frames * FRAME_BYTES
    assert sum(len(slabs.free) for slabs in cache._slabs.values()) + counts.frames == sum(
        len(slabs.slabs) * slabs.slots_per_slab for slabs in cache._slabs.values()
    )
    slots = [place[1:] for place in cache._places.values()]
    assert len(slots) == len(set(slots))  # no two frames in one slot


def test_the_slabs_stay_within_the_budget_and_one_slab():
    """Pushing out frames frees their slots for the next ones: however many frames go through, the slabs hold at
    most the budget's frames and one slab more."""
    frame_shape = (3, 96, 96)
    frame_bytes = 3 * 96 * 96
    budget = 1000 * frame_bytes
    cache = DecodedFrameCache(budget_bytes=budget)
    for index in range(5000):
        cache.put(
            (("v.mp4", 1, 2, 3), index / FPS, TOLERANCE_S), torch.full(frame_shape, index % 251, dtype=torch.uint8)
        )
    counts = cache.counts()
    assert counts.frames == 1000 and counts.frame_bytes == budget
    assert budget <= counts.slab_bytes <= budget + decoded_frame_cache.SLAB_BYTES
    newest = cache.get((("v.mp4", 1, 2, 3), 4999 / FPS, TOLERANCE_S))
    assert int(newest[0, 0, 0]) == 4999 % 251


def test_a_shape_whose_frames_are_all_pushed_out_frees_its_slabs():
    """Two cameras of different sizes taking turns in a small budget: the slabs never outgrow the budget by more
    than one slab per shape."""
    small, large = (3, 32, 32), (3, 96, 96)
    budget = decoded_frame_cache.SLAB_BYTES
    cache = DecodedFrameCache(budget_bytes=budget)
    for turn in range(4):
        shape = small if turn % 2 else large
        for index in range(budget // math.prod(shape) + 10):  # fills the budget with this shape alone
            key = (("v.mp4", 1, 2, 3), turn * 100_000 + index / FPS, TOLERANCE_S)
            cache.put(key, torch.full(shape, turn, dtype=torch.uint8))
        assert set(cache._slabs) == {torch.Size(shape)}
        assert cache.counts().slab_bytes <= budget + decoded_frame_cache.SLAB_BYTES


def test_an_empty_frame_is_not_kept():
    cache = DecodedFrameCache(budget_bytes=FRAME_BYTES)
    cache.put(_key(0), torch.zeros((3, 0, 8), dtype=torch.uint8))
    assert cache.get(_key(0)) is None and cache.counts().frames == 0


def test_an_excluded_video_keeps_no_frame():
    cache = DecodedFrameCache(budget_bytes=10 * FRAME_BYTES)
    cache.put(_key(0), _frame(1))
    cache.exclude(_key(0)[0])
    cache.put(_key(1), _frame(2))
    assert cache.counts().frames == 0 and cache.get(_key(1)) is None

"""Item loading with the decoded-frame cache warm against the cache off, in one process.

``LeRobotDataset[i]`` with a policy's delta timestamps (MXT+ by default: frames at offsets [0, 5, 10]), for random
indices, in interleaved rounds: the cache off (``budget_bytes = 0``; the sparse decoder then decodes every frame) and
the cache warm (every frame of the dataset decoded once before the rounds, as a DataLoader worker's cache is after
about one pass over the data). Prints ms per item, the cache's frames and bytes, and the ratio. Run it on a collected
dataset: real video costs more to decode than the generated dataset's flat shades.

    .venv/bin/python benchmarks/bench_frame_cache.py --dataset DATASET_ROOT
    .venv/bin/python benchmarks/bench_frame_cache.py --dataset DATASET_ROOT --policy mxt --json out.json
    .venv/bin/python benchmarks/bench_frame_cache.py                     # a generated xarm7 + g1 dataset
    .venv/bin/python benchmarks/bench_frame_cache.py --memory 4000       # resident memory of 4,000 kept frames
"""

from __future__ import annotations

import argparse
import json
import os
import random
import statistics
import tempfile
import time
from pathlib import Path

import torch

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

REPO_ID = "local/bench_frame_cache"
SETTINGS = ("off", "warm")


def _dataset(root: Path, policy_type: str):
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_policy_config

    import lerobot_egox  # noqa: F401  (installs the column-view reader and the sparse decoder)
    from lerobot_egox.sparse_video_decoding import PYAV_BACKEND

    kwargs = {"pretrained_backbone_weights": None} if policy_type == "act" else {}
    config = make_policy_config(policy_type, device="cpu", push_to_hub=False, **kwargs)
    delta_timestamps = resolve_delta_timestamps(config, LeRobotDatasetMetadata(REPO_ID, root=root))
    return LeRobotDataset(REPO_ID, root=root, delta_timestamps=delta_timestamps, video_backend=PYAV_BACKEND)


def bench(root: Path, args: argparse.Namespace) -> dict:
    from lerobot_egox.decoded_frame_cache import process_cache

    dataset = _dataset(root, args.policy)
    cache = process_cache()
    budget = cache.budget_bytes
    start = time.perf_counter()
    for index in range(len(dataset)):
        dataset[index]
    warm_up_s = time.perf_counter() - start
    counts = cache.counts()
    rng = random.Random(0)
    ms_per_item: dict[str, list[float]] = {setting: [] for setting in SETTINGS}
    for round_index in range(args.rounds):
        indices = [rng.randrange(len(dataset)) for _ in range(args.items)]
        for setting in SETTINGS[:: -1 if round_index % 2 else 1]:
            cache.budget_bytes = budget if setting == "warm" else 0
            start = time.perf_counter()
            for index in indices:
                dataset[index]
            ms_per_item[setting].append(1e3 * (time.perf_counter() - start) / len(indices))
    cache.budget_bytes = budget
    return {
        "items": len(dataset),
        "cached_frames": counts.frames,
        "cached_mib": counts.frame_bytes / 2**20,
        "slab_mib": counts.slab_bytes / 2**20,
        "warm_up_s": warm_up_s,
        "ms_per_item": {setting: statistics.median(values) for setting, values in ms_per_item.items()},
        "ms_per_item_rounds": ms_per_item,
    }


def _resident_mib() -> float:
    with open("/proc/self/status") as status:
        return next(int(line.split()[1]) for line in status if line.startswith("VmRSS")) / 1024


def bench_memory(frames: int) -> dict:
    """Resident memory grown by keeping ``frames`` 96x96 RGB frames, each taken from a decoded batch and kept between
    the float conversions of a dataset item, as a DataLoader worker keeps them."""
    from lerobot_egox.decoded_frame_cache import DecodedFrameCache

    cache = DecodedFrameCache(budget_bytes=2**40)
    before = _resident_mib()
    for index in range(frames):
        batch = torch.zeros((3, 3, 96, 96), dtype=torch.uint8)
        batch.float() / 255
        cache.put((("video.mp4", 0, 0, 0), index / 15, 1e-4), batch[0])
    counts = cache.counts()
    return {
        "frames": frames,
        "frame_mib": counts.frame_bytes / 2**20,
        "slab_mib": counts.slab_bytes / 2**20,
        "resident_growth_mib": _resident_mib() - before,
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", type=Path, help="an EgoX LeRobotDataset's root; default: a generated one")
    parser.add_argument("--policy", default="mxt_plus", help="whose delta timestamps to load (mxt_plus, mxt, act)")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--items", type=int, default=1500, help="random items per setting per round")
    parser.add_argument("--episodes", type=int, default=4, help="generated dataset: episodes per embodiment")
    parser.add_argument("--frames", type=int, default=100, help="generated dataset: frames per episode")
    parser.add_argument("--json", type=Path, help="also write the results here")
    parser.add_argument("--memory", type=int, metavar="FRAMES", help="only: resident memory of keeping FRAMES frames")
    args = parser.parse_args(argv)
    if args.memory:
        memory = bench_memory(args.memory)
        print(
            f"kept {memory['frames']} frames of 96x96 RGB ({memory['frame_mib']:.0f} MiB, slabs "
            f"{memory['slab_mib']:.0f} MiB): resident memory grew by {memory['resident_growth_mib']:.0f} MiB"
        )
        if args.json:
            args.json.write_text(json.dumps(memory, indent=2) + "\n")
        return
    with tempfile.TemporaryDirectory() as tmp:
        root = args.dataset
        if root is None:
            from lerobot_egox.synthetic import write_synthetic_dataset

            root = write_synthetic_dataset(
                Path(tmp) / "data",
                embodiments=("xarm7", "g1"),
                episodes=args.episodes,
                frames=args.frames,
                image_size=(96, 96),
                repo_id=REPO_ID,
            )
        results = bench(root, args)
    off, warm = results["ms_per_item"]["off"], results["ms_per_item"]["warm"]
    print(
        f"\n{args.policy} items of {root} ({results['items']} items; the warm cache holds {results['cached_frames']} "
        f"frames, {results['cached_mib']:.0f} MiB, filled in {results['warm_up_s']:.1f} s), median of {args.rounds} "
        f"rounds of {args.items} random items:"
    )
    print(f"  cache off   {off:6.2f} ms per item")
    print(f"  cache warm  {warm:6.2f} ms per item   ({off / warm:.2f}x)")
    print(f"load average (1, 5, 15 min) at the end: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    if args.json:
        generated = ("episodes", "frames")
        settings = {k: str(v) for k, v in vars(args).items() if k != "json" and not (args.dataset and k in generated)}
        args.json.write_text(json.dumps({"settings": settings, **results}, indent=2) + "\n")


if __name__ == "__main__":
    main()

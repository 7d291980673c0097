"""Training data loading of EgoX datasets: LeRobot's reader against the column-view reader, video against PNG
storage, DataLoader worker counts, and optionally lerobot-train's own samples/s for workers x torch threads.

All on the same generated EgoX datasets (xarm7 + g1, one written with video, one with PNG images), with the delta
timestamps of the chosen policy (MXT+ by default: observations at [0, 5, 10], the action at 30 steps).

1. Item loading, ``LeRobotDataset[i]`` in this process: both readers and both storages alternate in rounds over
   the same random indices, so load from other processes hits all of them alike.
2. DataLoader with the column-view reader, as lerobot-train builds it (spawned workers, prefetch 4, batch 32):
   steady samples/s after start-up, per worker count, one loader at a time, in rounds.
3. ``--lerobot-train``: the stock ``lerobot-train --policy.type=<policy>`` for every worker count and torch thread
   count (``OMP_NUM_THREADS``), with the column-view reader and optionally LeRobot's (``--train-readers``), in
   rounds; its logged ``smp/s`` after the first log window.

    .venv/bin/python benchmarks/bench_loading.py
    .venv/bin/python benchmarks/bench_loading.py --lerobot-train --train-readers column-view,lerobot
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import random
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

REPO_ID = "local/bench_loading"
STORAGES = ("video", "png")
READERS = ("column-view", "lerobot")
PREFETCH_FACTOR = 4  # lerobot-train's default
SMP_PER_S = re.compile(r"smp/s:\s*([0-9.]+)")


def _write_datasets(root: Path, args: argparse.Namespace) -> dict[str, Path]:
    from lerobot_egox.synthetic import write_synthetic_dataset

    roots = {}
    for storage in args.storages:
        roots[storage] = root / storage
        if not roots[storage].exists():
            write_synthetic_dataset(
                roots[storage],
                embodiments=args.embodiments.split(","),
                episodes=args.episodes,
                frames=args.frames,
                image_size=(args.image_size, args.image_size),
                repo_id=REPO_ID,
                use_videos=storage == "video",
            )
    return roots


def _delta_timestamps(policy_type: str, root: Path) -> dict[str, list[float]]:
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.policies.factory import make_policy_config

    kwargs = {"pretrained_backbone_weights": None} if policy_type == "act" else {}
    config = make_policy_config(policy_type, device="cpu", push_to_hub=False, **kwargs)
    return resolve_delta_timestamps(config, LeRobotDatasetMetadata(REPO_ID, root=root))


def _dataset(root: Path, policy_type: str, fast: bool):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_egox import fast_delta_query

    if fast:
        fast_delta_query.install()
    else:
        fast_delta_query.uninstall()
    dataset = LeRobotDataset(
        REPO_ID, root=root, delta_timestamps=_delta_timestamps(policy_type, root), return_uint8=True
    )
    fast_delta_query.install()
    return dataset


def bench_items(roots: dict[str, Path], args: argparse.Namespace) -> dict[str, float]:
    """Median samples/s of ``dataset[i]`` per (storage, reader)."""
    datasets = {
        (storage, reader): _dataset(root, args.policy, reader == "column-view")
        for storage, root in roots.items()
        for reader in ("lerobot", "column-view")
    }
    n = len(next(iter(datasets.values())))
    order = list(range(n))
    random.Random(0).shuffle(order)
    cycle = itertools.cycle(order)
    for dataset in datasets.values():  # opens files, fills caches
        dataset[order[0]]
    rates: dict[tuple[str, str], list[float]] = {key: [] for key in datasets}
    for _ in range(args.rounds):
        indices = [next(cycle) for _ in range(args.items)]
        for key, dataset in datasets.items():
            start = time.perf_counter()
            for i in indices:
                dataset[i]
            rates[key].append(len(indices) / (time.perf_counter() - start))
    return {f"{storage}/{reader}": statistics.median(r) for (storage, reader), r in rates.items()}


def _loader_rate(dataset, workers: int, args: argparse.Namespace) -> float:
    """Steady samples/s of a DataLoader built as lerobot-train builds it, after its start-up."""
    import torch

    loader = torch.utils.data.DataLoader(
        dataset,
        batch_size=args.batch_size,
        shuffle=True,
        num_workers=workers,
        prefetch_factor=PREFETCH_FACTOR if workers else None,
        persistent_workers=workers > 0,
        multiprocessing_context="spawn" if workers else None,
        generator=torch.Generator().manual_seed(0),
    )
    batches = itertools.chain.from_iterable(itertools.repeat(loader))
    # starts the workers and runs them until the batches in flight are as many as in any later moment
    for _ in range(1 + 2 * PREFETCH_FACTOR * workers):
        next(batches)
    start = time.perf_counter()
    for _ in range(args.loader_batches):
        next(batches)
    rate = args.loader_batches * args.batch_size / (time.perf_counter() - start)
    del batches, loader
    return rate


def bench_dataloader(roots: dict[str, Path], args: argparse.Namespace) -> dict[str, float]:
    """Median DataLoader samples/s per (storage, worker count), column-view reader."""
    datasets = {storage: _dataset(root, args.policy, fast=True) for storage, root in roots.items()}
    rates: dict[tuple[str, int], list[float]] = {(s, w): [] for s in datasets for w in args.workers}
    for _ in range(args.loader_rounds):
        for storage, workers in rates:
            rates[storage, workers].append(_loader_rate(datasets[storage], workers, args))
    return {f"{storage}/workers={workers}": statistics.median(r) for (storage, workers), r in rates.items()}


def _lerobot_train_rate(
    root: Path, reader: str, workers: int, threads: int, out: Path, args: argparse.Namespace
) -> float:
    """Mean logged smp/s of a stock lerobot-train run after its first log window."""
    from lerobot_egox import fast_delta_query

    cmd = [
        str(Path(sys.executable).parent / "lerobot-train"),
        f"--policy.type={args.policy}",
        f"--dataset.repo_id={REPO_ID}",
        f"--dataset.root={root}",
        "--policy.push_to_hub=false",
        "--policy.device=cpu",
        f"--batch_size={args.batch_size}",
        f"--num_workers={workers}",
        f"--steps={args.train_steps}",
        f"--log_freq={args.train_log_freq}",
        "--save_checkpoint=false",
        "--wandb.enable=false",
        f"--output_dir={out}",
    ]
    if args.policy == "act":
        cmd.append("--policy.pretrained_backbone_weights=null")
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
    if reader == "lerobot":
        env[fast_delta_query.STOCK_READER_ENV] = "1"
    result = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=1800, check=False)
    log = result.stdout + result.stderr
    if result.returncode != 0:
        raise RuntimeError(f"lerobot-train failed (workers {workers}, threads {threads}):\n{log[-3000:]}")
    rates = [float(x) for x in SMP_PER_S.findall(log)]
    if len(rates) < 2:
        raise RuntimeError(f"lerobot-train logged {len(rates)} smp/s values; raise --train-steps:\n{log[-2000:]}")
    return statistics.mean(rates[1:])


def bench_lerobot_train(roots: dict[str, Path], args: argparse.Namespace) -> dict[str, float]:
    """Median lerobot-train smp/s per (storage, reader, workers, threads)."""
    combos = [(s, r, w, t) for s in roots for r in args.train_readers for w in args.workers for t in args.threads]
    rates: dict[tuple[str, str, int, int], list[float]] = {c: [] for c in combos}
    with tempfile.TemporaryDirectory() as tmp:
        for round_index in range(args.train_rounds):
            for combo in combos:
                storage, reader, workers, threads = combo
                out = Path(tmp) / f"{storage}-{reader}-{workers}-{threads}-{round_index}"
                rates[combo].append(_lerobot_train_rate(roots[storage], reader, workers, threads, out, args))
                print(f"  lerobot-train {'/'.join(map(str, combo))}: {rates[combo][-1]:.1f} smp/s", flush=True)
    return {f"{s}/{r}/workers={w}/threads={t}": statistics.median(v) for (s, r, w, t), v in rates.items()}


def _load_average() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def _report(results: dict, args: argparse.Namespace) -> None:
    items = results["items"]
    print(f"\nItem loading, {args.policy} delta timestamps (samples/s, median of {args.rounds} rounds):")
    print(f"  {'storage':8} {'lerobot':>9} {'column-view':>12} {'ratio':>6}")
    for storage in args.storages:
        stock, fast = items[f"{storage}/lerobot"], items[f"{storage}/column-view"]
        print(f"  {storage:8} {stock:9.1f} {fast:12.1f} {fast / stock:6.2f}")
    loader = results["dataloader"]
    print(f"\nDataLoader, column-view reader, batch {args.batch_size} (steady samples/s):")
    print(f"  {'storage':8} " + " ".join(f"{'workers=' + str(w):>10}" for w in args.workers))
    for storage in args.storages:
        print(f"  {storage:8} " + " ".join(f"{loader[f'{storage}/workers={w}']:10.1f}" for w in args.workers))
    if "lerobot_train" in results:
        train = results["lerobot_train"]
        print(f"\nlerobot-train --policy.type={args.policy}, batch {args.batch_size} (logged smp/s):")
        header = " ".join(f"{f'w={w} t={t}':>9}" for w in args.workers for t in args.threads)
        print(f"  {'storage/reader':20} {header}")
        for storage, reader in itertools.product(args.storages, args.train_readers):
            row = [train[f"{storage}/{reader}/workers={w}/threads={t}"] for w in args.workers for t in args.threads]
            print(f"  {storage + '/' + reader:20} " + " ".join(f"{rate:9.1f}" for rate in row))
    print(f"\nload average (1, 5, 15 min) at the end: {results['load_average']}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy", default="mxt_plus", help="whose delta timestamps to load (mxt_plus, mxt, act)")
    parser.add_argument("--storages", default="video,png", help=f"comma-separated, of {', '.join(STORAGES)}")
    parser.add_argument("--embodiments", default="xarm7,g1")
    parser.add_argument("--episodes", type=int, default=4, help="per embodiment")
    parser.add_argument("--frames", type=int, default=100, help="per episode")
    parser.add_argument("--image-size", type=int, default=96)
    parser.add_argument("--rounds", type=int, default=5, help="item-loading rounds")
    parser.add_argument("--items", type=int, default=40, help="items per reader per round")
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--workers", default="0,1,2,4", help="DataLoader worker counts")
    parser.add_argument("--loader-rounds", type=int, default=2)
    parser.add_argument("--loader-batches", type=int, default=16, help="timed batches per loader")
    parser.add_argument("--lerobot-train", action="store_true", help="also time the stock lerobot-train")
    parser.add_argument("--threads", default="1,2", help="torch threads (OMP_NUM_THREADS) for --lerobot-train")
    parser.add_argument("--train-readers", default="column-view", help="for --lerobot-train: column-view,lerobot")
    parser.add_argument("--train-rounds", type=int, default=1)
    parser.add_argument("--train-steps", type=int, default=60)
    parser.add_argument("--train-log-freq", type=int, default=20)
    parser.add_argument("--root", type=Path, help="where the datasets are (written there when absent)")
    parser.add_argument("--json", type=Path, help="also write the results here")
    args = parser.parse_args(argv)
    args.storages = args.storages.split(",")
    if unknown := set(args.storages) - set(STORAGES):
        parser.error(f"unknown storage {sorted(unknown)}; choose from {', '.join(STORAGES)}")
    args.workers = [int(w) for w in args.workers.split(",")]
    args.threads = [int(t) for t in args.threads.split(",")]
    args.train_readers = args.train_readers.split(",")
    if unknown := set(args.train_readers) - set(READERS):
        parser.error(f"unknown reader {sorted(unknown)}; choose from {', '.join(READERS)}")

    import lerobot_egox  # noqa: F401  (registers mxt_plus / mxt)

    with tempfile.TemporaryDirectory() as tmp:
        roots = _write_datasets(args.root or Path(tmp), args)
        results: dict = {"items": bench_items(roots, args), "dataloader": bench_dataloader(roots, args)}
        if args.lerobot_train:
            results["lerobot_train"] = bench_lerobot_train(roots, args)
    results["load_average"] = _load_average()
    _report(results, args)
    if args.json:
        args.json.write_text(json.dumps({"args": {k: str(v) for k, v in vars(args).items()}, **results}, indent=2))


if __name__ == "__main__":
    main()

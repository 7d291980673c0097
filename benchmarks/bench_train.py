"""End-to-end training speed: the stock ``lerobot-train``'s own samples/s, data loading included, side by side.

MXT+, MXT, stock ACT cut down for CPU (dim 256, feedforward 1024, chunk 30) and stock ACT at its defaults
(pretrained backbone weights null, which downloads nothing) train on the same generated EgoX dataset (xarm7 + g1,
96x96 video) at the same batch size, in interleaved rounds, for every DataLoader worker count and torch thread count
asked for. A run's samples/s is LeRobot's own ``smp/s`` formula, batch / (``updt_s`` + ``data_s``), from the log
windows after the first (start-up), recomputed from the logged times because ``smp/s`` is printed rounded to an
integer. Peak memory (MiB) is the largest proportional set size (PSS: shared pages split between the processes) summed
over the run's process tree (lerobot-train and its DataLoader workers), sampled every 0.5 s. ``--decoders
sparse,uncached,stock`` also runs every setting with the sparse decoding that importing ``lerobot_egox`` installs but
its decoded-frame cache off (``LEROBOT_EGOX_FRAME_CACHE_MB=0``), and with LeRobot's own video decoding
(``LEROBOT_EGOX_STOCK_VIDEO_DECODER=1``), all with LeRobot's pyav backend (``--dataset.video_backend=pyav``);
otherwise LeRobot's default backend decodes, which the report names. The frame cache serves a frame from memory once
a worker has decoded it: each worker has decoded most of the generated dataset's default 800 frames within the
first few windows, so its windows show the cache nearly warm. ``--dataset`` trains on a dataset of your own
instead (real video, larger than the generated one's flat shades, costs more to decode).

    .venv/bin/python benchmarks/bench_train.py                                  # 2 workers, 1 and 2 threads
    .venv/bin/python benchmarks/bench_train.py --workers 4 --threads 0          # LeRobot's defaults
    .venv/bin/python benchmarks/bench_train.py --policies mxt_plus,mxt --rounds 3 --json out.json
    .venv/bin/python benchmarks/bench_train.py --policies mxt_plus,mxt --threads 1 --decoders sparse,stock
    .venv/bin/python benchmarks/bench_train.py --policies mxt_plus,mxt --threads 1 --decoders sparse,uncached

``--threads 0`` leaves ``OMP_NUM_THREADS`` unset (torch then uses one thread per core).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

from process_memory import PeakMemory

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

REPO_ID = "local/bench_train"
LOG_WINDOW = re.compile(r"updt_s:([0-9.]+) data_s:([0-9.]+)")
# Steps per log window, so that every window lasts a few seconds: MXT+ and MXT take about 0.1 s per step at batch 32
# on 2 cores, ACT cut down 1 s, ACT at its defaults 4 s.
LOG_FREQ = {"mxt_plus": 20, "mxt_plus_inline": 20, "mxt": 20, "act_cpu": 5, "act": 3}
DECODERS = ("sparse", "uncached", "stock")


def policy_args(policy: str) -> tuple[str, ...]:
    """lerobot-train's policy flags of ``policy`` (``act_cpu``: ACT as the cpu plan trains it;
    ``mxt_plus_inline``: MXT+ with its EMA teachers computing inline, not on the teacher thread)."""
    from lerobot_egox.experiment.plans import CPU_POLICY_ARGS

    if policy == "mxt_plus_inline":
        return (*CPU_POLICY_ARGS["mxt_plus"], "--policy.dream_teacher_thread=false")
    if policy == "act":
        return ("--policy.type=act", "--policy.pretrained_backbone_weights=null")
    if policy == "act_cpu":
        return CPU_POLICY_ARGS["act"]
    if policy in CPU_POLICY_ARGS:
        return CPU_POLICY_ARGS[policy]
    raise SystemExit(f"unknown policy {policy!r}: mxt_plus, mxt_plus_inline, mxt, act_cpu or act")


def run_lerobot_train(
    policy: str, root: Path, out: Path, workers: int, threads: int, decoder: str, args: argparse.Namespace
) -> dict[str, float]:
    """One stock lerobot-train run: samples/s of the windows after the first, and the peak memory."""
    from lerobot_egox.commands import lerobot_train_command

    log_freq = LOG_FREQ[policy]
    command = lerobot_train_command(
        root,
        out,
        policy_args(policy),
        steps=log_freq * (args.windows + 1),
        batch_size=args.batch_size,
        repo_id=REPO_ID if args.dataset is None else f"local/{root.name}",
        num_workers=workers,
        log_freq=log_freq,
    )
    command.append("--save_checkpoint=false")
    from lerobot_egox.decoded_frame_cache import BUDGET_ENV
    from lerobot_egox.sparse_video_decoding import PYAV_BACKEND, STOCK_DECODER_ENV

    if args.decoders != ["sparse"]:
        command.append(f"--dataset.video_backend={PYAV_BACKEND}")  # the decoders compared are pyav's
    env = dict(os.environ)
    env.pop(STOCK_DECODER_ENV, None)
    env.pop(BUDGET_ENV, None)
    if decoder == "stock":
        env[STOCK_DECODER_ENV] = "1"
    elif decoder == "uncached":
        env[BUDGET_ENV] = "0"
    if threads:
        env["OMP_NUM_THREADS"] = env["MKL_NUM_THREADS"] = str(threads)
    else:
        env.pop("OMP_NUM_THREADS", None)
        env.pop("MKL_NUM_THREADS", None)
    start = time.perf_counter()
    process = subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    memory = PeakMemory(process.pid)
    log, _ = process.communicate()
    peak_mb = memory.stop()
    wall_s = time.perf_counter() - start
    if process.returncode != 0:
        raise RuntimeError(f"lerobot-train {policy} (workers {workers}, threads {threads}) failed:\n{log[-3000:]}")
    return {**steady_throughput(log, args.batch_size, args.windows, policy), "peak_pss_mib": peak_mb, "wall_s": wall_s}


def steady_throughput(log: str, batch_size: int, windows: int, policy: str) -> dict[str, float]:
    """samples/s (LeRobot's batch / (``updt_s`` + ``data_s``)), ``updt_s`` and ``data_s`` averaged over the log windows
    of a lerobot-train ``log`` after the first (start-up), and each of those windows' samples/s; ``windows + 1``
    windows must have been logged."""
    logged = [(float(update), float(data)) for update, data in LOG_WINDOW.findall(log)]
    if len(logged) != windows + 1:
        raise RuntimeError(f"lerobot-train {policy} logged {len(logged)} windows, not {windows + 1}:\n{log[-2000:]}")
    steady = logged[1:]
    return {
        "window_samples_per_s": [batch_size / (update + data) for update, data in steady],
        "samples_per_s": statistics.mean(batch_size / (update + data) for update, data in steady),
        "update_s": statistics.mean(update for update, _ in steady),
        "data_s": statistics.mean(data for _, data in steady),
    }


def default_video_backend() -> str:
    """The decoder LeRobot picks for datasets here (torchcodec where it loads, else pyav)."""
    from lerobot.utils.import_utils import get_safe_default_video_backend

    import lerobot_egox  # noqa: F401  (marks a torchcodec that cannot load as absent, as lerobot-train's import does)

    return get_safe_default_video_backend()


def write_dataset(root: Path, args: argparse.Namespace) -> None:
    from lerobot_egox.synthetic import write_synthetic_dataset

    write_synthetic_dataset(
        root,
        embodiments=tuple(args.embodiments.split(",")),
        episodes=args.episodes,
        frames=args.frames,
        image_size=(args.image_size, args.image_size),
        seed=0,
        repo_id=REPO_ID,
    )


def bench(root: Path, args: argparse.Namespace) -> list[dict]:
    """Every (policy, workers, threads, decoder) in each round, in the same order; the median over rounds of each
    figure."""
    settings = [(p, w, t, d) for p in args.policies for w in args.workers for t in args.threads for d in args.decoders]
    runs: dict[tuple[str, int, int, str], list[dict]] = {setting: [] for setting in settings}
    with tempfile.TemporaryDirectory() as tmp:
        for round_index in range(args.rounds):
            # odd rounds run the settings in reverse, so that no setting always runs right after another
            for policy, workers, threads, decoder in settings[:: -1 if round_index % 2 else 1]:
                out = Path(tmp) / f"{policy}-w{workers}-t{threads}-{decoder}-{round_index}"
                run = run_lerobot_train(policy, root, out, workers, threads, decoder, args)
                runs[policy, workers, threads, decoder].append(run)
                print(
                    f"  round {round_index} {policy} workers={workers} threads={threads or 'default'} {decoder}: "
                    f"{run['samples_per_s']:.1f} samples/s, peak {run['peak_pss_mib']:.0f} MiB",
                    flush=True,
                )
    rows = []
    for (policy, workers, threads, decoder), results in runs.items():
        row = {"policy": policy, "workers": workers, "threads": threads, "decoder": decoder, "rounds": len(results)}
        for key in results[0]:
            if isinstance(results[0][key], list):
                row[f"{key}_runs"] = [r[key] for r in results]
            else:
                row[key] = statistics.median(r[key] for r in results)
        row["samples_per_s_runs"] = [r["samples_per_s"] for r in results]
        rows.append(row)
    return rows


def report(rows: list[dict], args: argparse.Namespace) -> None:
    print(
        f"\nlerobot-train, batch {args.batch_size}, video backend {args.video_backend}, samples/s (median of "
        f"{args.rounds} rounds) and peak PSS:"
    )
    print(
        f"  {'policy':9} {'workers':>7} {'threads':>7} {'decoder':>7} {'samples/s':>9} {'updt_s':>7} {'data_s':>7} "
        f"{'peak MiB':>8}"
    )
    for row in rows:
        print(
            f"  {row['policy']:9} {row['workers']:7d} {row['threads'] or 'default':>7} {row['decoder']:>7} "
            f"{row['samples_per_s']:9.1f} {row['update_s']:7.3f} {row['data_s']:7.3f} {row['peak_pss_mib']:8.0f}"
        )
    rates = {(r["policy"], r["workers"], r["threads"], r["decoder"]): r["samples_per_s"] for r in rows}
    for other in ("uncached", "stock"):
        if "sparse" in args.decoders and other in args.decoders:
            print(f"\nsparse (its frame cache on) over {other} video decoding (samples/s ratio):")
            for policy, workers, threads, decoder in rates:
                if decoder == "sparse":
                    ratio = rates[policy, workers, threads, "sparse"] / rates[policy, workers, threads, other]
                    print(f"  {policy:9} workers={workers} threads={threads or 'default'}: {ratio:.2f}x")
    best = {}
    for row in rows:
        if (
            row["decoder"] == args.decoders[0]
            and row["samples_per_s"] > best.get(row["policy"], {"samples_per_s": 0.0})["samples_per_s"]
        ):
            best[row["policy"]] = row
    print(f"\nEach policy at its fastest setting ({args.decoders[0]} decoding):")
    for policy, row in best.items():
        print(
            f"  {policy:9} {row['samples_per_s']:7.1f} samples/s (workers {row['workers']}, threads {row['threads']})"
        )
    if "mxt_plus" in best:
        mxt_plus = best["mxt_plus"]["samples_per_s"]
        for policy in ("mxt", "act_cpu", "act"):
            if policy in best:
                ratio = mxt_plus / best[policy]["samples_per_s"]
                print(f"  mxt_plus / {policy}: {ratio:.2f}x")
        if "mxt" in best:
            extra = best["mxt"]["samples_per_s"] / mxt_plus - 1.0
            print(f"  dreaming adds {100 * extra:.0f}% to MXT's time per sample")
            if "mxt_plus_inline" in best:
                extra = best["mxt"]["samples_per_s"] / best["mxt_plus_inline"]["samples_per_s"] - 1.0
                print(f"  with the EMA teachers inline (no teacher thread), dreaming adds {100 * extra:.0f}%")
    print(f"\nload average (1, 5, 15 min) at the end: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


def _int_list(text: str) -> list[int]:
    return [int(x) for x in text.split(",")]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--policies", default="mxt_plus,mxt,act_cpu,act", help="of mxt_plus, mxt_plus_inline, mxt, act_cpu, act"
    )
    parser.add_argument("--workers", type=_int_list, default=[2], help="DataLoader worker counts, comma-separated")
    parser.add_argument("--threads", type=_int_list, default=[1, 2], help="torch threads; 0: torch's default")
    parser.add_argument(
        "--decoders",
        default="sparse",
        help="video decoding, comma-separated: sparse (frame cache on), uncached (sparse, frame cache off), stock",
    )
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--windows", type=int, default=4, help="timed log windows per run, after the first")
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument(
        "--dataset", type=Path, help="an EgoX LeRobotDataset's root to train on, instead of a generated one"
    )
    parser.add_argument("--embodiments", default="xarm7,g1")
    parser.add_argument("--episodes", type=int, default=4, help="per embodiment")
    parser.add_argument("--frames", type=int, default=100, help="per episode")
    parser.add_argument("--image-size", type=int, default=96)
    parser.add_argument("--json", type=Path, help="also write the rows here")
    args = parser.parse_args(argv)
    args.policies = args.policies.split(",")
    args.decoders = args.decoders.split(",")
    if not set(args.decoders) <= set(DECODERS):
        raise SystemExit(f"--decoders takes {', '.join(DECODERS)}, got {args.decoders}")
    for policy in args.policies:
        policy_args(policy)
    from lerobot_egox.sparse_video_decoding import PYAV_BACKEND

    args.video_backend = PYAV_BACKEND if args.decoders != ["sparse"] else default_video_backend()
    with tempfile.TemporaryDirectory() as tmp:
        root = args.dataset
        if root is None:
            root = Path(tmp) / "data"
            write_dataset(root, args)
        rows = bench(root, args)
    report(rows, args)
    if args.json:
        generated = ("embodiments", "episodes", "frames", "image_size")
        settings = {k: v for k, v in vars(args).items() if k != "json" and not (args.dataset and k in generated)}
        args.json.write_text(json.dumps({"settings": settings, "rows": rows}, indent=2, default=str) + "\n")


if __name__ == "__main__":
    main()

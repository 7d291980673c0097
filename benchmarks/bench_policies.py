"""MXT+, MXT and stock ACT side by side on one EgoX dataset and batch size.

For each policy (each in its own process, so peak memory is its own): data loading samples/s through a LeRobot
DataLoader with the policy's delta indices, training samples/s of the update step (forward, backward, optimizer
step, ``policy.update()``) on preloaded batches, the same including loading, peak RSS, parameter count, and
inference latency per action chunk (batch 1). Prints a table and optionally writes JSON.

    .venv/bin/python benchmarks/bench_policies.py                      # small preset, 96x96, batch 8
    .venv/bin/python benchmarks/bench_policies.py --preset paper --policies mxt_plus,mxt
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

REPO_ID = "local/bench_policies"


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _policy_config(policy_type: str, preset: str):
    from lerobot.policies.factory import make_policy_config

    kwargs = {"device": "cpu", "push_to_hub": False}
    if policy_type == "act":
        kwargs["pretrained_backbone_weights"] = None  # stock defaults otherwise (no downloads)
    else:
        kwargs["preset"] = preset
    return make_policy_config(policy_type, **kwargs)


def _measure(policy_type: str, root: Path, args: argparse.Namespace) -> dict:
    """Run in a fresh process: every figure for one policy."""
    import torch
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    import lerobot_egox  # noqa: F401  (registers mxt_plus / mxt)
    from lerobot_egox import layout

    torch.manual_seed(0)
    rss_start = _rss_mb()
    meta = LeRobotDatasetMetadata(REPO_ID, root=root)
    config = _policy_config(policy_type, args.preset)
    policy = make_policy(config, ds_meta=meta)
    pre, _ = make_pre_post_processors(policy.config, dataset_stats=meta.stats)
    dataset = LeRobotDataset(
        REPO_ID, root=root, delta_timestamps=resolve_delta_timestamps(policy.config, meta), return_uint8=True
    )
    loader = torch.utils.data.DataLoader(
        dataset,
        batch_size=args.batch_size,
        shuffle=True,
        drop_last=True,
        num_workers=args.num_workers,
        persistent_workers=args.num_workers > 0,
        generator=torch.Generator().manual_seed(0),
    )

    def batches():
        while True:
            for batch in loader:
                batch[layout.IMAGE_KEY] = batch[layout.IMAGE_KEY].float() / 255.0
                yield pre(batch)

    stream = batches()
    next(stream)  # start the workers
    n_load = args.load_batches
    start = time.perf_counter()
    preloaded = list(itertools.islice(stream, n_load))
    load_s = (time.perf_counter() - start) / n_load

    optimizer = policy.config.get_optimizer_preset().build(policy.get_optim_params())
    steps = args.act_steps if policy_type == "act" else args.steps
    policy.train()

    def train_step(batch) -> None:
        loss, _ = policy.forward(batch)
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), policy.config.get_optimizer_preset().grad_clip_norm)
        optimizer.step()
        if hasattr(policy, "update"):
            policy.update()

    for batch in preloaded[: args.warmup]:
        train_step(batch)
    step_times = []
    for batch in itertools.islice(itertools.cycle(preloaded), steps):
        start = time.perf_counter()
        train_step(batch)
        step_times.append(time.perf_counter() - start)
    step_s = statistics.median(step_times)

    policy.eval()
    frame = _eval_frame(preloaded[0])
    latencies = []
    with torch.no_grad():
        for i in range(args.latency_runs + 3):
            start = time.perf_counter()
            policy.predict_action_chunk(frame)
            if i >= 3:
                latencies.append(time.perf_counter() - start)
    return {
        "policy": policy_type,
        "params_m": sum(p.numel() for p in policy.parameters()) / 1e6,
        "train_samples_per_s": args.batch_size / step_s,
        "step_ms": 1000 * step_s,
        "load_samples_per_s": args.batch_size / load_s,
        "train_with_loading_samples_per_s": args.batch_size / (step_s + load_s),
        "peak_rss_mb": _rss_mb(),
        "peak_rss_over_start_mb": _rss_mb() - rss_start,
        "latency_ms_median": 1000 * statistics.median(latencies),
        "latency_ms_p10_p90": [1000 * q for q in statistics.quantiles(latencies, n=10)[::8]],
        "chunk_size": policy.config.chunk_size,
    }


def _eval_frame(batch: dict) -> dict:
    """One sample's current observation as lerobot-eval passes it (single frame, embodiment id as (1, 1) float)."""
    from lerobot_egox import layout

    out = {}
    for key, value in batch.items():
        if not key.startswith("observation.") or key.endswith("_is_pad") or not hasattr(value, "ndim"):
            continue
        value = value[:1]
        if value.ndim == (5 if key == layout.IMAGE_KEY else 3):
            value = value[:, 0]
        if key == layout.EMBODIMENT_ID_KEY:
            value = value.reshape(1, -1)[:, :1].float()
        out[key] = value
    return out


def _write_dataset(root: Path, args: argparse.Namespace) -> None:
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


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policies", default="mxt_plus,mxt,act")
    parser.add_argument("--preset", default="small", help="MXT+/MXT size preset (small or paper)")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--steps", type=int, default=30, help="timed training steps for MXT+ and MXT")
    parser.add_argument("--act-steps", type=int, default=6, help="timed training steps for ACT (slow)")
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--load-batches", type=int, default=10)
    parser.add_argument("--latency-runs", type=int, default=30)
    parser.add_argument("--num-workers", type=int, default=0)
    parser.add_argument("--image-size", type=int, default=96)
    parser.add_argument("--embodiments", default="xarm7,g1")
    parser.add_argument("--episodes", type=int, default=3, help="per embodiment")
    parser.add_argument("--frames", type=int, default=80)
    parser.add_argument("--root", type=Path, help="an existing dataset written for this benchmark (else a temp one)")
    parser.add_argument("--json", type=Path, help="also write the results here")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)

    if args.worker:
        print("RESULT " + json.dumps(_measure(args.worker, args.root, args)), flush=True)
        return

    with tempfile.TemporaryDirectory() as tmp:
        root = args.root or Path(tmp) / "dataset"
        if args.root is None:
            _write_dataset(root, args)
        forwarded = [a for a in (argv if argv is not None else sys.argv[1:]) if not a.startswith("--root")]
        results = []
        for policy_type in args.policies.split(","):
            cmd = [sys.executable, __file__, *forwarded, "--root", str(root), "--worker", policy_type]
            proc = subprocess.run(cmd, capture_output=True, text=True)
            lines = [line for line in proc.stdout.splitlines() if line.startswith("RESULT ")]
            if proc.returncode != 0 or not lines:
                raise SystemExit(f"{policy_type} failed:\n{proc.stderr[-3000:]}")
            results.append(json.loads(lines[-1][len("RESULT ") :]))
    _report(results, args)


def _report(results: list[dict], args: argparse.Namespace) -> None:
    import torch

    print(
        f"EgoX dataset {args.embodiments} {args.image_size}x{args.image_size}, batch {args.batch_size}, "
        f"MXT preset {args.preset}, torch threads {torch.get_num_threads()}, {os.cpu_count()} CPUs, "
        f"num_workers {args.num_workers}"
    )
    header = (
        f"{'policy':10} {'params(M)':>9} {'train smp/s':>11} {'step ms':>8} {'load smp/s':>10} "
        f"{'train+load smp/s':>16} {'peak RSS MB':>11} {'chunk':>5} {'latency ms':>10}"
    )
    print(header)
    for r in results:
        print(
            f"{r['policy']:10} {r['params_m']:9.2f} {r['train_samples_per_s']:11.1f} {r['step_ms']:8.1f} "
            f"{r['load_samples_per_s']:10.1f} {r['train_with_loading_samples_per_s']:16.1f} "
            f"{r['peak_rss_mb']:11.0f} {r['chunk_size']:5d} {r['latency_ms_median']:10.2f}"
        )
    by = {r["policy"]: r for r in results}
    if "mxt_plus" in by and "act" in by:
        ratio = by["mxt_plus"]["train_samples_per_s"] / by["act"]["train_samples_per_s"]
        print(f"MXT+ / ACT training samples/s: {ratio:.1f}x (target >= 5x)")
    if "mxt_plus" in by and "mxt" in by:
        extra = by["mxt_plus"]["step_ms"] / by["mxt"]["step_ms"] - 1
        print(f"dreaming adds {100 * extra:.0f}% to MXT's training step time (target <= 30%)")
        lat = by["mxt_plus"]["latency_ms_median"] / by["mxt"]["latency_ms_median"] - 1
        print(
            f"MXT+ vs MXT inference latency: {100 * lat:+.0f}% (p10-p90 MXT+ {by['mxt_plus']['latency_ms_p10_p90']}, "
            f"MXT {by['mxt']['latency_ms_p10_p90']})"
        )
    if args.json:
        args.json.write_text(
            json.dumps(
                {"settings": vars(args) | {"root": None, "json": None}, "results": results}, indent=2, default=str
            )
        )


if __name__ == "__main__":
    main()

"""MXT+, MXT and stock ACT side by side on one EgoX dataset and batch size.

For each policy, in its own process (so peak memory is its own): parameters, data-loading samples/s through a
LeRobot DataLoader with the policy's delta indices, and peak RSS over a few training steps. Then, in one process
that alternates between the policies (so load from other processes hits all of them alike): the training update
step (forward, backward, clip, optimizer step, ``policy.update()``) on preloaded batches as samples/s, the same
including the measured loading time, and the inference latency per action chunk (batch 1, lerobot-eval inputs, timed in
bursts of chunks in a row as an eval loop asks for them).
Prints a table and optionally writes JSON.

    .venv/bin/python benchmarks/bench_policies.py                      # small preset, 96x96, batch 8
    .venv/bin/python benchmarks/bench_policies.py --preset paper --policies mxt_plus,mxt
    .venv/bin/python benchmarks/bench_policies.py --compare-action-masks   # per-chunk-step vs current-frame mask
    .venv/bin/python benchmarks/bench_policies.py --policies mxt_plus --compare-action-heads   # flow vs L1 expert
    .venv/bin/python benchmarks/bench_policies.py --policies mxt_plus --compare-action-frames  # chunk-relative
    .venv/bin/python benchmarks/bench_policies.py --policies mxt_plus,mxt --compare-dream-sampling  # one offset
    .venv/bin/python benchmarks/bench_policies.py --policies mxt_plus,mxt --compare-compiled  # compile_model=true
    .venv/bin/python benchmarks/bench_policies.py --policies mxt_plus,act --compare-bf16  # use_amp=true
"""

from __future__ import annotations

import argparse
import contextlib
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
MATMUL_PEAK_SIZE = 2048  # side of the square fp32 matmul that measures the machine's peak FLOP/s
MATMUL_PEAK_REPEATS = 10


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


# MXT+/MXT option variants timed next to the default by the --compare-* flags.
VARIANTS = {
    "flow": {"action_head": "flow"},
    "chunk_relative": {"action_frame": "chunk_relative"},
    "one_dream_offset": {"dream_offset_sampling": "one"},
    "inline_teacher": {"dream_teacher_thread": False},
    "compiled": {"compile_model": True},
    # lerobot-train's --policy.use_amp=true: accelerate's bf16 autocast on CPU (torch's CPU autocast dtype), as
    # lerobot-eval's torch.autocast; oneDNN runs bf16 convolutions and matmuls on AMX where the CPU has it.
    "bf16_autocast": {"use_amp": True},
}


def _policy_config(policy_type: str, preset: str, overrides: dict | None = None):
    from lerobot.policies.factory import make_policy_config

    kwargs = {"device": "cpu", "push_to_hub": False}
    if policy_type == "act":
        kwargs["pretrained_backbone_weights"] = None  # stock defaults otherwise (no downloads)
    else:
        kwargs["preset"] = preset
    return make_policy_config(policy_type, **kwargs, **(overrides or {}))


class _Bench:
    """One policy built as lerobot-train builds it, its optimizer, preloaded batches and timed steps."""

    def __init__(
        self,
        policy_type: str,
        root: Path,
        args: argparse.Namespace,
        current_frame_mask: bool = False,
        variant: str | None = None,
    ) -> None:
        import torch
        from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
        from lerobot.datasets.factory import resolve_delta_timestamps
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
        from lerobot.policies.factory import make_policy, make_pre_post_processors

        import lerobot_egox  # noqa: F401  (registers mxt_plus / mxt)
        from lerobot_egox import layout

        torch.manual_seed(0)
        self.policy_type = policy_type
        self.key = (
            policy_type + ("/current_frame_mask" if current_frame_mask else "") + (f"/{variant}" if variant else "")
        )
        meta = LeRobotDatasetMetadata(REPO_ID, root=root)
        config = _policy_config(policy_type, args.preset, VARIANTS.get(variant))
        self.policy = make_policy(config, ds_meta=meta)
        if current_frame_mask:  # the loss masked with the current frame's action mask at every chunk step
            self.policy.chunk_action_masks = None
        pre, _ = make_pre_post_processors(self.policy.config, dataset_stats=meta.stats)
        dataset = LeRobotDataset(
            REPO_ID, root=root, delta_timestamps=resolve_delta_timestamps(self.policy.config, meta), return_uint8=True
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
        start = time.perf_counter()
        self.batches = list(itertools.islice(stream, args.load_batches))
        self.load_s = (time.perf_counter() - start) / args.load_batches  # per batch
        preset = self.policy.config.get_optimizer_preset()
        self.optimizer = preset.build(self.policy.get_optim_params())
        self.grad_clip_norm = preset.grad_clip_norm
        self.frame = _eval_frame(self.batches[0])
        self._cycle = itertools.cycle(self.batches)
        self.step_times: list[float] = []
        self.latencies: list[float] = []
        self.inference_threads = args.inference_threads

    def train_step(self, timed: bool = True) -> None:
        """What lerobot-train's update_policy does: forward, backward, clip, optimizer step, ``policy.update()``."""
        import torch

        self.policy.train()
        start = time.perf_counter()
        with self._autocast():
            loss, _ = self.policy.forward(next(self._cycle))
        self.optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.policy.parameters(), self.grad_clip_norm)
        self.optimizer.step()
        if hasattr(self.policy, "update"):
            self.policy.update()
        if timed:
            self.step_times.append(time.perf_counter() - start)

    def _autocast(self):
        """CPU autocast in torch's CPU dtype (bf16) where the config asks for AMP, as lerobot-train and lerobot-eval
        run it; otherwise nothing."""
        import torch

        return torch.autocast("cpu") if self.policy.config.use_amp else contextlib.nullcontext()

    def infer(self, chunks: int = 1, timed: bool = True) -> None:
        """``chunks`` action chunks in a row for one lerobot-eval style observation, as an eval loop asks for them
        (the first of a burst, after training steps, is not timed)."""
        import torch

        self.policy.eval()
        training_threads = torch.get_num_threads()
        if self.inference_threads:
            torch.set_num_threads(self.inference_threads)
        try:
            with torch.no_grad(), self._autocast():
                for index in range(chunks):
                    start = time.perf_counter()
                    self.policy.predict_action_chunk(self.frame)
                    if timed and (index > 0 or chunks == 1):
                        self.latencies.append(time.perf_counter() - start)
        finally:
            if self.inference_threads:
                torch.set_num_threads(training_threads)


def _measure(policy_type: str, root: Path, args: argparse.Namespace) -> dict:
    """Run in a fresh process for one policy: parameters, data loading, peak RSS over a few training steps."""
    bench = _Bench(policy_type, root, args)
    for _ in range(args.warmup + args.act_steps):
        bench.train_step()
    return {
        "policy": policy_type,
        "params_m": sum(p.numel() for p in bench.policy.parameters()) / 1e6,
        "load_samples_per_s": args.batch_size / bench.load_s,
        "peak_rss_mb": _rss_mb(),
        "chunk_size": bench.policy.config.chunk_size,
    }


def matmul_peak_flops_per_s() -> float:
    """The machine's best fp32 matmul rate on all the cores this process may use, FLOP/s: the denominator of the MFU
    (all of them, since MXT+'s teacher thread lets a step use a core beyond the process's torch threads)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(len(os.sched_getaffinity(0)))
    try:
        a, b = torch.randn(MATMUL_PEAK_SIZE, MATMUL_PEAK_SIZE), torch.randn(MATMUL_PEAK_SIZE, MATMUL_PEAK_SIZE)
        torch.mm(a, b)
        best = float("inf")
        for _ in range(MATMUL_PEAK_REPEATS):
            start = time.perf_counter()
            torch.mm(a, b)
            best = min(best, time.perf_counter() - start)
    finally:
        torch.set_num_threads(threads)
    return 2 * MATMUL_PEAK_SIZE**3 / best


def update_step_flops(bench: _Bench) -> int:
    """FLOPs of one update step (forward and backward), counted by ``torch.utils.flop_counter``. The counter sees
    only its own thread, so MXT+'s teachers compute inline for the count."""
    from torch.utils.flop_counter import FlopCounterMode

    config = bench.policy.config
    threaded = getattr(config, "dream_teacher_thread", False)
    if threaded:
        config.dream_teacher_thread = False
    try:
        with FlopCounterMode(display=False) as counter:
            bench.train_step(timed=False)
    finally:
        if threaded:
            config.dream_teacher_thread = True
    return counter.get_total_flops()


def _interleave(policy_types: list[str], root: Path, args: argparse.Namespace) -> dict[str, dict]:
    """Training step and inference times of all policies in one process, alternating, so that load from other
    processes on the machine hits every policy alike. ACT does one step per round, MXT+/MXT ``--round`` steps."""
    import torch

    if args.bf16_only:  # a process of its own: bf16 steps slowed the fp32 steps that alternated with them 1.5-1.8x
        benches = [_Bench(t, root, args, variant="bf16_autocast") for t in policy_types]
    else:
        benches = [_Bench(t, root, args) for t in policy_types]
        if args.compare_action_masks:
            benches += [_Bench(t, root, args, current_frame_mask=True) for t in policy_types if t != "act"]
        compared = (
            (args.compare_action_heads, "flow", ("mxt_plus", "mxt")),
            (args.compare_action_frames, "chunk_relative", ("mxt_plus", "mxt")),
            (args.compare_dream_sampling, "one_dream_offset", ("mxt_plus",)),
            (args.compare_teacher_thread, "inline_teacher", ("mxt_plus",)),
            (args.compare_compiled, "compiled", ("mxt_plus", "mxt")),
        )
        for flag, variant, types in compared:
            if flag:
                benches += [_Bench(t, root, args, variant=variant) for t in policy_types if t in types]
    warmup_s = {}
    for bench in benches:
        # A compiled policy compiles for each new embodiment grouping: warm it up on every preloaded batch.
        start = time.perf_counter()
        for _ in range(len(bench.batches) if bench.key.endswith("/compiled") else args.warmup):
            bench.train_step(timed=False)
            bench.infer(timed=False)
        warmup_s[bench.key] = time.perf_counter() - start
    for _ in range(args.rounds):
        for bench in benches:
            for _ in range(1 if bench.policy_type == "act" else args.round):
                bench.train_step()
            bench.infer(chunks=1 + args.round)
    peak = matmul_peak_flops_per_s()
    out = {}
    for bench in benches:
        step_s = statistics.median(bench.step_times)
        flops = update_step_flops(bench)
        out[bench.key] = {
            "warmup_s": warmup_s[bench.key],  # with compile_model: the compilation
            "steps_timed": len(bench.step_times),
            "step_ms": 1000 * step_s,
            "step_gflop": flops / 1e9,
            "matmul_peak_gflop_per_s": peak / 1e9,
            "torch_threads": torch.get_num_threads(),
            "mfu": flops / step_s / peak,
            "train_samples_per_s": args.batch_size / step_s,
            "latency_ms_median": 1000 * statistics.median(bench.latencies),
            "latency_ms_p10_p90": [1000 * q for q in statistics.quantiles(bench.latencies, n=10)[::8]],
        }
    return out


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


def _run_worker(root: Path, forwarded: list[str], *worker_args: str) -> object:
    cmd = [sys.executable, __file__, *forwarded, "--root", str(root), *worker_args]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    lines = [line for line in proc.stdout.splitlines() if line.startswith("RESULT ")]
    if proc.returncode != 0 or not lines:
        raise SystemExit(f"{' '.join(worker_args)} failed:\n{proc.stderr[-3000:]}")
    return json.loads(lines[-1][len("RESULT ") :])


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policies", default="mxt_plus,mxt,act")
    parser.add_argument("--preset", default="small", help="MXT+/MXT size preset (small or paper)")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--rounds", type=int, default=8, help="interleaved timing rounds")
    parser.add_argument("--round", type=int, default=5, help="MXT+/MXT training steps per round (ACT: 1)")
    parser.add_argument("--act-steps", type=int, default=3, help="training steps of the peak-memory runs")
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--load-batches", type=int, default=10)
    parser.add_argument("--num-workers", type=int, default=0)
    parser.add_argument("--image-size", type=int, default=96)
    parser.add_argument("--embodiments", default="xarm7,g1")
    parser.add_argument("--episodes", type=int, default=3, help="per embodiment")
    parser.add_argument("--frames", type=int, default=80)
    parser.add_argument(
        "--compare-action-masks",
        action="store_true",
        help="also time MXT+/MXT steps masking the loss with the current frame's action mask only",
    )
    parser.add_argument(
        "--compare-action-heads",
        action="store_true",
        help="also time MXT+/MXT with the flow-matching action expert (action_head=flow) against the L1 expert",
    )
    parser.add_argument(
        "--compare-action-frames",
        action="store_true",
        help="also time MXT+/MXT with chunk-relative EE-pose actions (action_frame=chunk_relative)",
    )
    parser.add_argument(
        "--compare-dream-sampling",
        action="store_true",
        help="also time MXT+ supervising one sampled dream offset per sample (dream_offset_sampling=one)",
    )
    parser.add_argument(
        "--compare-teacher-thread",
        action="store_true",
        help="also time MXT+ with its EMA teachers computing the dreaming targets inline (dream_teacher_thread=false)",
    )
    parser.add_argument(
        "--compare-compiled",
        action="store_true",
        help="also time MXT+/MXT under torch.compile (compile_model=true; compiling takes minutes)",
    )
    parser.add_argument(
        "--compare-bf16",
        action="store_true",
        help="also time every policy under bf16 CPU autocast (use_amp=true, as lerobot-train runs it), in a process "
        "of its own after the others",
    )
    parser.add_argument(
        "--inference-threads", type=int, default=0, help="torch threads of the latency measurement (0: the process's)"
    )
    parser.add_argument("--root", type=Path, help="an existing dataset written for this benchmark (else a temp one)")
    parser.add_argument("--json", type=Path, help="also write the results here")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    parser.add_argument("--interleave", help=argparse.SUPPRESS)
    parser.add_argument("--bf16-only", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)

    if args.worker:
        print("RESULT " + json.dumps(_measure(args.worker, args.root, args)), flush=True)
        return
    if args.interleave:
        print("RESULT " + json.dumps(_interleave(args.interleave.split(","), args.root, args)), flush=True)
        return

    with tempfile.TemporaryDirectory() as tmp:
        root = args.root or Path(tmp) / "dataset"
        if args.root is None:
            _write_dataset(root, args)
        forwarded = [a for a in (argv if argv is not None else sys.argv[1:]) if not a.startswith("--root")]
        results = [_run_worker(root, forwarded, "--worker", policy_type) for policy_type in args.policies.split(",")]
        timings = _run_worker(root, forwarded, "--interleave", args.policies)
        if args.compare_bf16:
            timings |= _run_worker(root, forwarded, "--interleave", args.policies, "--bf16-only")
    for result in results:
        result.update(timings[result["policy"]])
        if f"{result['policy']}/current_frame_mask" in timings:
            result["current_frame_mask_step_ms"] = timings[f"{result['policy']}/current_frame_mask"]["step_ms"]
        for variant in VARIANTS:
            if f"{result['policy']}/{variant}" in timings:
                result[variant] = timings[f"{result['policy']}/{variant}"]
        per_sample_s = 1 / result["train_samples_per_s"] + 1 / result["load_samples_per_s"]
        result["train_with_loading_samples_per_s"] = 1 / per_sample_s  # loading not overlapped (num_workers 0)
    _report(results, args)


def _report(results: list[dict], args: argparse.Namespace) -> None:
    import torch

    print(
        f"EgoX dataset {args.embodiments} {args.image_size}x{args.image_size}, batch {args.batch_size}, "
        f"MXT preset {args.preset}, torch threads {torch.get_num_threads()}, {os.cpu_count()} CPUs, "
        f"num_workers {args.num_workers}, inference threads {args.inference_threads or torch.get_num_threads()}; "
        "step and latency medians from one interleaved process"
    )
    header = (
        f"{'policy':10} {'params(M)':>9} {'train smp/s':>11} {'step ms':>8} {'steps':>5} {'load smp/s':>10} "
        f"{'train+load smp/s':>16} {'peak RSS MB':>11} {'chunk':>5} {'latency ms':>10} {'GFLOP/step':>10} {'MFU':>5}"
    )
    print(header)
    for r in results:
        print(
            f"{r['policy']:10} {r['params_m']:9.2f} {r['train_samples_per_s']:11.1f} {r['step_ms']:8.1f} "
            f"{r['steps_timed']:5d} {r['load_samples_per_s']:10.1f} {r['train_with_loading_samples_per_s']:16.1f} "
            f"{r['peak_rss_mb']:11.0f} {r['chunk_size']:5d} {r['latency_ms_median']:10.2f} {r['step_gflop']:10.2f} "
            f"{100 * r['mfu']:4.0f}%"
        )
    print(
        f"MFU: the update step's FLOPs (torch.utils.flop_counter, forward and backward) per step time, over this "
        f"machine's best fp32 matmul rate ({results[0]['matmul_peak_gflop_per_s']:.0f} GFLOP/s, "
        f"{MATMUL_PEAK_SIZE}x{MATMUL_PEAK_SIZE}, all {len(os.sched_getaffinity(0))} usable cores; the steps ran on "
        f"{results[0]['torch_threads']} torch threads; target >= 40%)"
    )
    by = {r["policy"]: r for r in results}
    if "mxt_plus" in by and "act" in by:
        ratio = by["mxt_plus"]["train_samples_per_s"] / by["act"]["train_samples_per_s"]
        with_loading = (
            by["mxt_plus"]["train_with_loading_samples_per_s"] / by["act"]["train_with_loading_samples_per_s"]
        )
        print(
            f"MXT+ / ACT (defaults) training samples/s: {ratio:.1f}x, with loading {with_loading:.1f}x (target >= 20x)"
        )
    if "mxt_plus" in by and "mxt" in by:
        extra = by["mxt_plus"]["step_ms"] / by["mxt"]["step_ms"] - 1
        print(f"dreaming adds {100 * extra:.0f}% to MXT's training step time (target <= 15%)")
        if "one_dream_offset" in by["mxt_plus"]:
            extra = by["mxt_plus"]["one_dream_offset"]["step_ms"] / by["mxt"]["step_ms"] - 1
            print(f"with one sampled dream offset per sample, dreaming adds {100 * extra:.0f}%")
        if "inline_teacher" in by["mxt_plus"]:
            extra = by["mxt_plus"]["inline_teacher"]["step_ms"] / by["mxt"]["step_ms"] - 1
            print(f"with the EMA teachers inline (no teacher thread), dreaming adds {100 * extra:.0f}%")
        if "compiled" in by["mxt_plus"] and "compiled" in by["mxt"]:
            plus, mxt = by["mxt_plus"]["compiled"], by["mxt"]["compiled"]
            print(
                f"compiled: dreaming adds {100 * (plus['step_ms'] / mxt['step_ms'] - 1):.0f}%; inference latency "
                f"per chunk MXT+ {plus['latency_ms_median']:.2f} ms, MXT {mxt['latency_ms_median']:.2f} ms "
                f"(target <= 5 ms); compiling took {plus['warmup_s']:.0f} s and {mxt['warmup_s']:.0f} s"
            )
        lat = by["mxt_plus"]["latency_ms_median"] / by["mxt"]["latency_ms_median"] - 1
        fmt = lambda r: "-".join(f"{v:.2f}" for v in r["latency_ms_p10_p90"])  # noqa: E731
        print(
            f"MXT+ vs MXT inference latency per chunk: {100 * lat:+.0f}% "
            f"(p10-p90 ms: MXT+ {fmt(by['mxt_plus'])}, MXT {fmt(by['mxt'])})"
        )
    for r in results:
        if "current_frame_mask_step_ms" in r:
            print(
                f"{r['policy']} step with per-chunk-step action masks {r['step_ms']:.1f} ms, with the current frame's "
                f"mask only {r['current_frame_mask_step_ms']:.1f} ms "
                f"({100 * (r['step_ms'] / r['current_frame_mask_step_ms'] - 1):+.0f}%)"
            )
    for r in results:
        for variant, option in VARIANTS.items():
            if variant not in r:
                continue
            timed = r[variant]
            option_text = ", ".join(f"{k}={v}" for k, v in option.items())
            print(
                f"{r['policy']} with {option_text}: inference latency per chunk {timed['latency_ms_median']:.2f} ms, "
                f"{timed['latency_ms_median'] / r['latency_ms_median']:.2f}x the default's "
                f"({r['latency_ms_median']:.2f} ms); training step {timed['step_ms']:.1f} ms, "
                f"{timed['step_ms'] / r['step_ms']:.2f}x the default's ({r['step_ms']:.1f} ms)"
            )
    if args.json:
        settings = {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()}
        args.json.write_text(json.dumps({"settings": settings, "results": results}, indent=2))


if __name__ == "__main__":
    main()

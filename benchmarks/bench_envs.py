"""Simulation figures: env steps/s with and without rendering, egox-collect frames/s, expert success id/ood.

    .venv/bin/python benchmarks/bench_envs.py                      # everything, 50 expert seeds per cell
    .venv/bin/python benchmarks/bench_envs.py --only speed --steps 200
    .venv/bin/python benchmarks/bench_envs.py --only experts --seeds 10 --workers 2 --json out.json
    .venv/bin/python benchmarks/bench_envs.py --compare before.json after.json   # expert rows that differ

Expert success: seeds 0..N-1 per (embodiment, task, variant), the env's default episode length, success and
the mean final score. Speed: a scripted expert drives the env (so contacts happen), timed over ``--steps`` steps.
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import os
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from unittest import mock

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np

from lerobot_egox.envs.registration import EMBODIMENT_NAMES, SIMULATED, TASK_NAMES, VARIANTS


def expert_episode(args: tuple[str, str, str, int]) -> tuple[bool, float, int]:
    """Run one expert episode without rendering: (success, final score, steps)."""
    from lerobot_egox.envs.egox_env import EgoXEnv
    from lerobot_egox.envs.rollout import expert_rollout

    embodiment, task, variant, seed = args
    env = EgoXEnv(embodiment, task, variant, obs_type="agent_pos")
    info, steps = {}, 0
    for step in expert_rollout(env, seed):
        info, steps = step.info, steps + 1
    return bool(info["is_success"]), float(info["score"]), steps


PREVIOUS_RENDER_QUALITY = {"shadowsize": 1024, "offsamples": 4}  # what EgoX rendered with before set_render_quality


def previous_render_quality(model, image_size) -> None:
    """The render quality EgoX used before ``scene.set_render_quality`` (4x multisampling, 1024 px shadows)."""
    for name, value in PREVIOUS_RENDER_QUALITY.items():
        setattr(model.vis.quality, name, value)


def bench_speed(embodiment: str, task: str, steps: int, render: bool, previous_quality: bool = False) -> float:
    """Env steps per second (expert actions, one env, this process); ``previous_quality`` renders as EgoX did
    before ``scene.set_render_quality``."""
    from lerobot_egox.envs.egox_env import EgoXEnv
    from lerobot_egox.envs.rollout import expert_rollout

    env = EgoXEnv(embodiment, task, "id", obs_type="pixels_agent_pos" if render else "agent_pos")
    quality = mock.patch("lerobot_egox.envs.egox_env.set_render_quality", previous_render_quality)
    with quality if previous_quality else contextlib.nullcontext():
        # Expert episodes one after the other (seeds 0, 1, ...); resets count toward the time.
        stream = itertools.chain.from_iterable(expert_rollout(env, seed) for seed in itertools.count())
        next(stream)  # renderer and caches warm
    start = time.perf_counter()
    for _ in itertools.islice(stream, steps):
        pass
    elapsed = time.perf_counter() - start
    env.close()
    return steps / elapsed


def bench_collect(embodiment: str, task: str, episodes: int) -> tuple[float, int]:
    """egox-collect throughput in recorded frames per second (rendering, encoding and writing included)."""
    from lerobot_egox.scripts.collect import collect

    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        counts = collect(Path(tmp) / "ds", embodiment, task, episodes=episodes, progress=False)
        elapsed = time.perf_counter() - start
    return counts["frames"] / elapsed, counts["frames"]


def expert_differences(before: dict, after: dict) -> list[str]:
    """The expert rows of two ``--json`` outputs that differ in success, failed seeds, mean score or mean steps,
    one line each (rows only one of them has included); empty when every row is identical."""
    lines = []
    old, new = before.get("experts", {}), after.get("experts", {})
    for key in sorted(set(old) | set(new)):
        a, b = old.get(key), new.get(key)
        if a is None or b is None:
            lines.append(f"{key}: only in {'the second' if a is None else 'the first'}")
        elif a != b:
            lines.append(
                f"{key}: {a['success']}/{a['episodes']} score {a['mean_score']:.5f} steps {a['mean_steps']:.2f} -> "
                f"{b['success']}/{b['episodes']} score {b['mean_score']:.5f} steps {b['mean_steps']:.2f}; failed seeds "
                f"{a['failed_seeds']} -> {b['failed_seeds']}"
            )
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--only", choices=["speed", "collect", "experts"], default=None)
    parser.add_argument("--embodiments", nargs="+", default=list(EMBODIMENT_NAMES))
    parser.add_argument("--tasks", nargs="+", default=list(TASK_NAMES))
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS))
    parser.add_argument("--steps", type=int, default=300, help="steps per speed measurement")
    parser.add_argument("--collect-episodes", type=int, default=2)
    parser.add_argument("--seeds", type=int, default=50, help="expert episodes per (embodiment, task, variant)")
    parser.add_argument("--workers", type=int, default=2, help="processes for the expert episodes (<= 2 here)")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures to this file")
    parser.add_argument(
        "--compare",
        type=Path,
        nargs=2,
        metavar=("BEFORE", "AFTER"),
        help="print the expert rows of two --json outputs that differ, run nothing",
    )
    args = parser.parse_args()
    if args.compare:
        before, after = (json.loads(path.read_text()) for path in args.compare)
        differences = expert_differences(before, after)
        print("\n".join(differences) if differences else f"all {len(before.get('experts', {}))} expert rows identical")
        return
    results: dict = {"cpu_count": os.cpu_count()}

    if args.only in (None, "speed"):
        print("\n## env steps/s (one env, one process; 96x96 rendering of the main camera)")
        print(f"{'embodiment':10s} {'task':6s} {'no render':>10s} {'render':>10s} {'previous quality':>17s}")
        results["speed"] = {}
        for emb in args.embodiments:
            for task in (t for t in args.tasks if t in SIMULATED[emb]):
                plain = bench_speed(emb, task, args.steps, render=False)
                rendered = bench_speed(emb, task, args.steps, render=True)
                previous = bench_speed(emb, task, args.steps, render=True, previous_quality=True)
                results["speed"][f"{emb}/{task}"] = {
                    "no_render": plain,
                    "render": rendered,
                    "render_previous_quality": previous,
                }
                print(f"{emb:10s} {task:6s} {plain:10.1f} {rendered:10.1f} {previous:17.1f}")

    if args.only in (None, "collect"):
        print(f"\n## egox-collect frames/s ({args.collect_episodes} successful episodes, 96x96 video)")
        results["collect"] = {}
        for emb in args.embodiments:
            for task in (t for t in args.tasks if t in SIMULATED[emb]):
                fps, frames = bench_collect(emb, task, args.collect_episodes)
                results["collect"][f"{emb}/{task}"] = {"frames_per_s": fps, "frames": frames}
                print(f"{emb:10s} {task:6s} {fps:8.1f} frames/s ({frames} frames)")

    if args.only in (None, "experts"):
        print(f"\n## expert success over seeds 0..{args.seeds - 1} (no rendering)")
        print(f"{'embodiment':10s} {'task':6s} {'variant':7s} {'success':>9s} {'score':>6s} {'steps':>6s}")
        results["experts"] = {}
        with ProcessPoolExecutor(max_workers=max(1, min(args.workers, 2))) as pool:
            for emb in args.embodiments:
                for task in (t for t in args.tasks if t in SIMULATED[emb]):
                    for variant in args.variants:
                        jobs = [(emb, task, variant, seed) for seed in range(args.seeds)]
                        runs = list(pool.map(expert_episode, jobs))
                        success = sum(r[0] for r in runs)
                        score = float(np.mean([r[1] for r in runs]))
                        steps = float(np.mean([r[2] for r in runs]))
                        failed = [seed for seed, r in enumerate(runs) if not r[0]]
                        results["experts"][f"{emb}/{task}/{variant}"] = {
                            "success": success,
                            "episodes": len(runs),
                            "mean_score": score,
                            "mean_steps": steps,
                            "failed_seeds": failed,
                        }
                        print(
                            f"{emb:10s} {task:6s} {variant:7s} {success:4d}/{len(runs):<4d} {score:6.3f} {steps:6.0f}"
                            f"  failed seeds: {failed}"
                        )
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()

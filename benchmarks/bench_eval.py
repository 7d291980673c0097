"""lerobot-eval speed: env steps/s of the stock ``lerobot-eval`` in the EgoX MuJoCo env, per policy.

    .venv/bin/python benchmarks/bench_eval.py                           # MXT+, MXT, ACT; xarm7 sort; batch 2
    .venv/bin/python benchmarks/bench_eval.py --policies mxt_plus --batch-sizes 1,2 --episodes 4

Each policy is made by one ``lerobot-train`` step on a generated EgoX dataset (its weights do not matter for speed),
then run by ``lerobot-eval`` for ``--episodes`` episodes of ``--episode-length`` steps. env steps/s is episodes x
episode length over lerobot-eval's own ``eval_s`` (its rollout loop: env steps with rendering, policy inference,
video frames and their encoding, closing the envs); the whole ``lerobot-eval`` wall time, start-up included, and
its peak memory (PSS summed over lerobot-eval and its env processes, ``process_memory.py``) are printed next to it.
``--episodes`` must be a multiple of every batch size (lerobot-eval runs whole batches). An
untrained policy never ends an episode early; the script checks that no episode succeeded, since a success would
end it.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import tempfile
import time
from pathlib import Path

from process_memory import PeakMemory

os.environ.setdefault("MUJOCO_GL", "egl")

REPO_ID = "local/bench_eval"
TRAIN_FRAMES = 60  # frames per generated episode; longer than MXT+'s dreaming offsets and ACT's chunk


def make_checkpoint(policy: str, dataset: Path, out: Path, log: Path) -> Path:
    """One lerobot-train step of ``policy`` on ``dataset``; the saved ``pretrained_model`` folder."""
    from lerobot_egox.commands import cpu_train_env, lerobot_train_command, run_command
    from lerobot_egox.experiment.plans import CPU_POLICY_ARGS

    command = lerobot_train_command(
        dataset, out, CPU_POLICY_ARGS[policy], steps=1, batch_size=2, repo_id=REPO_ID, num_workers=0, save_freq=1
    )
    run_command(command, log=log, env=cpu_train_env(policy))
    return out / "checkpoints" / "last" / "pretrained_model"


def time_eval(checkpoint: Path, args: argparse.Namespace, batch_size: int, out: Path, log: Path) -> dict:
    """lerobot-eval of ``checkpoint``: env steps/s over its rollout loop and the wall time of the whole command."""
    from lerobot_egox.commands import lerobot_eval_command
    from lerobot_egox.experiment.plans import EVAL_SEED

    command = lerobot_eval_command(
        checkpoint,
        out,
        args.embodiment,
        args.task,
        n_episodes=args.episodes,
        batch_size=batch_size,
        image_size=(args.image_size, args.image_size),
        episode_length=args.episode_length,
        seed=EVAL_SEED,
    )
    env = os.environ | ({"OMP_NUM_THREADS": str(args.torch_threads)} if args.torch_threads else {})
    start = time.perf_counter()
    with log.open("a") as stream:
        process = subprocess.Popen(command, env=env, stdout=stream, stderr=subprocess.STDOUT)
        memory = PeakMemory(process.pid)
        status = process.wait()
    peak_mb = memory.stop()
    wall_s = time.perf_counter() - start
    if status != 0:
        raise SystemExit(f"lerobot-eval exited with status {status}; its output is in {log}")
    overall = json.loads((out / "eval_info.json").read_text())["overall"]
    if overall["pc_success"]:
        raise SystemExit(f"an episode succeeded and ended early, so the step count is unknown (see {log})")
    env_steps = args.episodes * args.episode_length
    return {
        "env_steps_per_s": env_steps / overall["eval_s"],
        "eval_s": overall["eval_s"],
        "wall_s": wall_s,
        "peak_pss_mib": peak_mb,
    }


def main() -> None:
    from lerobot_egox.synthetic import write_synthetic_dataset

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--policies", default="mxt_plus,mxt,act")
    parser.add_argument("--embodiment", default="xarm7")
    parser.add_argument("--task", default="sort")
    parser.add_argument("--batch-sizes", default="2", help="comma-separated eval.batch_size values")
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--episode-length", type=int, default=100, help="env steps per episode")
    parser.add_argument("--image-size", type=int, default=96)
    parser.add_argument(
        "--torch-threads", type=int, default=0, help="OMP_NUM_THREADS of lerobot-eval (0: torch's default)"
    )
    parser.add_argument("--json", type=Path, help="also write the results here")
    args = parser.parse_args()
    batch_sizes = [int(b) for b in args.batch_sizes.split(",")]
    if args.episode_length < 1 or any(b < 1 or args.episodes % b for b in batch_sizes):
        parser.error("--episode-length must be positive and --episodes a multiple of every --batch-sizes value")

    results = []
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        dataset = write_synthetic_dataset(
            work / "data",
            embodiments=(args.embodiment,),
            episodes=2,
            frames=TRAIN_FRAMES,
            image_size=(args.image_size, args.image_size),
            repo_id=REPO_ID,
        )
        print(
            f"{'policy':9s} {'batch':>5s} {'env steps/s':>11s} {'eval_s':>7s} {'wall s':>7s} {'peak MiB':>8s}",
            flush=True,
        )
        for policy in args.policies.split(","):
            checkpoint = make_checkpoint(policy, dataset, work / f"train_{policy}", work / f"train_{policy}.log")
            for batch_size in batch_sizes:
                name = f"eval_{policy}_{batch_size}"
                row = {"policy": policy, "batch_size": batch_size}
                row |= time_eval(checkpoint, args, batch_size, work / name, work / f"{name}.log")
                results.append(row)
                print(
                    f"{policy:9s} {batch_size:5d} {row['env_steps_per_s']:11.1f} {row['eval_s']:7.1f} "
                    f"{row['wall_s']:7.1f} {row['peak_pss_mib']:8.0f}",
                    flush=True,
                )
    if args.json:
        settings = {key: value for key, value in vars(args).items() if key != "json"}
        args.json.write_text(json.dumps({"cpu_count": os.cpu_count(), "args": settings, "results": results}, indent=2))


if __name__ == "__main__":
    main()

"""``egox-demo``: the whole EgoX loop on one small job, with the stock LeRobot CLIs doing training and evaluation.

1. record scripted-expert demonstrations in MuJoCo (``egox-collect``),
2. check them against the contract (``egox-validate``) and save a rerun recording of one episode (``egox-viz``),
3. train MXT+ on them with ``lerobot-train --policy.type=mxt_plus``,
4. evaluate the checkpoint in the same task with ``lerobot-eval --env.type=egox``.

The defaults (Z1 Scoop, 25 demonstrations, 3,000 steps at batch 32 with a cosine learning-rate schedule, 10
evaluation episodes) took 16 minutes on a 2-core CPU and succeeded in 6 of the 10 evaluation episodes
(docs/mxt_plus.md, "The demo").
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

from lerobot_egox.commands import (
    CPU_NUM_WORKERS,
    cpu_train_env,
    lerobot_eval_command,
    lerobot_train_command,
    run_command,
)
from lerobot_egox.experiment.plans import EVAL_SEED
from lerobot_egox.experiment.results import eval_summary
from lerobot_egox.scripts import collect, validate, viz

EVAL_BATCH_SIZE = 2  # environments lerobot-eval steps at once, one per core


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="egox-demo", description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", type=Path, default=Path("outputs/demo"), help="folder for every output")
    parser.add_argument("--embodiment", default="z1")
    parser.add_argument("--task", default="scoop")
    parser.add_argument("--episodes", type=int, default=25, help="expert demonstrations to record")
    parser.add_argument("--steps", type=int, default=3000, help="lerobot-train optimisation steps")
    parser.add_argument("--batch_size", type=int, default=32, help="lerobot-train batch size")
    parser.add_argument("--eval_episodes", type=int, default=10)
    args = parser.parse_args(argv)

    root = args.root.absolute()
    name = f"{args.embodiment}_{args.task}"
    data = root / "data" / name
    if not data.exists():
        print(f"[1/4] recording {args.episodes} expert episodes of {args.embodiment} {args.task}", flush=True)
        collect.main(
            [
                "--embodiment",
                args.embodiment,
                "--task",
                args.task,
                "--episodes",
                str(args.episodes),
                "--root",
                str(data),
            ]
        )
    print("[2/4] validating and visualising", flush=True)
    if validate.main(["--root", str(data)]) != 0:
        return 1
    viz.main(["--root", str(data), "--episode", "0", "--save", str(root / f"{name}_episode0.rrd")])

    train_dir = root / "train" / f"mxt_plus_{name}"
    if not train_dir.exists():
        print(f"[3/4] training MXT+ for {args.steps} steps with lerobot-train", flush=True)
        policy_args = ["--policy.type=mxt_plus", "--policy.lr_schedule=cosine"]
        command = lerobot_train_command(
            data, train_dir, policy_args, args.steps, args.batch_size, num_workers=CPU_NUM_WORKERS
        )
        run_command(command, env=cpu_train_env("mxt_plus"))
    eval_dir = root / "eval" / f"mxt_plus_{name}"
    print("[4/4] evaluating with lerobot-eval", flush=True)
    shutil.rmtree(eval_dir, ignore_errors=True)  # lerobot-eval refuses an existing output dir
    policy_path = train_dir / "checkpoints" / "last" / "pretrained_model"
    run_command(
        lerobot_eval_command(
            policy_path,
            eval_dir,
            args.embodiment,
            args.task,
            n_episodes=args.eval_episodes,
            batch_size=EVAL_BATCH_SIZE,
            seed=EVAL_SEED,
        )
    )
    summary, videos = eval_summary(eval_dir / "eval_info.json")
    low, high = summary["ci95"]
    print(
        f"\nEgoX demo done: data {data}, rerun recording {root / f'{name}_episode0.rrd'}, policy {train_dir}.\n"
        f"After {args.steps} training steps: success {100 * summary['success_rate']:.0f}% over "
        f"{summary['n_episodes']} episodes (95% Wilson interval {100 * low:.0f}-{100 * high:.0f}%), mean task score "
        f"{summary['score']:.2f}, on evaluation seeds from {EVAL_SEED} (never collected).\n"
        f"Rollout videos: {Path(videos[0]).parent if videos else eval_dir / 'videos'}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Does a policy learn the task? Success rates of MXT+ and stock ACT trained for the same wall-clock budget.

For each target (embodiment:task, ``id`` variant): collects expert demos with ``egox-collect`` (seeds from 0),
trains each policy with the stock ``lerobot-train`` at batch 32 (2 workers, its fastest thread count) for a fixed
wall-clock budget (checkpoints every ``--checkpoint-every`` steps; the run is stopped when the budget is spent),
then evaluates ``--curve-points`` checkpoints spread over the run, the last included, with the stock
``lerobot-eval`` on seeds from 100,000 (never used for collection). ``--fit-check`` also evaluates the last
checkpoint on the collection seeds (the demonstrated scenes): success there but not on new seeds points at data,
failure on both at what the policy learned from its demos (capacity, samples seen, chunking, control). Prints, per
policy and checkpoint: steps, samples seen, success rate with its 95% Wilson interval and the mean task score;
writes ``results.json`` under ``--out``, keeping the rows of earlier runs there with other settings. Policies
train one after the other, never side by side, so each gets the machine alike. Stages already done under
``--out`` are skipped.

With ``--pretrain`` each policy is first pretrained on a mixture of other (embodiment, task) pairs
(``--pretrain-demos`` each, merged with ``egox-merge``, ``--pretrain-steps`` steps), then finetuned on the target's
demos from that checkpoint (``--policy.path``), as ``egox-experiment`` does; ``--retarget-hand`` collects the
mixture's human demos with their fingertips retargeted to that robot hand's joints, for
``--policy.human_hand_tokenizer``.

    .venv/bin/python benchmarks/bench_learning.py --targets xarm7:sort,z1:scoop --demos 50 --minutes 60
    .venv/bin/python benchmarks/bench_learning.py --targets xarm7:sort --policies mxt_plus --demos 25 --steps 3000 \
        --pretrain human:sort,human:scoop,xarm7:scoop --retarget-hand xarm7 \
        --extra-args="--policy.human_hand_tokenizer=xarm7" --label human_hand
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

from lerobot_egox.embodiments import RETARGET_HANDS
from lerobot_egox.experiment.plans import CPU_POLICY_ARGS

BATCH_SIZE = 32
UNBOUNDED_STEPS = 10_000_000  # lerobot-train's --steps; the wall-clock budget stops the run first


def _collect(embodiment: str, task: str, demos: int, root: Path, log: Path, retarget_hand: str | None = None) -> None:
    from lerobot_egox.commands import console_script, run_command
    from lerobot_egox.experiment.plans import COLLECT_SEED

    if root.exists():
        return
    command = [console_script("egox-collect"), f"--embodiment={embodiment}", f"--task={task}", "--variant=id"]
    command += [f"--episodes={demos}", f"--seed={COLLECT_SEED}", f"--root={root}"]
    if retarget_hand is not None and embodiment == "human":
        command.append(f"--retarget_hand={retarget_hand}")
    run_command(command, log=log)


def _pretrain_mixture(pairs: list[str], demos: int, retarget_hand: str | None, out: Path) -> Path:
    """The merged dataset of ``demos`` demos of each EMBODIMENT:TASK pair (collected first where missing)."""
    from lerobot_egox.commands import console_script, run_command

    hand = f"_hand_{retarget_hand}" if retarget_hand else ""
    mixture = out / "data" / f"mix_{'_'.join(p.replace(':', '-') for p in pairs)}_{demos}{hand}"
    if mixture.exists():
        return mixture
    parts = []
    for pair in pairs:
        embodiment, task = pair.split(":")
        part_hand = hand if embodiment == "human" else ""
        part = out / "data" / f"{embodiment}_{task}_{demos}{part_hand}"
        _collect(embodiment, task, demos, part, out / "logs" / f"collect_{part.name}.log", retarget_hand)
        parts.append(part)
    run_command(
        [console_script("egox-merge"), "--roots", *map(str, parts), f"--out={mixture}"],
        log=out / "logs" / f"merge_{mixture.name}.log",
    )
    return mixture


def _train(
    policy: str,
    policy_args: list[str],
    data: Path,
    out: Path,
    minutes: float | None,
    steps: int | None,
    checkpoint_every: int,
    log: Path,
) -> dict:
    """``lerobot-train`` of ``policy`` (its flags: ``policy_args``) until the wall-clock budget of ``minutes`` is
    spent (``None``: until its ``steps`` are done) or ``steps`` are done; returns the run's record."""
    from lerobot_egox.commands import CPU_NUM_WORKERS, cpu_train_env, lerobot_train_command
    from lerobot_egox.experiment.plans import TRAIN_SEED

    record_path = out.parent / f"{out.name}.json"
    if record_path.exists():
        return json.loads(record_path.read_text())
    shutil.rmtree(out, ignore_errors=True)  # an interrupted run restarts: its budget is wall-clock time
    command = lerobot_train_command(
        data,
        out,
        policy_args,
        steps or UNBOUNDED_STEPS,
        BATCH_SIZE,
        num_workers=CPU_NUM_WORKERS,
        save_freq=checkpoint_every,
        seed=TRAIN_SEED,
    )
    log.parent.mkdir(parents=True, exist_ok=True)
    start = time.monotonic()
    with log.open("w") as stream:
        stream.write("$ " + " ".join(command) + "\n")
        stream.flush()
        process = subprocess.Popen(
            command,
            stdout=stream,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            env=os.environ | cpu_train_env(policy),
        )
        try:
            process.wait(timeout=None if minutes is None else minutes * 60)
            if process.returncode != 0 or steps is None:
                raise RuntimeError(f"lerobot-train ended before its budget (status {process.returncode}); see {log}")
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGTERM)
            process.wait()
    # Checkpoint folders are named by step, zero-padded to the digits of --steps.
    checkpoints = sorted((p.name for p in (out / "checkpoints").iterdir() if p.name.isdigit()), key=int)
    if not checkpoints:
        raise RuntimeError(f"no checkpoint within {minutes} minutes; lower --checkpoint-every (see {log})")
    record = {"policy": policy, "policy_args": policy_args, "wall_s": time.monotonic() - start}
    record |= {"checkpoints": checkpoints, "batch_size": BATCH_SIZE}
    record_path.write_text(json.dumps(record, indent=2))
    return record


def _row_key(row: dict) -> tuple:
    """What makes two result rows the same measurement."""
    settings = ("target", "policy", "extra_args", "demos", "minutes", "steps_limit", "pretrain", "pretrain_steps")
    return (*(str(row.get(k)) for k in settings), row.get("step"), row.get("eval_seeds"))


def _spread(steps: list[str], points: int) -> list[str]:
    """``points`` checkpoint folders evenly spread over the run, the last included."""
    if points >= len(steps):
        return steps
    return sorted({steps[round((len(steps) - 1) * (i + 1) / points)] for i in range(points)}, key=int)


def _evaluate(checkpoint: Path, embodiment: str, task: str, episodes: int, seed: int, out: Path, log: Path) -> dict:
    from lerobot_egox.commands import lerobot_eval_command, run_command
    from lerobot_egox.experiment.results import eval_summary

    info = out / "eval_info.json"
    if not info.exists():
        shutil.rmtree(out, ignore_errors=True)  # lerobot-eval refuses an existing output dir
        command = lerobot_eval_command(
            checkpoint, out, embodiment, task, variant="id", n_episodes=episodes, batch_size=2, seed=seed
        )
        run_command(command, log=log)
    return eval_summary(info, seed)[0]


def main() -> None:
    from lerobot_egox.experiment.plans import COLLECT_SEED, EVAL_SEED

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--targets", default="xarm7:sort,z1:scoop", help="comma-separated EMBODIMENT:TASK")
    parser.add_argument("--policies", default="mxt_plus,act", help=f"comma-separated, of {sorted(CPU_POLICY_ARGS)}")
    parser.add_argument("--demos", type=int, default=50)
    parser.add_argument(
        "--minutes", type=float, default=60.0, help="wall-clock budget of each target training (a pretraining has none)"
    )
    parser.add_argument(
        "--steps",
        type=int,
        help="stop lerobot-train at this step if the budget lasts (a --policy.lr_schedule=cosine reaches zero here)",
    )
    parser.add_argument(
        "--extra-args",
        default="",
        help='space-separated lerobot-train flags added for every policy (pass as --extra-args="--policy.x=1 ...")',
    )
    parser.add_argument("--label", default="", help="suffix of the run names, to tell runs with --extra-args apart")
    parser.add_argument("--checkpoint-every", type=int, default=500, help="steps")
    parser.add_argument("--curve-points", type=int, default=3, help="checkpoints evaluated per run")
    parser.add_argument("--eval-episodes", type=int, default=20)
    parser.add_argument(
        "--fit-check", action="store_true", help="also evaluate the last checkpoint on the collection seeds"
    )
    parser.add_argument("--pretrain", default="", help="comma-separated EMBODIMENT:TASK of a pretraining mixture")
    parser.add_argument("--pretrain-demos", type=int, default=16, help="demos of each pretraining pair")
    parser.add_argument("--pretrain-steps", type=int, default=3000)
    parser.add_argument(
        "--retarget-hand",
        choices=RETARGET_HANDS,
        help="collect the mixture's human demos retargeted to this hand (read with --policy.human_hand_tokenizer)",
    )
    parser.add_argument("--out", type=Path, default=Path("outputs/bench_learning"))
    args = parser.parse_args()
    extra_args = args.extra_args.split()
    pretrain = [pair for pair in args.pretrain.split(",") if pair]
    if args.retarget_hand and not any(pair.startswith("human:") for pair in pretrain):
        parser.error("--retarget-hand retargets the human demos of a --pretrain mixture, which has none")

    out = args.out.absolute()
    results = out / "results.json"
    earlier = json.loads(results.read_text()) if results.exists() else []
    rows: list[dict] = []
    print(f"{'target':<12} {'policy':<9} {'step':>6} {'samples':>8} {'success % (95% CI)':>20} {'score':>6} eval seeds")
    for target in args.targets.split(","):
        embodiment, task = target.split(":")
        if target in pretrain:
            parser.error(f"the pretraining mixture holds the target {target} (its demos would be the target's own)")
        data = out / "data" / f"{embodiment}_{task}_{args.demos}"
        _collect(embodiment, task, args.demos, data, out / "logs" / f"collect_{data.name}.log")
        for policy in args.policies.split(","):
            label = f"_{args.label}" if args.label else ""
            policy_args = [*CPU_POLICY_ARGS[policy], *extra_args]
            if pretrain:
                mixture = _pretrain_mixture(pretrain, args.pretrain_demos, args.retarget_hand, out)
                pretrained = f"pretrain_{policy}_{mixture.name}_{args.pretrain_steps}steps{label}"
                _train(
                    policy,
                    policy_args,
                    mixture,
                    out / "train" / pretrained,
                    None,
                    args.pretrain_steps,
                    args.pretrain_steps,
                    out / "logs" / f"train_{pretrained}.log",
                )
                checkpoint = out / "train" / pretrained / "checkpoints" / "last" / "pretrained_model"
                policy_args = [f"--policy.path={checkpoint}", *extra_args]
                label = f"_from_{pretrained}"
            name = f"{policy}_{data.name}_{args.minutes:g}min"
            name += (f"_{args.steps}steps" if args.steps else "") + label
            train_dir = out / "train" / name
            record = _train(
                policy,
                policy_args,
                data,
                train_dir,
                args.minutes,
                args.steps,
                args.checkpoint_every,
                out / "logs" / f"train_{name}.log",
            )
            evaluations = [(folder, EVAL_SEED) for folder in _spread(record["checkpoints"], args.curve_points)]
            if args.fit_check:
                evaluations.append((record["checkpoints"][-1], COLLECT_SEED))
            for folder, seed in evaluations:
                step = int(folder)
                checkpoint = train_dir / "checkpoints" / folder / "pretrained_model"
                seen = "" if seed == EVAL_SEED else "_collection_seeds"
                eval_dir = out / "eval" / f"{name}_{folder}{seen}"
                result = _evaluate(
                    checkpoint,
                    embodiment,
                    task,
                    min(args.eval_episodes, args.demos) if seen else args.eval_episodes,
                    seed,
                    eval_dir,
                    out / "logs" / f"eval_{eval_dir.name}.log",
                )
                row = {"target": target, "policy": policy, "extra_args": args.extra_args, "demos": args.demos}
                if pretrain:
                    row |= {"pretrain": args.pretrain, "pretrain_demos": args.pretrain_demos}
                    row |= {"pretrain_steps": args.pretrain_steps, "retarget_hand": args.retarget_hand}
                row |= {"minutes": args.minutes, "steps_limit": args.steps}
                row |= {"step": step, "samples": step * BATCH_SIZE, "train_wall_s": record["wall_s"], **result}
                row["eval_seeds"] = "collection" if seen else "held_out"
                rows.append(row)
                low, high = result["ci95"]
                print(
                    f"{target:<12} {policy:<9} {step:>6} {step * BATCH_SIZE:>8} "
                    f"{100 * row['success_rate']:>6.0f} ({100 * low:>3.0f}-{100 * high:>3.0f}){'':>6} "
                    f"{row['score']:>6.3f} {row['eval_seeds']}",
                    flush=True,
                )
                kept = [r for r in earlier if _row_key(r) not in {_row_key(new) for new in rows}]
                results.write_text(json.dumps(kept + rows, indent=2) + "\n")


if __name__ == "__main__":
    main()

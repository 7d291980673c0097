"""The stages of the protocol (collect, merge, train, eval) as command lines, each keyed by its inputs and settings.

Every path in a command is relative to the run folder (commands run there), so a stage's key depends only on the
tool it runs, its arguments and its input stages' keys, and the stage's folder ``<kind>/<slug>-<key>`` changes
whenever any of them does.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

from lerobot_egox.commands import console_script, lerobot_eval_command, lerobot_train_command
from lerobot_egox.envs.registration import SIMULATED, VARIANTS
from lerobot_egox.experiment.plans import (
    COLLECT_ATTEMPTS_PER_DEMO,
    COLLECT_FRAMES_AFTER_SUCCESS,
    COLLECT_SEED,
    EVAL_SEED,
    TRAIN_SEED,
    Plan,
    Target,
)

KEY_LENGTH = 10  # hex digits of the key in a stage's folder name
OUTPUT_NAMES = {"collect": "data", "merge": "data", "train": "train", "eval": "eval"}
STAGE_KINDS = tuple(OUTPUT_NAMES)
CHECKPOINT = Path("checkpoints") / "last" / "pretrained_model"
OUTPUT_PLACEHOLDER = "<output>"


@dataclass(frozen=True)
class Stage:
    """One command of the protocol. ``directory`` (relative to the run folder) holds its output, log and record."""

    name: str
    kind: str
    command: tuple[str, ...]
    inputs: tuple[str, ...]
    key: str
    directory: str
    estimate_s: float
    info: dict = field(default_factory=dict, hash=False, compare=False)
    # Environment variables of the command (speed settings such as OMP_NUM_THREADS, not part of the key).
    env: dict[str, str] = field(default_factory=dict, hash=False, compare=False)

    @property
    def output(self) -> str:
        """The tool's output folder (a dataset root, a lerobot-train or lerobot-eval output dir)."""
        return f"{self.directory}/{OUTPUT_NAMES[self.kind]}"

    @property
    def checkpoint(self) -> str:
        """The final checkpoint of a train stage."""
        return f"{self.output}/{CHECKPOINT.as_posix()}"


def stage_key(kind: str, command: list[str], input_keys: list[str]) -> str:
    """sha256 of the tool's name, its arguments (output path left out) and the input stages' keys."""
    payload = {"kind": kind, "tool": Path(command[0]).name, "args": command[1:], "inputs": input_keys}
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()


class _Graph:
    """Stages in the order they must run (inputs first); a stage built twice with the same key is kept once."""

    def __init__(self) -> None:
        self.stages: dict[str, Stage] = {}

    def add(
        self, kind, name, build_command, inputs: list[Stage], estimate_s: float, env: dict | None = None, **info
    ) -> Stage:
        input_keys = [stage.key for stage in inputs]
        key = stage_key(kind, build_command(OUTPUT_PLACEHOLDER), input_keys)
        slug = name.split("/", 1)[1].replace("/", "_")
        directory = f"{kind}/{slug}-{key[:KEY_LENGTH]}"
        command = build_command(f"{directory}/{OUTPUT_NAMES[kind]}")
        stage = Stage(
            name, kind, tuple(command), tuple(s.name for s in inputs), key, directory, estimate_s, info, env or {}
        )
        known = self.stages.get(name)
        if known is not None and known.key != key:
            raise ValueError(f"two different stages named {name}")
        self.stages[name] = stage
        return stage


# The order of a target's cells: the stock ACT baseline, the costliest training on the CPU, comes last.
CELL_ORDER: tuple[str, ...] = ("mxt_plus_scratch", "mxt_plus_pretrained", "mxt_pretrained", "act")


def build_stages(plan: Plan) -> list[Stage]:
    """Every stage of ``plan`` in a runnable order.

    For each target: its id-variant demos; ``act`` and ``mxt_plus_scratch`` trained on them only;
    ``mxt_plus_pretrained`` (and, for the Fig. 4 Scoop targets, ``mxt_pretrained``) pretrained on the plan's
    embodiments, the human included, on both tasks without the held-out targets, then finetuned on them; each
    policy evaluated in every variant. The order serves one cell at a time (``cells_first``), so that a run
    stopped by ``--max_hours`` or a kill leaves finished cells and at most one unfinished one.
    """
    last_collect_seed = plan.collect_seeds()[1]
    if last_collect_seed >= EVAL_SEED:
        raise ValueError(f"collection seeds reach {last_collect_seed}, the evaluation seeds start at {EVAL_SEED}")
    graph = _Graph()

    def collect(embodiment: str, task: str, demos: int) -> Stage:
        def command(output: str) -> list[str]:
            args = [
                console_script("egox-collect"),
                f"--embodiment={embodiment}",
                f"--task={task}",
                "--variant=id",
                f"--episodes={demos}",
                f"--root={output}",
                f"--seed={COLLECT_SEED}",
                f"--max_attempts={COLLECT_ATTEMPTS_PER_DEMO * demos}",
                f"--frames_after_success={COLLECT_FRAMES_AFTER_SUCCESS}",
                "--image_size",
                str(plan.image_size[0]),
                str(plan.image_size[1]),
            ]
            if plan.collect_max_steps:
                args.append(f"--max_steps={plan.collect_max_steps}")
            if plan.keep_failed:
                args.append("--keep_failed")
            return args

        estimate = plan.collect_estimate_s(embodiment, task, demos)
        return graph.add(
            "collect", f"collect/{embodiment}_{task}_{demos}", command, [], estimate, embodiment=embodiment, task=task
        )

    def train(
        name: str,
        dataset: Stage,
        policy_args: list[str],
        policy_type: str,
        steps: int,
        inputs,
        mixture: bool = False,
        **info,
    ):
        def command(output: str) -> list[str]:
            return lerobot_train_command(
                dataset.output,
                output,
                policy_args,
                steps,
                plan.batch_size,
                repo_id=f"local/{dataset.name.split('/', 1)[1]}",
                device=plan.device,
                num_workers=plan.num_workers,
                save_freq=min(plan.checkpoint_every, steps),
                log_freq=max(1, min(50, steps)),
                seed=TRAIN_SEED,
            )

        estimate = plan.train_estimate_s(policy_type, steps, mixture=mixture)
        env = plan.train_env(policy_type)
        return graph.add(
            "train",
            name,
            command,
            [dataset, *inputs],
            estimate,
            env,
            steps=steps,
            policy_type=policy_type,
            mixture=mixture,
            **info,
        )

    def pretraining(holdout: tuple[Target, ...]) -> dict[str, Stage]:
        held = {(t.embodiment, t.task) for t in holdout}
        suffix = "" if plan.pretraining == "shared" else f"_without_{holdout[0].name}"
        datasets = [
            collect(embodiment, task, plan.pretrain_demos)
            for embodiment in plan.pretrain_embodiments
            for task in SIMULATED[embodiment]
            if (embodiment, task) not in held
        ]

        def merge_command(output: str) -> list[str]:
            return [console_script("egox-merge"), "--roots", *(d.output for d in datasets), f"--out={output}"]

        mix = graph.add("merge", f"merge/pretrain_mix{suffix}", merge_command, datasets, 10.0 + 2.0 * len(datasets))
        policies = {"mxt_plus": "mxt_plus_pretrained"}
        if any(t.in_fig4 for t in holdout):
            policies["mxt"] = "mxt_pretrained"
        return {
            method: train(
                f"pretrain/{policy_type}{suffix}",
                mix,
                [f"--policy.type={policy_type}", *plan.mxt_args],
                policy_type,
                plan.pretrain_steps,
                [],
                mixture=True,
                held_out=[str(t) for t in holdout],
            )
            for policy_type, method in policies.items()
        }

    def evaluate(target: Target, method: str, policy: Stage, variant: str) -> Stage:
        def command(output: str) -> list[str]:
            return lerobot_eval_command(
                policy.checkpoint,
                output,
                target.embodiment,
                target.task,
                variant=variant,
                n_episodes=plan.eval_episodes,
                batch_size=plan.eval_batch_size,
                device=plan.device,
                image_size=plan.image_size,
                episode_length=plan.eval_episode_length,
                seed=EVAL_SEED,
            )

        estimate = plan.eval_estimate_s(target.embodiment, target.task)
        where = {"embodiment": target.embodiment, "task": target.task, "method": method, "variant": variant}
        return graph.add("eval", f"eval/{method}/{target.name}/{variant}", command, [policy], estimate, **where)

    pretrained: dict[Target, dict[str, Stage]] = {}
    if plan.pretraining == "shared":
        shared = pretraining(plan.targets)
        pretrained = {t: shared for t in plan.targets}
    else:
        pretrained = {t: pretraining((t,)) for t in plan.targets}

    for target in plan.targets:
        demos = collect(target.embodiment, target.task, plan.target_demos)
        where = {"embodiment": target.embodiment, "task": target.task}
        policies = {
            "act": train(f"train/act/{target.name}", demos, list(plan.act_args), "act", plan.target_steps, [], **where),
            "mxt_plus_scratch": train(
                f"train/mxt_plus_scratch/{target.name}",
                demos,
                ["--policy.type=mxt_plus", *plan.mxt_args],
                "mxt_plus",
                plan.target_steps,
                [],
                **where,
            ),
        }
        for method, pretrain in pretrained[target].items():
            if method == "mxt_pretrained" and not target.in_fig4:
                continue
            policy_type = method.removesuffix("_pretrained")
            policies[method] = train(
                f"train/{method}/{target.name}",
                demos,
                [f"--policy.path={pretrain.checkpoint}", *plan.finetune_args],
                policy_type,
                plan.finetune_steps,
                [pretrain],
                **where,
            )
        for method, policy in policies.items():
            for variant in VARIANTS:
                evaluate(target, method, policy, variant)
    return cells_first(list(graph.stages.values()), plan.targets)


def cells_first(stages: list[Stage], targets: tuple[Target, ...]) -> list[Stage]:
    """``stages`` reordered so that each evaluation directly follows the stages it needs that have not yet run.

    Cells come target by target in the plan's order and, within a target, in ``CELL_ORDER``: a training runs
    right before its evaluations, and a shared input (demos, the pretraining) right before its first user.
    """
    by_name = {stage.name: stage for stage in stages}
    ordered: dict[str, Stage] = {}

    def visit(stage: Stage) -> None:
        if stage.name not in ordered:
            for name in stage.inputs:
                visit(by_name[name])
            ordered[stage.name] = stage

    rank = {method: index for index, method in enumerate(CELL_ORDER)}
    place = {(t.embodiment, t.task): index for index, t in enumerate(targets)}
    evals = [stage for stage in stages if stage.kind == "eval"]  # sorted() is stable: variants keep their order
    for stage in sorted(evals, key=lambda s: (place[s.info["embodiment"], s.info["task"]], rank[s.info["method"]])):
        visit(stage)
    for stage in stages:  # stages no evaluation needs
        visit(stage)
    return list(ordered.values())

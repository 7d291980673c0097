"""The plans of ``egox-experiment``: targets, data and training budgets, seeds, and the cost model of the dry run.

A plan fixes everything a run depends on; a stage's cache key is computed from the command lines a plan yields,
so changing any budget here re-runs exactly the stages it affects.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from lerobot_egox.commands import CPU_NUM_WORKERS, cpu_train_env
from lerobot_egox.envs.registration import DEFAULT_EPISODE_STEPS, EMBODIMENT_NAMES, SIMULATED, TASK_NAMES
from lerobot_egox.scripts.collect import DEFAULT_ATTEMPTS_PER_EPISODE, DEFAULT_FRAMES_AFTER_SUCCESS

# The paper's Fig. 4 (embodiment dreaming ablation) evaluates MXT against MXT+ on Scoop for these embodiments.
FIG4_TASK = "scoop"
FIG4_EMBODIMENTS: tuple[str, ...] = ("xarm7", "locoman", "z1")
# The robot embodiments the paper evaluates; the simulated human only provides pretraining data.
ROBOT_EMBODIMENTS: tuple[str, ...] = tuple(e for e in EMBODIMENT_NAMES if e != "human")
METHODS: tuple[str, ...] = ("act", "mxt_plus_scratch", "mxt_plus_pretrained", "mxt_pretrained")
FIG3_METHODS: tuple[str, ...] = ("act", "mxt_plus_scratch", "mxt_plus_pretrained")
FIG4_METHODS: tuple[str, ...] = ("mxt_pretrained", "mxt_plus_pretrained")

# Seeds. egox-collect resets attempt i of a dataset with seed COLLECT_SEED + i and makes at most
# COLLECT_ATTEMPTS_PER_DEMO x demos attempts; lerobot-eval 0.6.1 resets episode i with seed --seed + i
# (lerobot_eval.py eval_policy: range(start_seed + batch_ix * num_envs, ...)). EVAL_SEED lies above every
# collection seed a plan can use (checked in build_stages), so no evaluation scene was ever demonstrated.
COLLECT_SEED = 0
COLLECT_ATTEMPTS_PER_DEMO = DEFAULT_ATTEMPTS_PER_EPISODE  # egox-collect's own default
# egox-collect's own default, passed explicitly so that it is part of every collection stage's key
COLLECT_FRAMES_AFTER_SUCCESS = DEFAULT_FRAMES_AFTER_SUCCESS
EVAL_SEED = 100_000
TRAIN_SEED = 1000

# Measured costs on the 2-core CPU machine this was developed on (seconds); the dry run's estimates come from them.
# The collection and env speeds predate the faster render quality (envs/scene.set_render_quality), so they are
# upper bounds on time: on xArm7 and Z1 a rendered step is now 1.7-2.1x as fast (docs/simulation.md).
# Collection frames/s: docs/simulation.md "Figures" (benchmarks/bench_envs.py --only collect, 96x96, 2026-12-14).
COLLECT_FRAMES_PER_S: dict[tuple[str, str], float] = {
    ("g1", "sort"): 19.4,
    ("g1", "scoop"): 14.8,
    ("r1lite", "sort"): 21.5,
    ("r1lite", "scoop"): 16.1,
    ("xarm7", "sort"): 21.4,
    ("xarm7", "scoop"): 15.3,
    ("locoman", "sort"): 25.3,
    ("locoman", "scoop"): 18.3,
    ("z1", "sort"): 26.0,
    ("z1", "scoop"): 19.0,
    ("human", "sort"): 16.2,
    ("human", "scoop"): 14.3,
}
# Env steps/s with 96x96 rendering: docs/simulation.md "Figures" (bench_envs.py --only speed, 2026-12-14).
ENV_STEPS_PER_S: dict[tuple[str, str], float] = {
    ("g1", "sort"): 21.6,
    ("g1", "scoop"): 15.9,
    ("r1lite", "sort"): 24.9,
    ("r1lite", "scoop"): 16.5,
    ("xarm7", "sort"): 24.7,
    ("xarm7", "scoop"): 18.0,
    ("locoman", "sort"): 34.0,
    ("locoman", "scoop"): 21.1,
    ("z1", "sort"): 36.7,
    ("z1", "scoop"): 21.9,
    ("human", "sort"): 19.3,
    ("human", "scoop"): 15.2,
}
# Start-up of one CLI process (imports, dataset and policy construction): egox-collect 10-13 s, lerobot-train 14 s,
# lerobot-eval 17 s for the smoke plan's tiny jobs at load average 2.6 (2026-12-16).
PROCESS_START_S = 15.0


@dataclass(frozen=True)
class Target:
    """A target (embodiment, task): its demos are collected in the ``id`` variant and it is evaluated in both."""

    embodiment: str
    task: str

    @classmethod
    def parse(cls, text: str) -> Target:
        """``"xarm7:scoop"`` -> ``Target("xarm7", "scoop")``, with a message naming the valid choices."""
        embodiment, sep, task = text.partition(":")
        if not sep or embodiment not in ROBOT_EMBODIMENTS or task not in TASK_NAMES:
            raise ValueError(
                f"target {text!r} is not EMBODIMENT:TASK with EMBODIMENT one of {list(ROBOT_EMBODIMENTS)} "
                f"and TASK one of {list(TASK_NAMES)}"
            )
        if task not in SIMULATED[embodiment]:
            raise ValueError(f"target {text!r}: {embodiment} has no simulated {task} task")
        return cls(embodiment, task)

    @property
    def name(self) -> str:
        return f"{self.embodiment}_{self.task}"

    def __str__(self) -> str:
        return f"{self.embodiment}:{self.task}"

    @property
    def in_fig4(self) -> bool:
        """Whether the MXT ablation (Fig. 4) is run for this target."""
        return self.task == FIG4_TASK and self.embodiment in FIG4_EMBODIMENTS


@dataclass(frozen=True)
class Plan:
    """Budgets and settings of one run of the protocol.

    ``pretraining`` is ``"shared"`` (one pretraining holding out every target's (embodiment, task) at once,
    stricter than the paper) or ``"per_target"`` (one pretraining per target holding out only that target, as
    in the paper). Training costs are seconds per optimisation step on this kind of 2-core CPU.
    """

    name: str
    description: str
    targets: tuple[Target, ...]
    target_demos: int
    pretrain_demos: int
    pretrain_embodiments: tuple[str, ...] = EMBODIMENT_NAMES
    pretraining: str = "shared"
    image_size: tuple[int, int] = (96, 96)
    collect_max_steps: int = 0  # 0: the task's episode length
    keep_failed: bool = False
    pretrain_steps: int = 5000
    target_steps: int = 2000
    finetune_steps: int = 2000
    batch_size: int = 8
    num_workers: int = 1
    checkpoint_every: int = 1000
    eval_episodes: int = 10
    eval_batch_size: int = 1
    eval_episode_length: int = 0  # 0: the task's episode length
    device: str = "cpu"
    mxt_args: tuple[str, ...] = ()
    act_args: tuple[str, ...] = ()
    finetune_args: tuple[str, ...] = ()
    cpu_threads: bool = False  # lerobot-train on each policy's fastest torch thread count (commands.cpu_train_env)
    step_s: dict[str, float] = field(default_factory=dict)  # seconds per training step on one target, by policy type
    # seconds per step on the pretraining mixture (a batch of every embodiment), by policy type; default step_s
    pretrain_step_s: dict[str, float] = field(default_factory=dict)
    policy_step_s: float = 0.0  # seconds of policy inference per env step in evaluation
    cost_source: str = ""

    def __post_init__(self) -> None:
        if self.pretraining not in ("shared", "per_target"):
            raise ValueError(f"plan {self.name}: pretraining is 'shared' or 'per_target', not {self.pretraining!r}")
        if "human" not in self.pretrain_embodiments:
            raise ValueError(f"plan {self.name}: the pretraining mixture must include the simulated human")

    def with_targets(self, targets: tuple[Target, ...]) -> Plan:
        """The same plan on other targets."""
        return replace(self, targets=targets)

    def collect_seeds(self) -> tuple[int, int]:
        """The first and last seed any collection of the plan may reset with (``--max_attempts`` of the largest)."""
        demos = max(self.target_demos, self.pretrain_demos)
        return COLLECT_SEED, COLLECT_SEED + COLLECT_ATTEMPTS_PER_DEMO * demos - 1

    def episode_steps(self, task: str, *, evaluation: bool) -> int:
        """Frames of one episode (the task's length unless the plan cuts it)."""
        cut = self.eval_episode_length if evaluation else self.collect_max_steps
        return cut or DEFAULT_EPISODE_STEPS[task]

    def collect_estimate_s(self, embodiment: str, task: str, demos: int) -> float:
        """Upper bound of an egox-collect run: every episode at full length, at the measured frames/s."""
        frames = demos * self.episode_steps(task, evaluation=False)
        return PROCESS_START_S + frames / COLLECT_FRAMES_PER_S[(embodiment, task)]

    def train_env(self, policy_type: str) -> dict[str, str]:
        """Environment variables of a ``lerobot-train`` run of ``policy_type``."""
        return cpu_train_env(policy_type) if self.cpu_threads else {}

    def train_estimate_s(self, policy_type: str, steps: int, *, mixture: bool = False) -> float:
        """A lerobot-train run of ``steps`` steps, on the pretraining mixture or on one target's demos."""
        costs = self.pretrain_step_s if mixture else {}
        return PROCESS_START_S + steps * costs.get(policy_type, self.step_s[policy_type])

    def eval_estimate_s(self, embodiment: str, task: str) -> float:
        """Upper bound of a lerobot-eval run: every episode at full length (success ends an episode early)."""
        steps = self.eval_episodes * self.episode_steps(task, evaluation=True)
        return PROCESS_START_S + steps * (1.0 / ENV_STEPS_PER_S[(embodiment, task)] + self.policy_step_s)


CHUNK_SIZE = 30  # MXT+'s default chunk; ACT is given the same chunk and action steps
N_ACTION_STEPS = 10
ACT_ARGS = (
    "--policy.type=act",
    "--policy.pretrained_backbone_weights=null",
    f"--policy.chunk_size={CHUNK_SIZE}",
    f"--policy.n_action_steps={N_ACTION_STEPS}",
)
# Stock ACT cut down for CPU (19 M parameters): the cpu plan's and the benchmarks' baseline.
CPU_ACT_ARGS = (*ACT_ARGS, "--policy.dim_model=256", "--policy.dim_feedforward=1024")
# lerobot-train's policy flags of each trainable type at the CPU sizes (MXT+ and MXT at their default preset).
CPU_POLICY_ARGS: dict[str, tuple[str, ...]] = {
    "mxt_plus": ("--policy.type=mxt_plus",),
    "mxt": ("--policy.type=mxt",),
    "act": CPU_ACT_ARGS,
}

COSINE_SCHEDULE_ARGS = ("--policy.lr_schedule=cosine",)  # warm-up, then cosine to zero at --steps

PLANS: dict[str, Plan] = {
    "smoke": Plan(
        name="smoke",
        description="the whole protocol on one target with tiny budgets: a test of the pipeline, not of the method",
        targets=(Target("z1", "scoop"),),
        target_demos=1,
        pretrain_demos=1,
        pretrain_embodiments=("human", "z1"),
        image_size=(32, 32),
        collect_max_steps=24,
        keep_failed=True,
        pretrain_steps=2,
        target_steps=2,
        finetune_steps=2,
        batch_size=2,
        num_workers=0,
        checkpoint_every=1,
        eval_episodes=1,
        eval_episode_length=12,
        act_args=(*ACT_ARGS, "--policy.dim_model=32", "--policy.dim_feedforward=64", "--policy.n_encoder_layers=1"),
        step_s={"act": 0.3, "mxt_plus": 0.3, "mxt": 0.3},
        policy_step_s=0.02,
        cost_source="process start-up measured with the smoke plan on the 2-core CPU machine (2026-12-16)",
    ),
    "cpu": Plan(
        name="cpu",
        description=(
            "the three Fig. 4 Scoop targets and two Sort targets with one shared pretraining, 50 target demos and "
            "batch 32 as in the learning benchmark (docs/mxt_plus.md, Learning), sized for at most 12 hours on a "
            "2-core CPU; every stage under two hours"
        ),
        targets=(
            Target("xarm7", "scoop"),
            Target("locoman", "scoop"),
            Target("z1", "scoop"),
            Target("r1lite", "sort"),
            Target("g1", "sort"),
        ),
        target_demos=50,
        pretrain_demos=16,
        pretrain_steps=8000,
        target_steps=3000,
        finetune_steps=3000,
        batch_size=32,
        num_workers=CPU_NUM_WORKERS,
        cpu_threads=True,
        checkpoint_every=2000,
        eval_episodes=10,
        eval_batch_size=2,
        # A short budget ends on an annealed learning rate instead of whichever constant-rate checkpoint comes last
        # (Z1 Scoop at a constant rate: 13/20, 2/20, 11/20 at steps 4,000, 6,000, 8,000; docs/mxt_plus.md).
        mxt_args=COSINE_SCHEDULE_ARGS,
        finetune_args=COSINE_SCHEDULE_ARGS,
        act_args=CPU_ACT_ARGS,
        # Batch 32, each stage alone on the machine. ACT 1.0 s per step (2026-12-16). The third cpu run's stages
        # (docs/results/exp_cpu/stages.json, 2026-12-18): 3,000 finetuning steps on xArm7 Scoop in 7m08s (MXT+) and
        # 5m38s (MXT); 8,000 pretraining steps on the mixture of seven (embodiment, task) datasets in 45m13s and 34m21s
        step_s={"act": 1.0, "mxt_plus": 0.14, "mxt": 0.11},
        pretrain_step_s={"mxt_plus": 0.34, "mxt": 0.26},
        policy_step_s=0.004,  # a 12 ms chunk every 10 env steps (docs/mxt_plus.md), ACT 39 ms at its chunk of 100
        cost_source=(
            "collection and env speeds from docs/simulation.md, training step costs of lerobot-train at batch 32 "
            "measured alone on the 2-core CPU (ACT 2026-12-16, MXT+ and MXT in the cpu run of 2026-12-18)"
        ),
    ),
    "paper": Plan(
        name="paper",
        description=(
            "all ten robot targets, 50 demos each, the paper preset, one pretraining per target holding out only "
            "that target (the paper's protocol); for a GPU machine"
        ),
        targets=tuple(Target(e, t) for e in ROBOT_EMBODIMENTS for t in TASK_NAMES),
        target_demos=50,
        pretrain_demos=50,
        pretraining="per_target",
        pretrain_steps=50_000,
        target_steps=20_000,
        finetune_steps=20_000,
        batch_size=32,
        num_workers=4,
        checkpoint_every=5000,
        eval_episodes=50,
        eval_batch_size=10,
        device="cuda",
        mxt_args=("--policy.preset=paper",),
        act_args=ACT_ARGS,
        finetune_args=("--policy.optimizer_lr=1e-4",),
        # paper preset on this CPU at batch 8 (docs/mxt_plus.md, bench_policies.py) scaled to batch 32; the dry run
        # estimates the time on this machine, a GPU is far faster
        step_s={"act": 4 * 1.344, "mxt_plus": 4 * 0.817, "mxt": 4 * 0.695},
        policy_step_s=0.004,
        cost_source="docs/mxt_plus.md (bench_policies.py, batch 8) scaled linearly to batch 32",
    ),
}

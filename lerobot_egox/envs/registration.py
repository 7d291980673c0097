"""The one registry of the simulation: embodiments (robot model and expert tuning), tasks (task class and default
expert), and their Gymnasium ids.

An embodiment is registered once, keyed by its :class:`~lerobot_egox.embodiments.EmbodimentSpec` name, with
:func:`register_embodiment`; its MJCF is compiled then and every name the spec and the robot model refer to (joints,
actuators, sites, bodies, camera) is checked against it, so a misspelt joint fails at import with a clear error. A
task is registered once, keyed by its class's ``name``, with :func:`register_task`. Every registered task is
simulated on every registered embodiment. See ``docs/extending.md``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import TYPE_CHECKING

import gymnasium as gym
import mujoco
import numpy as np

from lerobot_egox.envs.robot import RobotModel
from lerobot_egox.envs.scene import model_xml
from lerobot_egox.envs.tasks import Task

if TYPE_CHECKING:
    from lerobot_egox.envs.egox_env import EgoXEnv
    from lerobot_egox.envs.experts.base import Expert

ExpertFactory = Callable[["EgoXEnv", np.random.Generator], "Expert"]
VARIANTS: tuple[str, ...] = ("id", "ood")
ENTRY_POINT = "lerobot_egox.envs.egox_env:EgoXEnv"


@dataclass(frozen=True)
class SimulatedEmbodiment:
    """An embodiment as simulated: its robot model and, per task name, the expert tuned for it (a task missing here
    uses the task's default expert)."""

    robot: RobotModel
    experts: Mapping[str, ExpertFactory] = field(default_factory=lambda: MappingProxyType({}))

    @property
    def name(self) -> str:
        return self.robot.spec.name


@dataclass(frozen=True)
class SimulatedTask:
    """A task as simulated: its class (``task.name`` is the key), its episode length in control steps at
    ``layout.FPS``, and the expert used on embodiments that tune none for it (None: such embodiments have no
    expert, and asking for one raises)."""

    task: type[Task]
    episode_steps: int
    expert: ExpertFactory | None = None

    @property
    def name(self) -> str:
        return self.task.name


EMBODIMENTS: dict[str, SimulatedEmbodiment] = {}
TASKS: dict[str, SimulatedTask] = {}
# Views kept in step with the registry: embodiment -> its task names, and task -> episode length.
SIMULATED: dict[str, tuple[str, ...]] = {}
DEFAULT_EPISODE_STEPS: dict[str, int] = {}


def gym_id(embodiment: str, task: str, variant: str) -> str:
    """The registered Gymnasium id, e.g. ``egox/xarm7-sort-id-v0``."""
    return f"egox/{embodiment}-{task}-{variant}-v0"


def missing_names(robot: RobotModel, model: mujoco.MjModel) -> dict[str, list[str]]:
    """Per kind (joint, actuator, site, body, camera), the names ``robot`` (and its spec) uses that ``model`` lacks."""
    spec = robot.spec
    wanted = {
        mujoco.mjtObj.mjOBJ_JOINT: [*spec.joint_names, *spec.ee_joint_names, *robot.actuated_joints, *robot.home],
        mujoco.mjtObj.mjOBJ_ACTUATOR: list(robot.actuated_joints),
        mujoco.mjtObj.mjOBJ_SITE: [s for ee in robot.end_effectors for s in (ee.ee_site, *ee.keypoint_sites)],
        mujoco.mjtObj.mjOBJ_BODY: [b for b in (robot.body_frame, robot.tool_body) if b],
        mujoco.mjtObj.mjOBJ_CAMERA: [robot.camera],
    }
    couplings = [c for ee in robot.end_effectors for c in ee.coupled]
    wanted[mujoco.mjtObj.mjOBJ_JOINT] += [j for c in couplings for j in (c.follower, c.leader)]
    missing = {}
    for kind, names in wanted.items():
        lacking = sorted({n for n in names if mujoco.mj_name2id(model, kind, n) < 0})
        if lacking:
            missing[kind.name.removeprefix("mjOBJ_").lower()] = lacking
    return missing


def check_robot(robot: RobotModel) -> None:
    """Compile the robot's MJCF alone and check every name its spec and model use; ValueError naming them."""
    name = robot.spec.name
    try:
        model = mujoco.MjModel.from_xml_string(model_xml(robot))
    except ValueError as err:
        raise ValueError(f"the MJCF of embodiment {name!r} does not compile: {err}") from err
    missing = missing_names(robot, model)
    if missing:
        listed = "; ".join(f"{kind} {', '.join(names)}" for kind, names in missing.items())
        raise ValueError(
            f"embodiment {name!r}: its EmbodimentSpec or RobotModel names what its MJCF lacks: {listed}. "
            "Name the MJCF elements exactly as the spec's joint_names / ee_joint_names and the model's "
            "end effectors, camera, body_frame and tool_body say (every actuator is named after its joint)."
        )


def register_embodiment(embodiment: SimulatedEmbodiment) -> None:
    """Add an embodiment to the simulation (after checking its MJCF) and register its Gymnasium ids."""
    if embodiment.name in EMBODIMENTS:
        raise ValueError(f"embodiment {embodiment.name!r} is already registered")
    check_robot(embodiment.robot)
    unknown = sorted(set(embodiment.experts) - set(TASKS))
    if unknown:
        raise ValueError(f"embodiment {embodiment.name!r} tunes experts for unregistered task(s) {unknown}")
    EMBODIMENTS[embodiment.name] = embodiment
    _refresh()


def register_task(task: SimulatedTask) -> None:
    """Add a task to the simulation (on every embodiment) and register its Gymnasium ids."""
    if not task.name:
        raise ValueError(f"{task.task.__name__} has no name: set the class attribute `name`")
    if task.name in TASKS:
        raise ValueError(f"task {task.name!r} is already registered")
    TASKS[task.name] = task
    _refresh()


def _refresh() -> None:
    """Bring the views and the Gymnasium registry up to date with the registry."""
    SIMULATED.clear()
    SIMULATED.update({name: tuple(TASKS) for name in EMBODIMENTS})
    DEFAULT_EPISODE_STEPS.clear()
    DEFAULT_EPISODE_STEPS.update({name: task.episode_steps for name, task in TASKS.items()})
    for embodiment in EMBODIMENTS:
        for task in TASKS.values():
            for variant in VARIANTS:
                env_id = gym_id(embodiment, task.name, variant)
                if env_id not in gym.registry:
                    gym.register(
                        env_id,
                        entry_point=ENTRY_POINT,
                        max_episode_steps=task.episode_steps,
                        kwargs={"embodiment": embodiment, "task": task.name, "variant": variant},
                    )


def simulated_embodiment(name: str) -> SimulatedEmbodiment:
    """The registered embodiment ``name``, or a ValueError listing the registered ones."""
    try:
        return EMBODIMENTS[name]
    except KeyError:
        raise ValueError(f"no simulated embodiment {name!r}; simulated: {list(EMBODIMENTS)}") from None


def simulated_task(name: str) -> SimulatedTask:
    """The registered task ``name``, or a ValueError listing the registered ones."""
    try:
        return TASKS[name]
    except KeyError:
        raise ValueError(f"unknown task {name!r}; known: {list(TASKS)}") from None


def expert_factory(embodiment: str, task: str) -> ExpertFactory:
    """The expert of ``task`` on ``embodiment``: the embodiment's tuned one, else the task's default; raises
    ValueError if there is neither."""
    factory = simulated_embodiment(embodiment).experts.get(task) or simulated_task(task).expert
    if factory is None:
        raise ValueError(
            f"no expert for task {task!r} on embodiment {embodiment!r}: give the task a default expert "
            f"(SimulatedTask.expert) or the embodiment one (SimulatedEmbodiment.experts[{task!r}])"
        )
    return factory


def _register_builtins() -> None:
    from lerobot_egox.envs import experts, scoop, sort
    from lerobot_egox.envs.experts import g1 as g1_experts
    from lerobot_egox.envs.experts import human as human_experts
    from lerobot_egox.envs.experts import locoman as locoman_experts
    from lerobot_egox.envs.experts import r1lite as r1lite_experts
    from lerobot_egox.envs.experts import z1 as z1_experts
    from lerobot_egox.envs.robots import g1, human, locoman, r1lite, xarm7, z1

    register_task(SimulatedTask(sort.SortTask, episode_steps=400, expert=experts.SortExpert))  # ~27 s
    register_task(SimulatedTask(scoop.ScoopTask, episode_steps=450, expert=experts.scoop_expert))  # ~30 s
    for robot, tuned in (
        (human, human_experts.EXPERTS),
        (g1, g1_experts.EXPERTS),
        (r1lite, r1lite_experts.EXPERTS),
        (xarm7, {}),
        (locoman, locoman_experts.EXPERTS),
        (z1, z1_experts.EXPERTS),
    ):
        register_embodiment(SimulatedEmbodiment(robot.build(), MappingProxyType(tuned)))


_register_builtins()
EMBODIMENT_NAMES: tuple[str, ...] = tuple(EMBODIMENTS)  # the built-in ones; EMBODIMENTS also has later additions
TASK_NAMES: tuple[str, ...] = tuple(TASKS)

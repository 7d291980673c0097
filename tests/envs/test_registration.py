"""The simulation registry and its extension points, as docs/extending.md describes them.

A throw-away embodiment (a five-joint arm with a parallel gripper) and a throw-away task (lift a cube) are defined
here, registered, and run in the env, with their expert and through ``egox-collect``; names that the MJCF lacks and
a task without an expert fail with clear errors.
"""

from __future__ import annotations

from collections.abc import Iterator

import gymnasium as gym
import mujoco
import numpy as np
import pytest

from lerobot_egox import embodiments
from lerobot_egox.embodiments import RIGHT, EmbodimentSpec, add_embodiment, next_free_id
from lerobot_egox.envs import registration
from lerobot_egox.envs.configuration_egox import EgoXEnvConfig
from lerobot_egox.envs.egox_env import EgoXEnv
from lerobot_egox.envs.experts import make_expert
from lerobot_egox.envs.experts.base import PRE_GRASP, UP, Expert
from lerobot_egox.envs.registration import SimulatedEmbodiment, SimulatedTask, register_embodiment, register_task
from lerobot_egox.envs.robot import TABLE_HEIGHT, EndEffector, RobotModel, camera_mount_xml, coupling_xml
from lerobot_egox.envs.robots import parallel_gripper
from lerobot_egox.envs.rollout import expert_rollout
from lerobot_egox.envs.tasks import (
    Evaluation,
    Task,
    bodies_touched_by_robot,
    robot_body_mask,
    set_free_pose,
)
from lerobot_egox.scripts import collect
from lerobot_egox.validation import validate_dataset

# ---- a small arm with a gripper -------------------------------------------------------------------------------
ARM_JOINTS = ("tiny_yaw", "tiny_shoulder", "tiny_elbow", "tiny_wrist", "tiny_roll")
AXES = ("0 0 1", "0 1 0", "0 1 0", "0 1 0", "1 0 0")
LINKS = ((0.0, 0.0, 0.1), (0.0, 0.0, 0.05), (0.3, 0.0, 0.0), (0.25, 0.0, 0.0), (0.05, 0.0, 0.0))  # joint offsets, m
HOME = (0.0, -0.8, 1.6, 0.77, 0.0)  # the gripper pointing down, 0.1 m above the table at x 0.38
BASE_POS = (0.0, 0.0, TABLE_HEIGHT)
PREFIX = "right_"
GRIPPER = parallel_gripper.GripperSize()


def tiny_spec(name: str, joint_names: tuple[str, ...] = ARM_JOINTS) -> EmbodimentSpec:
    return EmbodimentSpec(
        name=name,
        id=next_free_id(),
        handedness=RIGHT,
        keypoint_names=("finger_a_contact", "finger_b_contact"),
        joint_names=joint_names,
        ee_joint_names=(f"{PREFIX}gripper",),
        description="A five-joint arm with a parallel gripper, for the registry test.",
    )


def tiny_arm(spec: EmbodimentSpec) -> RobotModel:
    """The arm on the table, a fixed camera behind it; every actuator a position servo named after its joint."""
    xml = (
        f'<body name="tiny_gripper" pos="0.04 0 0" quat="0 0.707107 0 0.707107" gravcomp="1">'
        f"{parallel_gripper.gripper_xml(PREFIX, GRIPPER)}</body>"
    )
    for joint, axis, (x, y, z) in reversed(list(zip(ARM_JOINTS, AXES, LINKS, strict=True))):
        link = '<geom type="capsule" fromto="0 0 0 0.04 0 0" size="0.03" mass="0.3" rgba="0.8 0.8 0.8 1"/>'
        xml = (
            f'<body name="{joint}_link" pos="{x} {y} {z}" gravcomp="1">'
            f'<joint name="{joint}" axis="{axis}" range="-3 3" armature="0.05" damping="1"/>{link}{xml}</body>'
        )
    x, y, z = BASE_POS
    worldbody = f'<body name="tiny_base" pos="{x} {y} {z}"><geom type="cylinder" size="0.05 0.05"/>{xml}</body>'
    opened, closed = parallel_gripper.postures(GRIPPER)
    lead, _ = parallel_gripper.joint_names(PREFIX)
    effector = EndEffector(
        side="right",
        arm_joints=ARM_JOINTS,
        ee_site=f"{PREFIX}gripper_site",
        keypoint_sites=parallel_gripper.keypoint_sites(PREFIX),
        ee_joints=(lead,),
        open_posture=opened,
        closed_posture=closed,
        coupled=parallel_gripper.coupling(PREFIX),
        grasp_depth=GRIPPER.pad_depth,
    )
    actuators = "".join(f'<position name="{j}" joint="{j}" kp="3000" dampratio="1"/>' for j in ARM_JOINTS)
    actuators += parallel_gripper.actuator_xml(PREFIX, GRIPPER, kp=2000)
    excludes = f'<exclude body1="tiny_base" body2="tiny_yaw_link"/>{parallel_gripper.contact_exclude_xml(PREFIX)}'
    return RobotModel(
        spec=spec,
        worldbody=camera_mount_xml((0.0, 0.3, TABLE_HEIGHT + 0.58), (0.4, 0.0, TABLE_HEIGHT)) + worldbody,
        actuators=actuators,
        end_effectors=(effector,),
        home=dict(zip(ARM_JOINTS, HOME, strict=True)) | {lead: opened[0]},
        extra=f"<contact>{excludes}</contact>{coupling_xml((effector,))}",
    )


# ---- a task: lift the cube -------------------------------------------------------------------------------------
CUBE_HALF = 0.02  # m
LIFT = 0.03  # m above its resting height: lifted


class LiftTask(Task):
    """Lift a cube placed at random in front of the robot by 3 cm. Score: touched and lifted, averaged."""

    name = "tiny_lift"

    def xml(self) -> str:
        return (
            f'<body name="obj_cube" pos="-1 0 0.1"><freejoint/><geom name="obj_cube" type="box" '
            f'size="{CUBE_HALF} {CUBE_HALF} {CUBE_HALF}" density="500" condim="4" rgba="0.9 0.2 0.2 1"/></body>'
        )

    def reset(self, model: mujoco.MjModel, data: mujoco.MjData, rng: np.random.Generator) -> None:
        self._robot = robot_body_mask(model)
        xy = (0.36 + rng.uniform(-0.02, 0.02), rng.uniform(-0.04, 0.04))
        set_free_pose(model, data, "obj_cube", (*xy, TABLE_HEIGHT + CUBE_HALF))
        self._touched = self._lifted = False

    def evaluate(self, model: mujoco.MjModel, data: mujoco.MjData) -> Evaluation:
        touched = model.body("obj_cube").id in bodies_touched_by_robot(model, data, self._robot)
        self._touched |= touched
        self._lifted |= bool(data.body("obj_cube").xpos[2] > TABLE_HEIGHT + CUBE_HALF + LIFT)
        credits = {"touched": float(self._touched), "lifted": float(self._lifted)}
        return Evaluation(float(np.mean(list(credits.values()))), self._lifted, credits)

    @property
    def instruction(self) -> str:
        return "Lift the red cube."


class LiftExpert(Expert):
    """Come down on the cube from above, close the gripper, lift."""

    def __init__(self, env: EgoXEnv, rng: np.random.Generator, side: str | None = None) -> None:
        super().__init__(env, rng, side)
        self._script = self.script()

    def plan(self) -> bool:
        return next(self._script, False)

    def script(self) -> Iterator[bool]:
        cube = self.env.data.body("obj_cube").xpos.copy()
        grasp = cube + UP * self.ee.grasp_depth
        self.move(grasp + UP * 0.08, self.palm_down(0.0), PRE_GRASP)
        self.move(grasp, speed=0.15)
        self.grip(1.0, steps=10)
        self.move(grasp + UP * 0.1, speed=0.15)
        yield True


@pytest.fixture
def scratch_registry():
    """The registries as they were before the test, afterwards (and the Gymnasium ids it added gone)."""
    saved = {
        (module, name): dict(getattr(module, name))
        for module, name in (
            (embodiments, "EMBODIMENTS"),
            (embodiments, "_BY_ID"),
            (registration, "EMBODIMENTS"),
            (registration, "TASKS"),
            (registration, "SIMULATED"),
            (registration, "DEFAULT_EPISODE_STEPS"),
        )
    }
    ids = set(gym.registry)
    yield
    for (module, name), content in saved.items():
        getattr(module, name).clear()
        getattr(module, name).update(content)
    for env_id in set(gym.registry) - ids:
        del gym.registry[env_id]


def add_tiny_arm(name: str, experts: dict | None = None) -> None:
    spec = tiny_spec(name)
    add_embodiment(spec)
    register_embodiment(SimulatedEmbodiment(tiny_arm(spec), experts or {}))


def test_a_new_embodiment_and_task_run_in_the_env_with_their_expert_and_in_egox_collect(scratch_registry, tmp_path):
    register_task(SimulatedTask(LiftTask, episode_steps=60, expert=LiftExpert))
    add_tiny_arm("tiny_arm")
    assert registration.SIMULATED["tiny_arm"] == ("sort", "scoop", "tiny_lift")
    assert registration.gym_id("tiny_arm", "tiny_lift", "id") in gym.registry

    env = EgoXEnv("tiny_arm", "tiny_lift", obs_type="agent_pos")
    assert isinstance(make_expert(env, np.random.default_rng(0)), LiftExpert)
    steps = list(expert_rollout(env, seed=0))
    assert steps[-1].terminated and steps[-1].info["is_success"] and len(steps) < 60
    assert np.count_nonzero(steps[0].observation["agent_pos"]) > 0

    root = tmp_path / "tiny_lift"
    argv = ["--embodiment=tiny_arm", "--task=tiny_lift", "--episodes=2", f"--root={root}", "--image_size", "32", "32"]
    assert collect.main(argv) == 0
    assert validate_dataset(root) == []
    assert EgoXEnvConfig(embodiment="tiny_arm", task="tiny_lift").gym_id == registration.gym_id(
        "tiny_arm", "tiny_lift", "id"
    )


def test_mjcf_names_are_checked_when_an_embodiment_is_registered(scratch_registry):
    spec = tiny_spec("tiny_typo", joint_names=(*ARM_JOINTS[:-1], "tiny_rol"))
    robot = tiny_arm(spec)
    with pytest.raises(ValueError, match=r"'tiny_typo'.*joint tiny_rol"):
        register_embodiment(SimulatedEmbodiment(robot))
    assert "tiny_typo" not in registration.EMBODIMENTS


def test_an_expert_tuned_for_an_unregistered_task_is_refused(scratch_registry):
    spec = tiny_spec("tiny_juggler")
    with pytest.raises(ValueError, match=r"unregistered task\(s\) \['juggle'\]"):
        register_embodiment(SimulatedEmbodiment(tiny_arm(spec), {"juggle": LiftExpert}))


def test_a_task_without_an_expert_raises_instead_of_borrowing_another(scratch_registry):
    class NoExpertTask(LiftTask):
        name = "tiny_no_expert"

    register_task(SimulatedTask(NoExpertTask, episode_steps=10))
    env = EgoXEnv("xarm7", "tiny_no_expert", obs_type="agent_pos")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="no expert for task 'tiny_no_expert' on embodiment 'xarm7'"):
        make_expert(env, np.random.default_rng(0))


def test_every_builtin_embodiment_has_an_expert_for_every_task():
    for embodiment, tasks in registration.SIMULATED.items():
        for task in tasks:
            assert callable(registration.expert_factory(embodiment, task))
    with pytest.raises(ValueError, match="no simulated embodiment 'robby'"):
        registration.simulated_embodiment("robby")
    with pytest.raises(ValueError, match="already registered"):
        register_embodiment(registration.EMBODIMENTS["xarm7"])

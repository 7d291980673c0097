"""Assemble a robot and a task into one MuJoCo model (table, floor, lights), compiled once per process and key."""

from __future__ import annotations

from functools import cache

import mujoco

from lerobot_egox import layout
from lerobot_egox.envs.robot import TABLE_HEIGHT, RobotModel

SUBSTEPS = 30  # physics steps per control step
TIMESTEP = 1.0 / (layout.FPS * SUBSTEPS)
TABLE_FAR_EDGE = 0.95  # world x of the table's far edge; its near edge is the robot's `table_near_edge`
TABLE_HALF_WIDTH = 0.6
# Offscreen rendering. Under Mesa's software renderer (the CPU machines this runs on) the shadow map and the
# multisampling dominate a 96x96 frame: 4x multisampling and a 1024 px shadow map cost 2.0-2.4x the render time of
# no multisampling and a 256 px map, with shadows that look the same at that size (docs/simulation.md).
MSAA_SAMPLES = 0
SHADOW_MAP_PX_PER_IMAGE_PX = 2  # shadow-map side per pixel of the frame's longer side
SHADOW_MAP_PX_RANGE = (256, 2048)


def model_xml(robot: RobotModel, task_xml: str = "", lighting: str = "") -> str:
    """MJCF of the world: floor, table, lights, the robot and the task's bodies."""
    tx, ty = (robot.table_near_edge + TABLE_FAR_EDGE) / 2, 0.0
    hx, hy = (TABLE_FAR_EDGE - robot.table_near_edge) / 2, TABLE_HALF_WIDTH
    light = lighting or '<light pos="0.3 0.3 2.5" dir="0 -0.2 -1" diffuse="0.8 0.8 0.8"/>'
    return f"""<mujoco model="egox_{robot.spec.name}">
<compiler angle="radian" autolimits="true"/>
<option timestep="{TIMESTEP:.8f}" integrator="implicitfast" cone="elliptic" impratio="10"/>
<visual><global offwidth="640" offheight="480"/></visual>
<asset>
<texture name="floor" type="2d" builtin="checker" rgb1="0.35 0.35 0.38" rgb2="0.3 0.3 0.33" width="64" height="64"/>
<material name="floor" texture="floor" texrepeat="8 8"/>
<texture name="wood" type="2d" builtin="flat" rgb1="0.62 0.5 0.38" width="16" height="16"/>
<material name="table" texture="wood"/>
</asset>
<worldbody>
{light}
<light pos="-1 0 2" dir="1 0 -1" diffuse="0.35 0.35 0.35" castshadow="false"/>
<geom name="floor" type="plane" size="4 4 0.1" material="floor"/>
<geom name="table" type="box" pos="{tx} {ty} {TABLE_HEIGHT / 2}" size="{hx} {hy} {TABLE_HEIGHT / 2}" material="table"
 friction="0.8 0.01 0.001"/>
{robot.worldbody}
{task_xml}
</worldbody>
<actuator>{robot.actuators}</actuator>
{robot.extra}
</mujoco>"""


def set_render_quality(model: mujoco.MjModel, image_size: tuple[int, int]) -> None:
    """Set ``model``'s offscreen multisampling and size its shadow map for frames of ``image_size`` (height, width);
    call before making its renderer."""
    low, high = SHADOW_MAP_PX_RANGE
    model.vis.quality.offsamples = MSAA_SAMPLES
    model.vis.quality.shadowsize = min(high, max(low, SHADOW_MAP_PX_PER_IMAGE_PX * max(image_size)))


@cache
def compiled_model(embodiment: str, task: str, variant: str) -> mujoco.MjModel:
    """The compiled world for (embodiment, task, variant), built once per process; copy it before mutating."""
    from lerobot_egox.envs.registration import simulated_embodiment, simulated_task

    robot = simulated_embodiment(embodiment).robot
    task_obj = simulated_task(task).task(variant, robot.tool_body)
    xml = model_xml(robot, task_obj.xml(), task_obj.lighting())
    try:
        return mujoco.MjModel.from_xml_string(xml)
    except ValueError as err:
        raise ValueError(f"MJCF of ({embodiment}, {task}, {variant}) does not compile: {err}") from err


@cache
def kinematic_model(embodiment: str) -> mujoco.MjModel:
    """The robot alone (no task objects): used by the IK and retargeting of the controller."""
    from lerobot_egox.envs.registration import simulated_embodiment

    return mujoco.MjModel.from_xml_string(model_xml(simulated_embodiment(embodiment).robot))

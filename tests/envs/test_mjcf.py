"""The MJCF element helpers write what MuJoCo then compiles, numbers exactly as given."""

import mujoco

from lerobot_egox.envs import mjcf


def test_joint_servo_and_exclusions_compile_as_written():
    xml = (
        '<mujoco><compiler angle="radian"/><worldbody><body name="a"><geom size="0.1"/>'
        f'<body name="b">{mjcf.joint("hinge", "0 1 0", (-1.25, 2.5), armature=0.05, damping=3)}<geom size="0.1"/>'
        f'<body name="c">{mjcf.joint("slide", "1 0 0", (0, 0.04), kind="slide")}<geom size="0.1"/></body>'
        "</body></body></worldbody>"
        f"<actuator>{mjcf.position_servo('hinge', 400, (-1.0, 2.0))}"
        f"{mjcf.position_servo('slide', 800, (0, 0.04), (-30, 30))}</actuator>"
        f"{mjcf.contact([('a', 'b'), ('b', 'c')])}</mujoco>"
    )
    model = mujoco.MjModel.from_xml_string(xml)
    hinge, slide = model.joint("hinge"), model.joint("slide")
    assert hinge.type[0] == mujoco.mjtJoint.mjJNT_HINGE and list(hinge.range) == [-1.25, 2.5]
    assert hinge.armature[0] == 0.05 and hinge.damping[0] == 3
    assert slide.type[0] == mujoco.mjtJoint.mjJNT_SLIDE and list(slide.range) == [0, 0.04]
    servo = model.actuator("slide")  # named after its joint
    assert servo.trnid[0] == slide.id and servo.gainprm[0] == 800
    assert list(servo.ctrlrange) == [0, 0.04] and list(servo.forcerange) == [-30, 30]
    assert model.actuator("hinge").forcelimited == 0
    assert model.nexclude == 2
    assert mjcf.contact([]) == ""

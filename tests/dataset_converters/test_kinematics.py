"""MuJoCo forward kinematics of a user model: frame lookup, joint addressing and poses."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lerobot_egox.dataset_converters.kinematics import ForwardKinematics

XML = """
<mujoco>
  <compiler angle="radian"/>
  <worldbody>
    <camera name="cam" pos="0 0 1"/>
    <body name="link" pos="0 0 0.5">
      <joint name="hinge" axis="0 0 1"/>
      <geom type="sphere" size="0.01"/>
      <body name="slider_body" pos="0.2 0 0">
        <joint name="slide" type="slide" axis="1 0 0"/>
        <geom type="sphere" size="0.01"/>
        <site name="tip" pos="0.1 0 0"/>
      </body>
    </body>
    <body name="free_body"><freejoint name="free"/><geom type="sphere" size="0.01"/></body>
  </worldbody>
</mujoco>
"""


@pytest.fixture
def fk(tmp_path: Path) -> ForwardKinematics:
    path = tmp_path / "m.xml"
    path.write_text(XML)
    return ForwardKinematics(path)


def test_poses_follow_the_joints(fk: ForwardKinematics):
    fk.set_joints(fk.joint_addresses(["hinge", "slide"]), np.array([np.pi / 2, 0.05]))
    tip = fk.pose(fk.frame("site:tip"))
    np.testing.assert_allclose(tip[:3, 3], [0.0, 0.35, 0.5], atol=1e-9)
    np.testing.assert_allclose(tip[:3, 0], [0.0, 1.0, 0.0], atol=1e-9)
    assert fk.frame("tip") == fk.frame("site:tip") and fk.frame("cam")[0] == "camera"
    np.testing.assert_allclose(fk.pose(fk.frame("body:link"))[:3, 3], [0, 0, 0.5])


def test_errors_name_the_model_and_the_name(fk: ForwardKinematics, tmp_path: Path):
    with pytest.raises(ValueError, match="no joint 'elbow'"):
        fk.joint_addresses(["elbow"])
    with pytest.raises(ValueError, match="not a hinge or slide"):
        fk.joint_addresses(["free"])
    with pytest.raises(ValueError, match="no site named 'nope'"):
        fk.frame("site:nope")
    with pytest.raises(ValueError, match="frame kind"):
        fk.frame("geom:x")
    (tmp_path / "bad.xml").write_text("<mujoco><worldbody><body>")
    with pytest.raises(ValueError, match="cannot load the robot model"):
        ForwardKinematics(tmp_path / "bad.xml")

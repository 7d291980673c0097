"""The example mappings of the project's simulated embodiments load, and reproduce the simulator's own EgoX state."""

from __future__ import annotations

import json
from pathlib import Path

import mujoco
import numpy as np
import pytest

from lerobot_egox import layout
from lerobot_egox.dataset_converters.lerobot_robot import source_episodes
from lerobot_egox.dataset_converters.robot_mapping import RobotMapping
from lerobot_egox.dataset_converters.run import convert

MAPPINGS = sorted((Path(__file__).parents[2] / "lerobot_egox" / "dataset_converters" / "mappings").glob("*.json"))
FRAMES = 10


MAPPED_SLOTS = ("robot_joints", "ee_joints", "body_joints")


def source_features(mapping: dict) -> dict:
    """Features of a joint-space dataset whose columns are named as the mapping expects."""
    names = [c for slot in MAPPED_SLOTS for c in mapping.get(slot, {}).get("columns", [])]
    vector = {"dtype": "float32", "shape": (len(names),), "names": names}
    image = {"dtype": "video", "shape": (64, 64, 3), "names": ["height", "width", "channels"]}
    return {"observation.state": vector, "action": dict(vector), mapping["camera"]: image}


def test_every_simulated_embodiment_has_an_example_mapping():
    from lerobot_egox.envs.registration import SIMULATED

    assert [p.stem for p in MAPPINGS] == sorted(set(SIMULATED) - {"human"})  # a human is no robot: no joints


@pytest.mark.parametrize("path", MAPPINGS, ids=lambda p: p.stem)
def test_example_mapping_loads_against_its_model(path: Path):
    from lerobot_egox.dataset_converters.lerobot_robot import _Kinematics

    mapping = RobotMapping.load(path, path.stem, source_features(json.loads(path.read_text())))
    kinematics = _Kinematics(mapping)
    assert kinematics.fu is not None and set(kinematics.ee) == set(mapping.spec.sides)


@pytest.mark.parametrize("path", MAPPINGS, ids=lambda p: p.stem)
def test_mapping_matches_the_simulator_state(tmp_path: Path, path: Path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_egox.embodiments import get_embodiment
    from lerobot_egox.envs.egox_env import EgoXEnv, model_qadr
    from lerobot_egox.envs.registration import SIMULATED

    embodiment = path.stem
    raw = json.loads(path.read_text())
    env = EgoXEnv(embodiment=embodiment, task=SIMULATED[embodiment][0], obs_type="agent_pos")
    env.reset(seed=0)
    columns = [c for slot in MAPPED_SLOTS for c in raw.get(slot, {}).get("columns", [])]
    addresses = [model_qadr(env.model, j) for j in columns]
    features = source_features(raw)
    dataset = LeRobotDataset.create(
        f"test/{embodiment}_joints", fps=layout.FPS, features=features, root=tmp_path / "src"
    )
    rng = np.random.default_rng(0)
    expected = []
    for frame in range(FRAMES):
        q = env.data.qpos.copy()
        if frame:  # the first frame is the reset state, where F_u is the env's episode-start F_u
            q[addresses] += rng.uniform(-0.3, 0.3, len(addresses))
        for ee in env.robot.end_effectors:  # passive joints follow their leaders, as the joint equalities hold them
            for follower, leader, ratio, offset in ee.coupled:
                q[model_qadr(env.model, follower)] = offset + ratio * q[model_qadr(env.model, leader)]
        env.data.qpos[:] = q
        mujoco.mj_forward(env.model, env.data)
        expected.append(env.egox_state())
        joints = env.data.qpos[addresses].astype(np.float32)
        image = np.zeros((64, 64, 3), dtype=np.uint8)
        dataset.add_frame({"observation.state": joints, "action": joints, raw["camera"]: image, "task": "demo"})
    dataset.save_episode()
    dataset.finalize()
    env.close()

    episodes, settings = source_episodes(tmp_path / "src", embodiment, path, (32, 32))
    convert(episodes, tmp_path / "out", source="test", settings=settings, image_size=(32, 32), progress=False)
    import pyarrow.parquet as pq

    table = pq.read_table(sorted((tmp_path / "out" / "data").rglob("*.parquet")))
    state = np.stack(table[layout.STATE_KEY].to_numpy(zero_copy_only=False))
    mask = np.stack(table[layout.STATE_MASK_KEY].to_numpy(zero_copy_only=False))
    # Every slot the simulator fills (poses, keypoints, joints) agrees with the converted value.
    np.testing.assert_allclose(state * mask, np.array(expected) * mask, atol=2e-5)
    keypoint_dims = 3 * get_embodiment(embodiment).num_keypoints
    assert mask[:, layout.STATE.offsets["right_ee_keypoints"]].sum() == FRAMES * keypoint_dims

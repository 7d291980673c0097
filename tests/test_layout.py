import numpy as np

from lerobot_egox import layout


def test_every_dimension_is_named_once_in_order():
    for vector in layout.VECTORS.values():
        assert len(vector.names) == vector.size == len(set(vector.names))
        starts = [vector.offsets[s.name].start for s in vector.slots]
        assert starts == sorted(starts) and starts[0] == 0
        assert vector.offsets[vector.slots[-1].name].stop == vector.size


def test_state_and_action_slots_follow_the_contract():
    assert [s.name for s in layout.STATE.slots] == [
        "body_pose",
        "left_ee_pose",
        "right_ee_pose",
        "left_ee_keypoints",
        "right_ee_keypoints",
        "robot_joints",
        "ee_joints",
    ]
    assert [s.name for s in layout.ACTION.slots] == [s.name for s in layout.STATE.slots[:5]]
    assert layout.STATE.slot("right_ee_pose").dim_names[3:] == tuple(
        f"right_ee_pose.{c}" for c in ("r00", "r10", "r20", "r01", "r11", "r21")
    )


def test_features_describe_masks_ids_and_image():
    feats = layout.features((64, 80))
    assert feats[layout.IMAGE_KEY]["shape"] == (64, 80, 3)
    assert feats[layout.STATE_MASK_KEY]["names"] == feats[layout.STATE_KEY]["names"]
    assert feats[layout.ACTION_MASK_KEY]["dtype"] == "float32"
    assert feats[layout.EMBODIMENT_ID_KEY]["dtype"] == "int64"
    # LeRobot types any key starting with "action" as an action: masks must live under "observation.".
    assert all(k.startswith("observation.") for k in feats if k != layout.ACTION_KEY)


def test_split_returns_slot_views():
    vector = np.arange(layout.ACTION.size)
    parts = layout.ACTION.split(vector)
    assert np.concatenate(list(parts.values())).tolist() == vector.tolist()
    assert parts["right_ee_pose"].shape == (layout.POSE_DIM,)

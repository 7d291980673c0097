import numpy as np
import pytest

from lerobot_egox import layout
from lerobot_egox.embodiments import EMBODIMENTS, EmbodimentSpec, embodiment_by_id, get_embodiment


def test_registry_has_the_six_embodiments_with_unique_ids():
    assert set(EMBODIMENTS) == {"human", "g1", "r1lite", "xarm7", "locoman", "z1"}
    assert sorted(spec.id for spec in EMBODIMENTS.values()) == list(range(6))
    for spec in EMBODIMENTS.values():
        assert embodiment_by_id(spec.id) is spec


@pytest.mark.parametrize(
    ("name", "state_dims", "action_dims"),
    [
        # body 9 + 2 EE poses 18 + 2x5 fingertips 30 ; action the same
        ("human", 57, 57),
        # body 9 + 18 + 30 + 17 joints + 12 hand actuators ; action: EE poses 18 + fingertips 30
        ("g1", 86, 48),
        # body 9 + 18 + 2x2 contacts 12 + 15 joints + 2 grippers ; action adds the base (body) pose
        ("r1lite", 56, 39),
        # body 9 + right EE 9 + 4 fingertips 12 + 7 joints + 16 LEAP joints ; action: EE 9 + 12
        ("xarm7", 53, 21),
        ("locoman", 40, 24),
        # no EE joints, fixed tool: keypoints observed but not commanded
        ("z1", 33, 9),
    ],
)
def test_structural_masks(name, state_dims, action_dims):
    spec = get_embodiment(name)
    assert int(spec.state_mask.sum()) == state_dims
    assert int(spec.action_mask.sum()) == action_dims


def test_unimanual_robots_leave_the_left_side_masked():
    spec = get_embodiment("xarm7")
    left = layout.STATE.offsets["left_ee_pose"]
    right = layout.STATE.offsets["right_ee_pose"]
    assert not spec.state_mask[left].any() and spec.state_mask[right].all()
    kp = layout.STATE.offsets["right_ee_keypoints"]
    assert spec.state_mask[kp].tolist() == [1.0] * 12 + [0.0] * 3


def test_unknown_names_and_bad_specs_raise():
    with pytest.raises(ValueError, match="unknown embodiment 'spot'"):
        get_embodiment("spot")
    with pytest.raises(ValueError, match="unknown embodiment id 99"):
        embodiment_by_id(99)
    with pytest.raises(ValueError, match="exceed"):
        EmbodimentSpec("octopus", 99, "right", keypoint_names=tuple(f"tip{i}" for i in range(8)))
    with pytest.raises(ValueError, match="handedness"):
        EmbodimentSpec("cyclops", 98, "middle", keypoint_names=())


def test_describe_is_json_friendly():
    import json

    for spec in EMBODIMENTS.values():
        description = json.loads(json.dumps(spec.describe()))
        assert description["id"] == spec.id
        assert sum(description["state_slots"].values()) == int(np.sum(spec.state_mask))


def test_add_embodiment_takes_the_next_free_id_and_refuses_taken_ones(monkeypatch):
    from lerobot_egox import embodiments

    monkeypatch.setattr(embodiments, "EMBODIMENTS", dict(EMBODIMENTS))
    monkeypatch.setattr(embodiments, "_BY_ID", dict(embodiments._BY_ID))
    assert embodiments.next_free_id() == 6
    with pytest.raises(ValueError, match="id 3 is taken by 'xarm7'; the next free id is 6"):
        embodiments.add_embodiment(EmbodimentSpec("arm", 3, "right", keypoint_names=()))
    with pytest.raises(ValueError, match="name 'z1' is taken"):
        embodiments.add_embodiment(EmbodimentSpec("z1", 6, "right", keypoint_names=()))
    spec = EmbodimentSpec("arm", 6, "right", keypoint_names=())
    embodiments.add_embodiment(spec)
    assert embodiments.get_embodiment("arm") is spec and embodiments.embodiment_by_id(6) is spec


def test_only_the_human_may_fill_retargeted_ee_joints():
    ee_joints = layout.STATE.offsets["ee_joints"]
    human = get_embodiment("human")
    fillable = human.fillable_mask(layout.STATE_KEY)
    assert fillable[ee_joints].all() and not human.state_mask[ee_joints].any()  # not structural: data decides
    np.testing.assert_array_equal(np.delete(fillable, np.r_[ee_joints]), np.delete(human.state_mask, np.r_[ee_joints]))
    np.testing.assert_array_equal(human.fillable_mask(layout.ACTION_KEY), human.action_mask)
    assert "ee_joints" not in human.slot_sizes(layout.STATE_KEY)
    for spec in EMBODIMENTS.values():
        if spec.name != "human":
            np.testing.assert_array_equal(spec.fillable_mask(layout.STATE_KEY), spec.state_mask)

import numpy as np

from lerobot_egox import layout
from lerobot_egox.synthetic import write_synthetic_dataset
from lerobot_egox.validation import validate_dataset


def test_dropout_masks_lost_hands_and_the_dataset_conforms(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = write_synthetic_dataset(tmp_path / "h", embodiments=("human",), episodes=1, frames=24, dropout=0.3)
    assert validate_dataset(root) == []
    dataset = LeRobotDataset("local/h", root=root)
    left = layout.STATE.offsets["left_ee_pose"]
    valid = np.array([float(dataset[i][layout.STATE_MASK_KEY][left].min()) for i in range(len(dataset))])
    assert 0.3 <= (valid == 0).mean() < 0.8
    # The action at t is the state at t + 1: a hand lost at t + 1 has no action target at t.
    action_left = layout.ACTION.offsets["left_ee_pose"]
    action_valid = np.array([float(dataset[i][layout.ACTION_MASK_KEY][action_left].min()) for i in range(len(dataset))])
    assert np.array_equal(action_valid[:-1], valid[1:])

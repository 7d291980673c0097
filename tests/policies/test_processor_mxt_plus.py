"""The mxt_plus / mxt processors: LeRobot's standard steps, images normalised, EgoX state/masks/ids untouched."""

from __future__ import annotations

import pytest
import torch
from lerobot.policies.factory import make_pre_post_processors
from mxt_testing import build_policy, dataset_meta

from lerobot_egox import layout


@pytest.mark.parametrize("policy_type", ["mxt_plus", "mxt"])
def test_preprocessor_normalises_images_only(two_embodiment_dataset, policy_type):
    policy = build_policy(two_embodiment_dataset, policy_type)
    stats = dataset_meta(two_embodiment_dataset).stats
    pre, post = make_pre_post_processors(policy.config, dataset_stats=stats)
    names = [type(step).__name__ for step in pre.steps]
    assert "NormalizerProcessorStep" in names, "the standard step must stay (finetune overrides address it)"
    batch = {
        layout.IMAGE_KEY: torch.rand(2, 3, 32, 32),
        layout.STATE_KEY: torch.randn(2, layout.STATE.size),
        layout.STATE_MASK_KEY: torch.ones(2, layout.STATE.size),
        layout.ACTION_MASK_KEY: torch.ones(2, layout.ACTION.size),
        layout.EMBODIMENT_ID_KEY: torch.tensor([3, 1]),
        layout.ACTION_KEY: torch.randn(2, 4, layout.ACTION.size),
    }
    out = pre(dict(batch))
    for key in (layout.STATE_KEY, layout.STATE_MASK_KEY, layout.ACTION_MASK_KEY, layout.ACTION_KEY):
        torch.testing.assert_close(out[key], batch[key])
    assert out[layout.EMBODIMENT_ID_KEY].dtype == torch.int64
    assert torch.equal(out[layout.EMBODIMENT_ID_KEY], batch[layout.EMBODIMENT_ID_KEY])
    mean = torch.as_tensor(stats[layout.IMAGE_KEY]["mean"], dtype=torch.float32)
    std = torch.as_tensor(stats[layout.IMAGE_KEY]["std"], dtype=torch.float32)
    torch.testing.assert_close(out[layout.IMAGE_KEY], (batch[layout.IMAGE_KEY] - mean) / (std + 1e-8))
    action = torch.randn(2, layout.ACTION.size)
    torch.testing.assert_close(post(action), action)

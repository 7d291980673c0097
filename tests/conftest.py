"""Shared fixtures: small generated EgoX datasets, written once per test worker."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import settings

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

# The default suite draws the same examples on every run (a CI gate must not be flaky); HYPOTHESIS_PROFILE=explore
# searches fresh random examples.
settings.register_profile("repeatable", derandomize=True)
settings.register_profile("explore", derandomize=False)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "repeatable"))


@pytest.fixture(scope="session")
def two_embodiment_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """xarm7 (unimanual, hand) and g1 (bimanual) episodes in one EgoX dataset, 32x32 images."""
    from lerobot_egox.synthetic import write_synthetic_dataset

    root = tmp_path_factory.mktemp("datasets") / "xarm7_g1"
    return write_synthetic_dataset(root, embodiments=("xarm7", "g1"), episodes=2, frames=30, seed=1)


@pytest.fixture(scope="session")
def mxt_plus_checkpoint(two_embodiment_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An untrained MXT+ of ``two_embodiment_dataset`` (xarm7 and g1, 32x32 images) saved as lerobot-train saves
    ``pretrained_model``: the policy and its processors. Chunks of 8 steps, 4 executed per chunk, dreams 2 and 4
    frames ahead."""
    import torch
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy, make_policy_config, make_pre_post_processors

    import lerobot_egox  # noqa: F401  (registers mxt_plus)

    meta = LeRobotDatasetMetadata("local/xarm7_g1", root=two_embodiment_dataset)
    config = make_policy_config(
        "mxt_plus",
        device="cpu",
        push_to_hub=False,
        chunk_size=8,
        n_action_steps=4,
        dream_offsets=[2, 4],
    )
    torch.manual_seed(0)
    policy = make_policy(config, ds_meta=meta)
    out = tmp_path_factory.mktemp("checkpoints") / "pretrained_model"
    policy.save_pretrained(out)
    for processor in make_pre_post_processors(policy.config, dataset_stats=meta.stats):
        processor.save_pretrained(out)
    return out

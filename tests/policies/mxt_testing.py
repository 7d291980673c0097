"""Shared code of the policy tests: policies built the way lerobot-train builds them, and real collated batches."""

from __future__ import annotations

from pathlib import Path

import torch

import lerobot_egox  # noqa: F401  (registers mxt_plus / mxt)

REPO_ID = "local/xarm7_g1"


def dataset_meta(root: Path, repo_id: str = REPO_ID):
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    return LeRobotDatasetMetadata(repo_id, root=root)


def build_policy(root: Path, policy_type: str = "mxt_plus", repo_id: str = REPO_ID, **overrides):
    """A fresh policy through LeRobot's own ``make_policy`` on the dataset at ``root`` (CPU, no dropout)."""
    from lerobot.policies.factory import make_policy, make_policy_config

    overrides = {"device": "cpu", "dropout": 0.0, "push_to_hub": False, **overrides}
    config = make_policy_config(policy_type, **overrides)
    torch.manual_seed(0)
    return make_policy(config, ds_meta=dataset_meta(root, repo_id))


def training_batches(policy, root: Path, batch_size: int, repo_id: str = REPO_ID, shuffle: bool = True, seed: int = 0):
    """An endless iterator of preprocessed training batches, loaded as lerobot-train loads them."""
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_pre_post_processors

    meta = dataset_meta(root, repo_id)
    dataset = LeRobotDataset(
        repo_id, root=root, delta_timestamps=resolve_delta_timestamps(policy.config, meta), return_uint8=True
    )
    pre, _ = make_pre_post_processors(policy.config, dataset_stats=meta.stats)
    generator = torch.Generator().manual_seed(seed)
    while True:
        loader = torch.utils.data.DataLoader(
            dataset, batch_size=batch_size, shuffle=shuffle, drop_last=True, generator=generator
        )
        for batch in loader:
            batch["observation.images.main"] = batch["observation.images.main"].float() / 255.0
            yield pre(batch)

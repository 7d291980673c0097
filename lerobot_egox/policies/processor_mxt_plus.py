"""Pre- and post-processors of MXT+ and MXT: LeRobot's standard pipeline (rename, batch, device, normalise).

Only images are normalised here (dataset mean/std). States and actions pass through unchanged because the policy
normalises them per embodiment from the per-embodiment statistics and returns unnormalised actions; this keeps
finetuning correct, since LeRobot hands a new dataset's statistics to the policy constructor.
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import PolicyAction, PolicyProcessorPipeline, make_default_pre_post_processors

from lerobot_egox.policies.configuration_mxt_plus import MXTConfig, MXTPlusConfig


def make_mxt_plus_pre_post_processors(
    config: MXTPlusConfig, dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]], PolicyProcessorPipeline[PolicyAction, PolicyAction]
]:
    """The (preprocessor, postprocessor) pair for ``mxt_plus``."""
    return make_default_pre_post_processors(config, dataset_stats, normalizer_device=config.device)


def make_mxt_pre_post_processors(
    config: MXTConfig, dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]], PolicyProcessorPipeline[PolicyAction, PolicyAction]
]:
    """The (preprocessor, postprocessor) pair for ``mxt`` (the same pipeline as ``mxt_plus``)."""
    return make_mxt_plus_pre_post_processors(config, dataset_stats)

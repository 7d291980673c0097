"""The mxt_plus / mxt configs: registration and LeRobot's naming-convention lookup, presets, delta indices, errors."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from draccus.wrappers import docstring
from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.factory import get_policy_class, make_policy_config

from lerobot_egox.policies.configuration_mxt_plus import PRESETS, MXTConfig, MXTPlusConfig

PRETRAINED_FIELDS = {f.name for f in dataclasses.fields(PreTrainedConfig)}


def test_both_types_resolve_to_their_config_and_policy_classes():
    from lerobot_egox.policies.modeling_mxt_plus import MXTPlusPolicy, MXTPolicy

    assert PreTrainedConfig.get_choice_class("mxt_plus") is MXTPlusConfig
    assert PreTrainedConfig.get_choice_class("mxt") is MXTConfig
    assert get_policy_class("mxt_plus") is MXTPlusPolicy
    assert get_policy_class("mxt") is MXTPolicy
    assert MXTPolicy.config_class is MXTConfig and MXTPolicy.name == "mxt"


def test_presets_fill_unset_sizes_and_explicit_values_win():
    small = make_policy_config("mxt_plus", device="cpu")
    assert all(getattr(small, k) == v for k, v in PRESETS["small"].items())
    paper = make_policy_config("mxt_plus", device="cpu", preset="paper", dim_model=256)
    assert paper.image_backbone == "resnet18" and paper.n_encoder_layers == 4 and paper.n_decoder_layers == 4
    assert paper.dim_model == 256 and paper.n_heads == PRESETS["paper"]["n_heads"]


def test_dreaming_loads_future_observations_and_mxt_does_not():
    plus = make_policy_config("mxt_plus", device="cpu", dream_offsets=[3, 6, 9], chunk_size=20, n_action_steps=5)
    assert plus.observation_delta_indices == [0, 3, 6, 9]
    assert plus.action_delta_indices == list(range(20))
    mxt = make_policy_config("mxt", device="cpu")
    assert not mxt.dreaming and mxt.observation_delta_indices is None


@pytest.mark.parametrize(
    ("policy_type", "overrides", "message"),
    [
        ("mxt", {"dreaming": True}, "use --policy.type=mxt_plus"),
        ("mxt_plus", {"dream_offsets": [10, 5]}, "increasing positive"),
        ("mxt_plus", {"dream_offsets": [0, 5]}, "increasing positive"),
        ("mxt_plus", {"dream_sources": ["wrist_camera"]}, "dream_sources"),
        ("mxt_plus", {"dream_target": "pixels"}, "dream_target"),
        ("mxt_plus", {"ema_decay": 1.0}, "ema_decay"),
        ("mxt_plus", {"dream_loss_weights": {"spot": 1.0}}, "dream_loss_weights"),
        ("mxt_plus", {"preset": "huge"}, "unknown preset"),
        ("mxt_plus", {"image_backbone": "vit"}, "image_backbone"),
        ("mxt_plus", {"missing_modality": "zeros"}, "missing_modality"),
        ("mxt_plus", {"embodiments": ["spot"]}, "not in the registry"),
        ("mxt_plus", {"n_action_steps": 40}, "exceeds chunk_size"),
        ("mxt_plus", {"temporal_ensemble_coeff": 0.01}, "n_action_steps=1"),
        ("mxt_plus", {"embodiment_token": False}, "latent dreaming needs embodiment_token=true"),
        ("mxt_plus", {"dream_target": "state", "dream_sources": ["image"]}, "no embodiment would dream"),
        ("mxt_plus", {"image_augmentation": "mixup"}, "image_augmentation"),
        ("mxt_plus", {"random_shift_pixels": -1}, "random_shift_pixels"),
        ("mxt_plus", {"mixture_balance": 1.5}, "mixture_balance"),
        ("mxt_plus", {"embodiment_loss_weights": {"spot": 1.0}}, "embodiment_loss_weights"),
        ("mxt_plus", {"dream_center_momentum": 1.0}, "dream_center_momentum"),
        ("mxt_plus", {"action_frame": "world"}, "action_frame must be one of"),
        ("mxt", {"action_head": "diffusion"}, "action_head must be one of"),
        ("mxt_plus", {"action_head": "flow", "flow_steps": 0}, "flow_steps must be >= 1"),
        ("mxt_plus", {"dream_offset_sampling": "last"}, "dream_offset_sampling must be one of"),
        ("mxt", {"compile_model": True, "compile_mode": "fast"}, "compile_mode must be one of"),
        ("mxt_plus", {"human_hand_tokenizer": "human"}, "human_hand_tokenizer must be a robot hand"),
        ("mxt_plus", {"human_hand_tokenizer": "r1lite"}, r"one of \['g1', 'xarm7'\]"),
    ],
)
def test_bad_settings_fail_with_a_message(policy_type, overrides, message):
    with pytest.raises(ValueError, match=message):
        make_policy_config(policy_type, device="cpu", **overrides)


def test_egoscale_options_are_off_by_default():
    config = make_policy_config("mxt_plus", device="cpu")
    assert (config.action_frame, config.action_head, config.human_hand_tokenizer) == ("absolute", "l1", None)


def test_optimizer_preset_follows_the_config():
    config = make_policy_config("mxt_plus", device="cpu", optimizer_lr=1e-4, optimizer_grad_clip_norm=3.0)
    preset = config.get_optimizer_preset()
    assert preset.lr == 1e-4 and preset.grad_clip_norm == 3.0


def test_cosine_schedule_warms_up_then_anneals_to_zero_at_the_last_step():
    config = make_policy_config("mxt_plus", device="cpu", lr_schedule="cosine", lr_warmup_steps=10)
    parameter = torch.nn.Parameter(torch.zeros(1))
    optimizer = config.get_optimizer_preset().build([parameter])
    scheduler = config.get_scheduler_preset().build(optimizer, num_training_steps=100)
    rates = []
    for _ in range(100):
        rates.append(optimizer.param_groups[0]["lr"])
        optimizer.step()
        scheduler.step()
    assert rates[0] == 0.0 and rates[5] == pytest.approx(0.5 * config.optimizer_lr)
    assert max(rates) == pytest.approx(config.optimizer_lr) and rates.index(max(rates)) == 10
    assert rates[99] < 0.001 * config.optimizer_lr and rates == sorted(rates[:11]) + sorted(rates[11:], reverse=True)
    assert make_policy_config("mxt_plus", device="cpu").get_scheduler_preset() is None
    with pytest.raises(ValueError, match="lr_schedule"):
        make_policy_config("mxt_plus", device="cpu", lr_schedule="linear")


@pytest.mark.parametrize("config_class", [MXTPlusConfig, MXTConfig])
def test_every_field_has_help_text(config_class):
    """``lerobot-train --policy.type=mxt_plus --help`` shows draccus's help text of each field (the comment above
    it; draccus appends the default)."""
    own = [f for f in dataclasses.fields(config_class) if f.name not in PRETRAINED_FIELDS]
    assert len(own) > 30
    for f in own:
        text = docstring.get_preferred_help_text(docstring.get_attribute_docstring(config_class, f.name)) or ""
        assert len(text.split()) >= 4, f"{config_class.__name__}.{f.name} has no help text: {text!r}"
        if f.default is None and f.name in PRESETS["small"]:
            assert "unset: the preset's" in text, f"{f.name}'s help does not say that unset takes the preset's"

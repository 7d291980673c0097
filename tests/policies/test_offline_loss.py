"""The offline action loss of a saved policy on held-out episodes is its own forward's action term, in eval mode,
with the held-out dataset's per-chunk-step masks, deterministic and independent of the batch size."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch
from conftest import HUMAN_FRAMES

import lerobot_egox  # noqa: F401  (registers mxt_plus / mxt)
from lerobot_egox.policies.action_masks import ChunkActionMasks
from lerobot_egox.policies.offline_loss import offline_action_loss

HELD_OUT = [1]  # the second episode of hand_leaves_dataset: frames 24..47


def _save_policy(train_root: Path, out: Path, policy_type: str, **overrides) -> Path:
    """A policy built by LeRobot's ``make_policy`` on ``train_root`` and saved as lerobot-train saves
    ``pretrained_model`` (weights, config, processors)."""
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy, make_policy_config, make_pre_post_processors

    meta = LeRobotDatasetMetadata(f"local/{train_root.name}", root=train_root)
    config = make_policy_config(policy_type, device="cpu", push_to_hub=False, **overrides)
    torch.manual_seed(0)
    policy = make_policy(config, ds_meta=meta)
    policy.save_pretrained(out)
    for processor in make_pre_post_processors(policy.config, dataset_stats=meta.stats):
        processor.save_pretrained(out)
    return out


def _reference_loss(
    checkpoint: Path, root: Path, episodes: list[int], masks_root: Path | None
) -> tuple[torch.Tensor, dict]:
    """One eval-mode forward of the checkpoint over every sample of ``episodes`` at once (one batch), its chunk
    masks read from ``masks_root`` (None: the current frame's mask at every chunk step)."""
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    config_type = json.loads((checkpoint / "config.json").read_text())["type"]
    policy = get_policy_class(config_type).from_pretrained(checkpoint).eval()
    if hasattr(policy, "chunk_action_masks"):
        policy.chunk_action_masks = None if masks_root is None else ChunkActionMasks.from_dataset(masks_root)
    pre, _ = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    repo_id = f"local/{root.name}"
    meta = LeRobotDatasetMetadata(repo_id, root=root)
    dataset = LeRobotDataset(
        repo_id,
        root=root,
        episodes=episodes,
        delta_timestamps=resolve_delta_timestamps(policy.config, meta),
        return_uint8=True,
    )
    batch = next(iter(torch.utils.data.DataLoader(dataset, batch_size=len(dataset), shuffle=False)))
    batch["observation.images.main"] = batch["observation.images.main"].float() / 255.0
    with torch.no_grad():
        torch.manual_seed(0)
        return policy.forward(pre(batch))


@pytest.fixture(scope="module")
def human_train_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Human episodes of the held-out dataset's length whose hands are never lost: other action masks at the same
    global frame indices as ``hand_leaves_dataset``."""
    from lerobot_egox.synthetic import write_synthetic_dataset

    root = tmp_path_factory.mktemp("datasets") / "human_train"
    return write_synthetic_dataset(root, embodiments=("human",), episodes=2, frames=HUMAN_FRAMES, seed=5)


@pytest.fixture(scope="module")
def mxt_plus_human(human_train_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """MXT+ with dropout and the random-shift augmentation on (both off only in eval mode)."""
    out = tmp_path_factory.mktemp("checkpoints") / "mxt_plus"
    return _save_policy(
        human_train_dataset, out, "mxt_plus", chunk_size=8, n_action_steps=4, dream_offsets=[2, 4], dropout=0.3
    )


def test_loss_is_the_policys_eval_forward_with_the_held_out_masks(mxt_plus_human, hand_leaves_dataset):
    result = offline_action_loss(mxt_plus_human, hand_leaves_dataset, HELD_OUT, batch_size=5)
    expected, info = _reference_loss(mxt_plus_human, hand_leaves_dataset, HELD_OUT, hand_leaves_dataset)
    assert result["loss"] == pytest.approx(info["action_loss"], rel=1e-6)
    assert info["action_loss"] != pytest.approx(float(expected), rel=1e-3)  # the dreaming term is left out
    assert result["n_samples"] == HUMAN_FRAMES
    assert result["loss_type"] == "mxt_action_loss/l1/absolute" and result["policy_type"] == "mxt_plus"
    # The held-out frames' future right-hand targets are masked: the current frame's mask (what a checkpoint
    # loaded without its dataset uses) would count them.
    _, current_frame_only = _reference_loss(mxt_plus_human, hand_leaves_dataset, HELD_OUT, None)
    assert current_frame_only["action_loss"] != pytest.approx(result["loss"], rel=1e-4)


def test_the_training_datasets_masks_do_not_fit_the_held_out_frames(
    mxt_plus_human, human_train_dataset, hand_leaves_dataset
):
    """The masks the policy trained with belong to other frames at the same global indices: MXT+ refuses them."""
    with pytest.raises(ValueError, match="not from the dataset this policy was built with"):
        _reference_loss(mxt_plus_human, hand_leaves_dataset, HELD_OUT, human_train_dataset)


def test_batch_size_does_not_change_the_loss(mxt_plus_human, hand_leaves_dataset):
    small = offline_action_loss(mxt_plus_human, hand_leaves_dataset, [0, 1], batch_size=7)
    large = offline_action_loss(mxt_plus_human, hand_leaves_dataset, batch_size=48)  # every episode
    assert small["loss"] == pytest.approx(large["loss"], rel=1e-6)
    assert small["n_samples"] == large["n_samples"] == 2 * HUMAN_FRAMES


def test_two_calls_give_the_same_loss_with_a_sampling_head(human_train_dataset, hand_leaves_dataset, tmp_path):
    """The flow head draws noise and path times in its loss: the draws are seeded, so a loss is repeatable."""
    checkpoint = _save_policy(
        human_train_dataset,
        tmp_path / "flow",
        "mxt_plus",
        chunk_size=8,
        n_action_steps=4,
        dream_offsets=[2, 4],
        action_head="flow",
    )
    first = offline_action_loss(checkpoint, hand_leaves_dataset, HELD_OUT, batch_size=8)
    second = offline_action_loss(checkpoint, hand_leaves_dataset, HELD_OUT, batch_size=8)
    assert first["loss"] == second["loss"]
    assert first["loss_type"] == "mxt_action_loss/flow/absolute"


def test_act_loss_is_its_l1_term_over_unpadded_steps(two_embodiment_dataset, tmp_path):
    checkpoint = _save_policy(
        two_embodiment_dataset,
        tmp_path / "act",
        "act",
        pretrained_backbone_weights=None,
        dim_model=32,
        dim_feedforward=64,
        n_encoder_layers=1,
        chunk_size=8,
        n_action_steps=8,
    )
    result = offline_action_loss(checkpoint, two_embodiment_dataset, [1, 3], batch_size=7)
    _, info = _reference_loss(checkpoint, two_embodiment_dataset, [1, 3], None)
    assert result["loss"] == pytest.approx(info["l1_loss"], rel=1e-6)
    assert result["loss_type"] == "act_l1_loss" and result["loss_term"] == "l1_loss"


def test_bad_inputs_are_refused_with_the_path_and_what_to_do(mxt_plus_human, hand_leaves_dataset, tmp_path):
    with pytest.raises(ValueError, match=r"hand_leaves: held-out episodes \[1, 2\].*not there: \[2\]"):
        offline_action_loss(mxt_plus_human, hand_leaves_dataset, [1, 2])
    with pytest.raises(FileNotFoundError, match=r"no config\.json.*pretrained_model"):
        offline_action_loss(tmp_path, hand_leaves_dataset, HELD_OUT)
    older = shutil.copytree(mxt_plus_human, tmp_path / "older")  # as saved by a version with another field
    config = json.loads((older / "config.json").read_text())
    (older / "config.json").write_text(json.dumps({**config, "retired_field": 1}))
    with pytest.raises(ValueError, match=r"older/config\.json does not parse.*retired_field.*saved by another version"):
        offline_action_loss(older, hand_leaves_dataset, HELD_OUT)


def test_a_non_finite_loss_names_the_batch(mxt_plus_human, hand_leaves_dataset, tmp_path):
    from safetensors.torch import load_file, save_file

    broken = shutil.copytree(mxt_plus_human, tmp_path / "broken")
    weights = load_file(broken / "model.safetensors")
    name = next(k for k in weights if "action_experts" in k and k.endswith("weight"))
    weights[name] = torch.full_like(weights[name], float("nan"))
    save_file(weights, broken / "model.safetensors")
    with pytest.raises(
        ValueError, match=r"action_loss is nan on the batch of episodes \[1\] starting at frame index 24"
    ):
        offline_action_loss(broken, hand_leaves_dataset, HELD_OUT)

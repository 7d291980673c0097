"""Offline action loss of a saved policy on held-out episodes: how well it predicts actions it never trained on.

EgoScale tracks the validation loss on held-out actions as data grows and reads it as a predictor of downstream
success. :func:`offline_action_loss` loads a ``pretrained_model`` folder (``mxt_plus``, ``mxt`` or ``act``) with
LeRobot's own factory, reads the held-out episodes with the stock ``LeRobotDataset`` at the delta timestamps
``lerobot-train`` would use, and runs the policy's own ``forward`` in eval mode (no dropout, no augmentation,
ACT without its VAE encoder) under ``torch.no_grad``, in the dataset's order. Only the action term is kept: MXT+'s
``action_loss`` (not its dreaming loss) and ACT's ``l1_loss`` (not its KL term).

Losses of different policy types are on different scales (MXT+ normalises actions per embodiment, ACT with the
dataset's global statistics; a flow head's loss is a velocity error), so each result carries a ``loss_type``, and
only results of one loss type are comparable.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import torch

from lerobot_egox import layout
from lerobot_egox.policies.action_masks import ChunkActionMasks

ACTION_PAD_KEY = f"{layout.ACTION_KEY}_is_pad"
# The entry of each policy type's loss dict that holds its action loss.
ACTION_LOSS_TERMS: dict[str, str] = {"mxt_plus": "action_loss", "mxt": "action_loss", "act": "l1_loss"}
DEFAULT_BATCH_SIZE = 32
# Seed of the random draws a loss may make in eval mode (the flow head's noise and path times).
LOSS_SEED = 0


def loss_type(config) -> str:
    """The name of the loss a policy config gives: equal names are comparable numbers, different ones are not.

    MXT+ and MXT share one (the masked action loss, per action head and action frame); ACT has its own."""
    if config.type in ("mxt_plus", "mxt"):
        return f"mxt_action_loss/{config.action_head}/{config.action_frame}"
    if config.type == "act":
        return "act_l1_loss"
    raise ValueError(f"no offline action loss for policy type {config.type!r}; supported: {sorted(ACTION_LOSS_TERMS)}")


def _batch_weight(policy_type: str, batch: dict) -> int:
    """How many terms the policy's batch action loss averages: samples for MXT+/MXT (a mean over samples),
    unpadded chunk steps for ACT (a mean over unpadded steps), so that the weighted mean over batches is the
    loss of one batch holding every held-out sample."""
    if policy_type == "act":
        return int((~batch[ACTION_PAD_KEY]).sum())
    return int(batch[layout.ACTION_KEY].shape[0])


def _load_policy(checkpoint_dir: Path, device: str):
    from draccus.utils import DecodingError
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    import lerobot_egox  # noqa: F401  (registers mxt_plus and mxt)

    if not (checkpoint_dir / "config.json").is_file():
        raise FileNotFoundError(
            f"{checkpoint_dir} has no config.json: pass a saved policy folder, e.g. "
            "<output_dir>/checkpoints/last/pretrained_model"
        )
    try:
        config = PreTrainedConfig.from_pretrained(checkpoint_dir)
    except DecodingError as error:
        raise ValueError(
            f"{checkpoint_dir / 'config.json'} does not parse as a config of the installed policy code ({error}): "
            "it was saved by another version; train it again or load it with the version that saved it"
        ) from None
    config.device = device
    loss_type(config)  # refuses an unsupported type before anything is loaded
    policy = get_policy_class(config.type).from_pretrained(checkpoint_dir, config=config)
    preprocessor, _ = make_pre_post_processors(
        policy.config,
        pretrained_path=str(checkpoint_dir),
        preprocessor_overrides={"device_processor": {"device": device}},
    )
    return policy, preprocessor


def _held_out_dataset(policy, dataset_root: Path, episodes: Sequence[int] | None, repo_id: str | None):
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    repo_id = repo_id or f"local/{dataset_root.name}"
    meta = LeRobotDatasetMetadata(repo_id, root=dataset_root)
    episodes = list(range(meta.total_episodes)) if episodes is None else list(episodes)
    wrong = sorted({e for e in episodes if not 0 <= e < meta.total_episodes})
    if not episodes or wrong or len(set(episodes)) != len(episodes):
        raise ValueError(
            f"{dataset_root}: held-out episodes {episodes} must be distinct indices of its "
            f"{meta.total_episodes} episodes (0 .. {meta.total_episodes - 1})"
            + (f"; not there: {wrong}" if wrong else "")
        )
    return LeRobotDataset(
        repo_id,
        root=dataset_root,
        episodes=episodes,
        delta_timestamps=resolve_delta_timestamps(policy.config, meta),
        return_uint8=True,
    )


def offline_action_loss(
    checkpoint_dir: str | Path,
    dataset_root: str | Path,
    episodes: Sequence[int] | None = None,
    batch_size: int = DEFAULT_BATCH_SIZE,
    *,
    repo_id: str | None = None,
    device: str = "cpu",
    num_workers: int = 0,
) -> dict:
    """The mean action loss of the saved policy at ``checkpoint_dir`` on ``episodes`` (default: all) of the dataset
    at ``dataset_root``, every frame of them one sample, as the policy's ``forward`` computes it in eval mode.

    Returns ``loss`` (the batch action losses weighted by the terms each averages, so that for a held-out set of one
    embodiment it does not depend on ``batch_size``; a saved MXT+ keeps no mixture weights, so a batch mixing
    embodiments weighs every sample alike, whatever balance its training used),
    ``n_samples``, ``loss_type``, ``policy_type`` and the inputs. MXT+/MXT mask each chunk step with the action
    masks of the held-out dataset's frames (``ChunkActionMasks.from_dataset(dataset_root)``), since the checkpoint
    does not keep its training dataset's. Deterministic: fixed order, eval mode, seeded random draws.

    Raises ValueError for episodes the dataset does not have and for a non-finite batch loss (naming its episodes).
    """
    checkpoint_dir, dataset_root = Path(checkpoint_dir), Path(dataset_root)
    policy, preprocessor = _load_policy(checkpoint_dir, device)
    if hasattr(policy, "chunk_action_masks"):
        policy.chunk_action_masks = ChunkActionMasks.from_dataset(dataset_root)
    dataset = _held_out_dataset(policy, dataset_root, episodes, repo_id)
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=num_workers)
    policy_type = policy.config.type
    term = ACTION_LOSS_TERMS[policy_type]
    policy.eval()
    total = weights = 0.0
    with torch.no_grad(), torch.random.fork_rng():
        torch.manual_seed(LOSS_SEED)
        for batch in loader:
            for key in dataset.meta.camera_keys:
                if key in batch and batch[key].dtype == torch.uint8:
                    batch[key] = batch[key].to(dtype=torch.float32) / 255.0
            batch = preprocessor(batch)
            _, info = policy.forward(batch)
            value, weight = float(info[term]), _batch_weight(policy_type, batch)
            if not math.isfinite(value):
                held = sorted({int(e) for e in batch["episode_index"].flatten()})
                first = int(batch["index"].flatten()[0])
                raise ValueError(
                    f"{checkpoint_dir} on {dataset_root}: {term} is {value} on the batch of episodes {held} starting "
                    f"at frame index {first}: a non-finite weight of the checkpoint or value of those frames (check "
                    f"the frames with `egox-validate --root {dataset_root}`)"
                )
            total += value * weight
            weights += weight
    return {
        "loss": total / weights,
        "n_samples": len(dataset),
        "loss_type": loss_type(policy.config),
        "loss_term": term,
        "policy_type": policy_type,
        "checkpoint": str(checkpoint_dir),
        "dataset": str(dataset_root),
        "episodes": [int(e) for e in dataset.episodes],
        "batch_size": batch_size,
    }

"""The action loss is masked per dimension and per chunk step with the masks of the chunk's own frames."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import torch
from conftest import HUMAN_FRAMES, RIGHT_HAND_LOST
from mxt_testing import build_policy, dataset_meta, training_batches

from lerobot_egox import layout
from lerobot_egox.policies.action_masks import ChunkActionMasks

REPO_ID = "local/hand_leaves"
RIGHT_HAND = [
    i
    for slot in ("right_ee_pose", "right_ee_keypoints")
    for i in range(layout.ACTION.offsets[slot].start, layout.ACTION.offsets[slot].stop)
]


def _per_step_masks_from_lerobot(root: Path, repo_id: str, chunk: int, episodes: list[int] | None = None):
    """LeRobot itself loading ``observation.action_mask`` at every chunk step: (index, is_pad, masks) per sample."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    steps = [s / layout.FPS for s in range(chunk)]
    dataset = LeRobotDataset(
        repo_id,
        root=root,
        episodes=episodes,
        delta_timestamps={layout.ACTION_KEY: steps, layout.ACTION_MASK_KEY: steps},
    )
    items = [dataset[i] for i in range(len(dataset))]
    return (
        torch.stack([item["index"] for item in items]),
        torch.stack([item[f"{layout.ACTION_KEY}_is_pad"] for item in items]),
        torch.stack([item[layout.ACTION_MASK_KEY] for item in items]) > 0,
    )


def _check_gather(root: Path, repo_id: str, episodes: list[int] | None = None, chunk: int = 30) -> int:
    masks = ChunkActionMasks.from_dataset(dataset_meta(root, repo_id).root)
    index, is_pad, expected = _per_step_masks_from_lerobot(root, repo_id, chunk, episodes)
    got = masks.gather(index, chunk, is_pad)
    assert torch.equal(got, expected & ~is_pad.unsqueeze(-1))
    return int(index.max())


def test_gathered_masks_are_the_masks_lerobot_loads_at_every_chunk_step(hand_leaves_dataset):
    _check_gather(hand_leaves_dataset, REPO_ID)
    # An --dataset.episodes subset keeps the global frame index: episode 1 starts at frame 24.
    assert _check_gather(hand_leaves_dataset, REPO_ID, episodes=[1]) == 47


def test_gathered_masks_on_a_merged_dataset(hand_leaves_dataset, tmp_path):
    from lerobot_egox.merging import merge_datasets
    from lerobot_egox.synthetic import write_synthetic_dataset

    other = write_synthetic_dataset(tmp_path / "g1", embodiments=("g1",), episodes=2, frames=20, seed=2, dropout=0.3)
    merged = merge_datasets([other, hand_leaves_dataset], tmp_path / "merged", repo_id="local/merged")
    _check_gather(merged, "local/merged")
    assert _check_gather(merged, "local/merged", episodes=[3]) == 40 + 48 - 1


def test_mask_buffers_are_compact_and_not_saved(hand_leaves_dataset):
    policy = build_policy(hand_leaves_dataset, repo_id=REPO_ID)
    masks = policy.chunk_action_masks
    assert masks.packed.dtype == torch.uint8 and masks.packed.shape == (48, 8)  # 57 bits -> 8 bytes per frame
    assert masks.episode_end.dtype == torch.int32 and masks.episode_end.tolist() == [24] * 24 + [48] * 24
    assert not any(key.startswith("chunk_action_masks") for key in policy.state_dict())


@pytest.fixture(scope="module")
def policy_and_batch(hand_leaves_dataset):
    """A policy built as lerobot-train builds it and a training batch with masked future targets. The policy is
    in evaluation mode so that repeated loss calls agree (no random shift, no move of the dreaming centre)."""
    policy = build_policy(hand_leaves_dataset, repo_id=REPO_ID).eval()
    batch = next(training_batches(policy, hand_leaves_dataset, 16, REPO_ID))
    assert "index" in batch  # the preprocessor keeps LeRobot's global frame index
    valid = policy._target_valid(batch)
    current = batch[layout.ACTION_MASK_KEY][:, 0] > 0
    step_ok = ~batch[f"{layout.ACTION_KEY}_is_pad"]
    current_based = step_ok.unsqueeze(-1) & current.unsqueeze(1)
    masked_future = current_based & ~valid
    assert masked_future.any(), "the batch should hold chunks running into the frames the right hand is lost"
    assert not masked_future[..., [i for i in range(layout.ACTION.size) if i not in RIGHT_HAND]].any()
    # Exactly the chunk steps whose frame lies in the lost run are masked, per dimension.
    frames = (batch["index"].unsqueeze(1) + torch.arange(policy.config.chunk_size)) % HUMAN_FRAMES
    lost = torch.isin(frames, torch.tensor(list(RIGHT_HAND_LOST)))
    assert torch.equal(valid[..., RIGHT_HAND], (step_ok & ~lost).unsqueeze(-1).expand(-1, -1, len(RIGHT_HAND)))
    return policy, batch, masked_future, (valid != current_based).flatten(1).any(1)


def test_masked_future_targets_do_not_change_the_loss(policy_and_batch):
    policy, batch, masked_future, differs = policy_and_batch
    losses, info = policy.forward(batch, reduction="none")
    changed = dict(batch)
    changed[layout.ACTION_KEY] = torch.where(
        masked_future,
        batch[layout.ACTION_KEY] + 5.0 * torch.randn_like(batch[layout.ACTION_KEY]),
        batch[layout.ACTION_KEY],
    )
    changed_losses, changed_info = policy.forward(changed, reduction="none")
    torch.testing.assert_close(changed_losses, losses, atol=1e-6, rtol=0)
    assert changed_info["action_loss"] == pytest.approx(info["action_loss"], abs=1e-6)

    # The current-frame mask (the fallback without the dataset's masks) counts those targets: its loss differs
    # and follows the masked values.
    table, policy.chunk_action_masks = policy.chunk_action_masks, None
    try:
        current_only = policy.forward(batch, reduction="none")[0]
        current_only_changed = policy.forward(changed, reduction="none")[0]
    finally:
        policy.chunk_action_masks = table
    assert not torch.allclose(current_only[differs], losses[differs])
    affected = masked_future.flatten(1).any(1)
    assert not torch.allclose(current_only_changed[affected], current_only[affected])
    torch.testing.assert_close(current_only[~differs], losses[~differs], atol=1e-6, rtol=0)


def test_a_batch_from_another_dataset_is_refused(policy_and_batch):
    policy, batch = policy_and_batch[:2]
    with pytest.raises(ValueError, match="lies outside the 48 frames"):
        policy.forward(dict(batch, index=batch["index"] + 1_000))
    crossing = dict(batch, index=torch.full_like(batch["index"], HUMAN_FRAMES - 2))
    crossing[f"{layout.ACTION_KEY}_is_pad"] = torch.zeros_like(batch[f"{layout.ACTION_KEY}_is_pad"])
    with pytest.raises(ValueError, match="do not match the dataset"):
        policy.forward(crossing)
    flipped = dict(batch)
    flipped[layout.ACTION_MASK_KEY] = 1.0 - batch[layout.ACTION_MASK_KEY]
    with pytest.raises(ValueError, match="not from the dataset this policy was built with"):
        policy.forward(flipped)
    no_index = {k: v for k, v in batch.items() if k != "index"}
    with pytest.raises(ValueError, match="global frame 'index'"):
        policy.forward(no_index)


def test_finetune_loading_reads_the_new_datasets_masks_and_inference_loading_does_not(
    policy_and_batch, hand_leaves_dataset, tmp_path
):
    from lerobot_egox.policies import MXTPlusPolicy

    policy, batch = policy_and_batch[:2]
    policy.save_pretrained(tmp_path / "model")
    meta = dataset_meta(hand_leaves_dataset, REPO_ID)
    finetune = MXTPlusPolicy.from_pretrained(tmp_path / "model", dataset_stats=meta.stats, dataset_meta=meta)
    assert torch.equal(finetune.chunk_action_masks.packed, policy.chunk_action_masks.packed)
    torch.testing.assert_close(finetune.eval().forward(batch)[0], policy.forward(batch)[0], atol=1e-6, rtol=0)
    assert MXTPlusPolicy.from_pretrained(tmp_path / "model").chunk_action_masks is None


def _write_data_file(root: Path, index: list[int], episodes: list[int]) -> None:
    import numpy as np
    import pyarrow as pa
    import pyarrow.parquet as pq

    (root / "data" / "chunk-000").mkdir(parents=True)
    masks = np.ones((len(index), layout.ACTION.size), dtype=np.float32)
    table = pa.table(
        {
            "index": index,
            "episode_index": episodes,
            layout.ACTION_MASK_KEY: pa.FixedSizeListArray.from_arrays(pa.array(masks.ravel()), layout.ACTION.size),
        }
    )
    pq.write_table(table, root / "data" / "chunk-000" / "file-000.parquet")


@pytest.mark.parametrize(
    ("index", "episodes", "message"),
    [
        ([0, 2, 3], [0, 0, 1], "not contiguous"),
        ([0, 1, 2], [0, 1, 0], "not contiguous"),
        ([0, 1, 1], [0, 0, 0], "more than once"),
    ],
)
def test_inconsistent_data_files_are_refused(tmp_path, index, episodes, message):
    _write_data_file(tmp_path, index, episodes)
    with pytest.raises(ValueError, match=re.escape(message)):
        ChunkActionMasks.from_dataset(tmp_path)


def test_masks_of_a_partly_downloaded_dataset(hand_leaves_dataset, tmp_path):
    """A hub dataset downloaded for ``--dataset.episodes=[1]`` has only that episode's data files: the masks of its
    frames are read, and a batch holding a frame of a missing file is refused clearly."""
    import shutil

    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    root = tmp_path / "partial"
    shutil.copytree(hand_leaves_dataset, root)
    (path,) = sorted((root / "data").glob("*/*.parquet"))
    table = pq.read_table(path)
    pq.write_table(table.filter(pc.equal(table["episode_index"], 1)), path.with_name("file-001.parquet"))
    path.unlink()  # episode 0's file was not downloaded
    masks = ChunkActionMasks.from_dataset(root)
    index, is_pad, expected = _per_step_masks_from_lerobot(hand_leaves_dataset, REPO_ID, 30, episodes=[1])
    assert torch.equal(masks.gather(index, 30, is_pad), expected & ~is_pad.unsqueeze(-1))
    with pytest.raises(ValueError, match="not on disk"):
        masks.gather(torch.tensor([3]), 30, torch.zeros(1, 30, dtype=torch.bool))


def test_a_dataset_without_local_data_files_is_refused(tmp_path):
    with pytest.raises(FileNotFoundError, match=re.escape("not --dataset.streaming")):
        ChunkActionMasks.from_dataset(tmp_path)

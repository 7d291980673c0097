"""Per-chunk-step action masks for training: the dataset's ``observation.action_mask`` of every frame, read once.

LeRobot 0.6.1 loads ``action`` at every chunk step (``action_delta_indices``) but every ``observation.*`` key,
the action mask included, only at ``observation_delta_indices``. The target of chunk step ``s`` of a sample at
global frame ``index`` is the action of frame ``index + s``, so its validity is that frame's action mask.
:class:`ChunkActionMasks` holds the action mask of every frame of a dataset, bit-packed (8 bytes per frame,
8 MB per million frames) plus the episode boundaries, and gathers the masks of ``index + s`` for a batch.
Its buffers are not saved with the policy.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from lerobot_egox import layout

BITS = 8


def read_action_masks(root: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(N, 57) bool action masks of frames ``index = 0 .. N-1`` and (N,) episode indices, from the parquet files
    under ``root/data``. Raises if the dataset's ``index`` column is not ``0 .. N-1`` or an episode is split."""
    import pyarrow.parquet as pq

    files = sorted((Path(root) / "data").glob("*/*.parquet"))
    if not files:
        raise FileNotFoundError(
            f"no parquet files under {Path(root) / 'data'}: the action loss is masked per chunk step with every "
            f"frame's {layout.ACTION_MASK_KEY}, read from the dataset's local files; train on a local or downloaded "
            "dataset (not --dataset.streaming=true)"
        )
    indices, episodes, masks = [], [], []
    for path in files:
        table = pq.read_table(path, columns=["index", "episode_index", layout.ACTION_MASK_KEY])
        column = table.column(layout.ACTION_MASK_KEY).combine_chunks()
        values = np.asarray(column.flatten()).reshape(len(table), -1)
        if values.shape[1] != layout.ACTION.size:
            raise ValueError(f"{path}: {layout.ACTION_MASK_KEY} has {values.shape[1]} dims, not {layout.ACTION.size}")
        indices.append(table.column("index").to_numpy())
        episodes.append(table.column("episode_index").to_numpy())
        masks.append(values > 0)
    index, episode, mask = np.concatenate(indices), np.concatenate(episodes), np.concatenate(masks)
    order = np.argsort(index, kind="stable")
    index, episode, mask = index[order], episode[order], mask[order]
    if not np.array_equal(index, np.arange(len(index))):
        raise ValueError(f"{root}: the 'index' column of the data files is not 0 .. {len(index) - 1} (one per frame)")
    starts = np.flatnonzero(np.diff(episode, prepend=episode[0] - 1))
    if len(np.unique(episode)) != len(starts):
        raise ValueError(f"{root}: an episode's frames are not contiguous in the 'index' column")
    return mask, episode


class ChunkActionMasks(nn.Module):
    """The action masks of every frame of one dataset (non-persistent buffers; move with the policy)."""

    def __init__(self, masks: np.ndarray, episodes: np.ndarray) -> None:
        super().__init__()
        packed = np.packbits(masks, axis=1, bitorder="little")
        self.register_buffer("packed", torch.from_numpy(packed), persistent=False)
        starts = np.flatnonzero(np.diff(episodes, prepend=episodes[0] - 1))
        self.register_buffer("episode_starts", torch.from_numpy(starts).long(), persistent=False)
        self.register_buffer("bit", torch.tensor([1 << i for i in range(BITS)], dtype=torch.uint8), persistent=False)
        self.n_frames = len(masks)

    @classmethod
    def from_dataset(cls, root: str | Path) -> ChunkActionMasks:
        return cls(*read_action_masks(root))

    def gather(self, index: Tensor, chunk_size: int, is_pad: Tensor) -> Tensor:
        """(B, chunk, 57) bool masks of frames ``index + s`` (False at padded steps) for (B,) global ``index``.

        Raises if an unpadded step leaves the sample's episode or the dataset: the batch is not from this dataset.
        """
        index = index.reshape(index.shape[0], -1)[:, 0].long()
        frames = index.unsqueeze(1) + torch.arange(chunk_size, device=index.device)
        keep = ~is_pad
        outside = (frames >= self.n_frames) | (index.unsqueeze(1) < 0)
        episode = torch.searchsorted(self.episode_starts, frames.clamp(0, self.n_frames - 1), right=True)
        if bool((keep & (outside | (episode != episode[:, :1]))).any()):
            raise ValueError(
                f"the batch's 'index' and '{layout.ACTION_KEY}_is_pad' do not match the dataset this policy read "
                f"its action masks from ({self.n_frames} frames): train on the dataset the policy was built with"
            )
        rows = self.packed[frames.clamp(0, self.n_frames - 1)]
        bits = (rows.unsqueeze(-1) & self.bit).ne(0).flatten(-2)[..., : layout.ACTION.size]
        return bits & keep.unsqueeze(-1)

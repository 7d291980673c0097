"""Per-chunk-step action masks for training: the dataset's ``observation.action_mask`` of every frame, read once.

LeRobot 0.6.1 loads ``action`` at every chunk step (``action_delta_indices``) but every ``observation.*`` key,
the action mask included, only at ``observation_delta_indices``. The target of chunk step ``s`` of a sample at
global frame ``index`` is the action of frame ``index + s``, so its validity is that frame's action mask.
:class:`ChunkActionMasks` holds the action mask of every frame of a dataset, bit-packed (8 bytes per frame), and
each frame's episode end (4 bytes per frame): 12 MB per million frames. It gathers the masks of ``index + s`` for
a batch and is not saved with the policy.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from lerobot_egox import layout

BITS = 8


def read_action_masks(root: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(N, 57) bool action masks of frames ``index = 0 .. N-1`` and (N,) episode indices, from the parquet files
    under ``root/data``, with ``N`` the highest index + 1. Frames whose data file is not on disk (a hub dataset
    downloaded for a ``--dataset.episodes`` subset only) get episode -1. Raises if a frame index appears twice or
    an episode's frames are not one contiguous index range."""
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
    if not len(index):
        raise ValueError(f"{root}: the data files hold no frames")
    if len(np.unique(index)) != len(index):
        raise ValueError(f"{root}: a frame 'index' appears more than once in the data files")
    n_frames = int(index.max()) + 1
    all_masks = np.zeros((n_frames, layout.ACTION.size), dtype=bool)
    all_episodes = np.full(n_frames, -1, dtype=np.int64)
    all_masks[index], all_episodes[index] = mask, episode
    runs = all_episodes[np.flatnonzero(np.diff(all_episodes, prepend=all_episodes[0] - 1))]
    runs = runs[runs >= 0]
    if len(np.unique(runs)) != len(runs):
        raise ValueError(f"{root}: an episode's frames are not contiguous in the 'index' column")
    return all_masks, all_episodes


class ChunkActionMasks:
    """The action masks of every frame of one dataset. Plain tensors, not module buffers: not saved with the
    policy and not broadcast by distributed training; they follow the batch's device on first use."""

    def __init__(self, masks: np.ndarray, episodes: np.ndarray) -> None:
        self.packed = torch.from_numpy(np.packbits(masks, axis=1, bitorder="little"))
        starts = np.flatnonzero(np.diff(episodes, prepend=episodes[0] - 1))
        ends = np.append(starts[1:], len(episodes))
        # Per frame, the end (exclusive) of its episode, 0 for frames not on disk; int32 (4 bytes per frame).
        episode_end = np.repeat(ends, ends - starts)
        self.episode_end = torch.from_numpy(np.where(episodes >= 0, episode_end, 0).astype(np.int32))
        self.bit = torch.tensor([1 << i for i in range(BITS)], dtype=torch.uint8)
        self.n_frames = len(masks)

    def _to(self, device: torch.device) -> None:
        if self.packed.device != device:
            self.packed, self.episode_end, self.bit = (t.to(device) for t in (self.packed, self.episode_end, self.bit))

    @classmethod
    def from_dataset(cls, root: str | Path) -> ChunkActionMasks:
        return cls(*read_action_masks(root))

    def gather(self, index: Tensor, chunk_size: int, is_pad: Tensor) -> Tensor:
        """(B, chunk, 57) bool masks of frames ``index + s`` (False at padded steps) for (B,) global ``index``.

        Raises if an unpadded step leaves the sample's episode or the dataset: the batch is not from this dataset.
        """
        self._to(index.device)
        index = index.reshape(index.shape[0], -1)[:, 0].long()
        frames = index.unsqueeze(1) + torch.arange(chunk_size, device=index.device)
        keep = ~is_pad
        if bool((index < 0).any() | (index >= self.n_frames).any()):
            raise ValueError(f"the batch's 'index' lies outside the {self.n_frames} frames this policy read masks of")
        end = self.episode_end[index].long().unsqueeze(1)
        if bool((end == 0).any()):
            raise ValueError(
                "the batch holds frames whose data files were not on disk when the policy read the action masks: "
                "download every episode you train on before building the policy (a --dataset.episodes subset is fine)"
            )
        if bool((keep & (frames >= end)).any()):
            raise ValueError(
                f"the batch's 'index' and '{layout.ACTION_KEY}_is_pad' do not match the dataset this policy read "
                f"its action masks from ({self.n_frames} frames): train on the dataset the policy was built with"
            )
        rows = self.packed[frames.clamp(0, self.n_frames - 1)]
        bits = (rows.unsqueeze(-1) & self.bit).ne(0).flatten(-2)[..., : layout.ACTION.size]
        return bits & keep.unsqueeze(-1)

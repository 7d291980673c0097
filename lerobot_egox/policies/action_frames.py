"""Chunk-relative EE-pose actions (``--policy.action_frame=chunk_relative``): EgoScale's ``(W_0)^-1 W_t``.

Each EE-pose action of a chunk becomes the transform from the end effector at the chunk's first frame to its
target at chunk step ``t``, both taken in one frame that the camera's motion does not move: F_u at episode start.
The EgoX contract stores EE poses in the *current* F_u and the camera-carrying body's pose ``B`` relative to F_u
at episode start, so with ``E_0`` the current frame's observed EE pose (``observation.state``) and ``A_t`` the EE
target of chunk step ``t`` (``action``):

    W_0 = B_0 E_0,   W_t = B_t A_t,   dW_t = (W_0)^-1 W_t,

where ``B_0`` is the current frame's body pose (state) and ``B_t`` the body-pose action of step ``t`` for an
embodiment that has one (the human, mobile bases); for the others the camera does not move within a chunk, ``B_t =
B_0`` cancels and ``dW_t = (E_0)^-1 A_t``. ``dW_t`` does not change under a rigid change of F_u (a camera mounted
elsewhere on the same body) and is the identity for an end effector that stays put while the head moves. At
inference :meth:`ChunkFrame.to_absolute` inverts it, ``A_t = (B_t)^-1 W_0 dW_t``, with ``B_t`` the predicted
(absolute) body-pose action. Body-pose and keypoint actions stay as they are.

A relative target is valid where the action of step ``t`` is (mask and padding, as for absolute targets) and the
current frame's state has the EE pose (and the body pose, for an embodiment with a body-pose action): a chunk
whose first frame lost the hand has no reference. :func:`chunk_relative_stats` gives the per-embodiment
statistics the policy normalises these targets with. The poses go through ``lerobot_egox.geometry`` in float64
NumPy (the targets are data, so no gradient flows through them).
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from lerobot_egox import geometry, layout
from lerobot_egox.embodiments import EmbodimentSpec, embodiment_by_id
from lerobot_egox.statistics import MIN_STD

BODY_SLOT = "body_pose"
EE_POSE_SLOTS = tuple(f"{side}_ee_pose" for side in layout.SIDES)
# Chunk starts per embodiment that chunk_relative_stats estimates the statistics from, evenly spread over its frames.
STATS_MAX_CHUNKS = 20_000
# The chunk starts transformed at once by chunk_relative_stats (memory: about 2 KB per start and chunk step).
STATS_BLOCK = 2_048
# The pose slots lead both vectors at the same offsets, so a prefix of this many dims holds all of them.
POSE_PREFIX = layout.ACTION.offsets[EE_POSE_SLOTS[-1]].stop
assert all(layout.STATE.offsets[s] == layout.ACTION.offsets[s] for s in (BODY_SLOT, *EE_POSE_SLOTS))


def _transforms(vector: np.ndarray, valid: np.ndarray, slot: str) -> tuple[np.ndarray, np.ndarray]:
    """(..., 4, 4) transforms of a pose slot and (...) bool where it is valid (every dim valid, a well-defined 6D
    rotation); invalid poses become the identity, so nothing downstream divides by a zero rotation column."""
    span = layout.ACTION.offsets[slot]
    pose, ok = vector[..., span], valid[..., span].all(-1)
    ok = ok & ~geometry.rot6d_is_degenerate(pose[..., 3:])
    identity = geometry.pose9_from_transform(np.eye(4))
    return geometry.transform_from_pose9(np.where(ok[..., None], pose, identity)), ok


def relative_chunk(
    state: np.ndarray,
    state_valid: np.ndarray,
    action: np.ndarray,
    action_valid: np.ndarray,
    slots: Iterable[str],
    body_action: bool,
) -> tuple[np.ndarray, np.ndarray]:
    """Chunk-relative actions and their validity.

    ``state``/``state_valid``: (N, D) current frames (D >= :data:`POSE_PREFIX`); ``action``/``action_valid``:
    (N, H, D') chunks. Returns (N, H, D') float64 actions whose EE-pose ``slots`` are ``dW_t`` (0 where invalid)
    and the (N, H, D') bool validity, which for those slots also needs the reference (see the module docstring).
    """
    out = action.astype(np.float64)
    valid = action_valid.astype(bool)
    if body_action:
        body_0, body_0_ok = _transforms(state, state_valid, BODY_SLOT)
        body_t, body_t_ok = _transforms(out, valid, BODY_SLOT)
    for slot in slots:
        ee_0, reference_ok = _transforms(state, state_valid, slot)
        ee_t, step_ok = _transforms(out, valid, slot)
        reference, world = ee_0, ee_t
        if body_action:
            reference, world = body_0 @ ee_0, body_t @ ee_t
            reference_ok, step_ok = reference_ok & body_0_ok, step_ok & body_t_ok
        delta = geometry.relative_transform(reference[:, None], world)
        ok = reference_ok[:, None] & step_ok
        span = layout.ACTION.offsets[slot]
        out[..., span] = np.where(ok[..., None], geometry.pose9_from_transform(delta), 0.0)
        valid[..., span] = ok[..., None]
    return out, valid


def absolute_chunk(
    state: np.ndarray, state_valid: np.ndarray, chunk: np.ndarray, slots: Iterable[str], body_action: bool
) -> np.ndarray:
    """The inverse of :func:`relative_chunk`: (N, H, D') chunks whose EE-pose ``slots`` are ``dW_t`` (the body
    pose, if ``body_action``, absolute) -> absolute EE-pose targets in the current F_u, float64. Raises if a
    row's state lacks the reference pose or a predicted rotation is degenerate."""
    out = chunk.astype(np.float64)
    everywhere = np.ones(out.shape, dtype=bool)
    if body_action:
        body_0, body_0_ok = _transforms(state, state_valid, BODY_SLOT)
        body_t, body_t_ok = _transforms(out, everywhere, BODY_SLOT)
        _check(body_0_ok, f"observation.state {BODY_SLOT}", "the current frame's state has no valid")
        _check(body_t_ok, f"action {BODY_SLOT}", "the predicted chunk has a degenerate 6D rotation in")
    for slot in slots:
        ee_0, reference_ok = _transforms(state, state_valid, slot)
        delta, delta_ok = _transforms(out, everywhere, slot)
        _check(reference_ok, f"observation.state {slot}", "the current frame's state has no valid")
        _check(delta_ok, f"action {slot}", "the predicted chunk has a degenerate 6D rotation in")
        reference = body_0 @ ee_0 if body_action else ee_0
        world = reference[:, None] @ delta
        ee_t = geometry.relative_transform(body_t, world) if body_action else world
        out[..., layout.ACTION.offsets[slot]] = geometry.pose9_from_transform(ee_t)
    return out


def _check(ok: np.ndarray, field: str, what: str) -> None:
    if not ok.all():
        rows = sorted({int(r) for r in np.argwhere(~ok)[:, 0]})
        raise ValueError(
            f"chunk-relative actions cannot be made absolute for batch rows {rows[:10]}: {what} {field}. "
            "The reference of --policy.action_frame=chunk_relative is the current end-effector pose, which the "
            "robot's observation must carry; train with --policy.action_frame=absolute otherwise"
        )


class ChunkFrame:
    """The chunk-relative transform of one embodiment's EE-pose actions, on batched tensors (any device)."""

    def __init__(self, spec: EmbodimentSpec) -> None:
        action_slots = spec.slot_sizes(layout.ACTION_KEY)
        self.slots = [slot for slot in EE_POSE_SLOTS if slot in action_slots]
        self.body_action = BODY_SLOT in action_slots

    def to_relative(
        self, state: Tensor, state_mask: Tensor, action: Tensor, action_valid: Tensor
    ) -> tuple[Tensor, Tensor]:
        """(n, chunk, 57) relative actions and their (n, chunk, 57) bool validity, from the current frame's state
        and mask (n, 105) and the chunk's actions and per-step validity (n, chunk, 57)."""
        rel, valid = relative_chunk(
            *(_numpy(t) for t in (state, state_mask, action, action_valid)), self.slots, self.body_action
        )
        return torch.as_tensor(rel, dtype=action.dtype, device=action.device), torch.as_tensor(
            valid, device=action.device
        )

    def to_absolute(self, state: Tensor, state_mask: Tensor, chunk: Tensor) -> Tensor:
        """(n, chunk, 57) absolute actions from predicted relative ones and the current frame's state (n, 105)."""
        out = absolute_chunk(_numpy(state), _numpy(state_mask), _numpy(chunk), self.slots, self.body_action)
        return torch.as_tensor(out, dtype=chunk.dtype, device=chunk.device)


def _numpy(tensor: Tensor) -> np.ndarray:
    return tensor.detach().to("cpu", torch.float64).numpy()


def _read_pose_columns(root: Path) -> dict[str, np.ndarray]:
    """The pose dims (:data:`POSE_PREFIX`) of state, action and their masks, with ``index``, ``episode_index`` and
    the embodiment id of every frame under ``root/data``, sorted by ``index``."""
    import pyarrow.parquet as pq

    files = sorted((Path(root) / "data").glob("*/*.parquet"))
    if not files:
        raise FileNotFoundError(
            f"no parquet files under {Path(root) / 'data'}: --policy.action_frame=chunk_relative computes the "
            "statistics of chunk-relative actions from the training dataset's local files"
        )
    vectors = (layout.STATE_KEY, layout.STATE_MASK_KEY, layout.ACTION_KEY, layout.ACTION_MASK_KEY)
    parts: dict[str, list[np.ndarray]] = {key: [] for key in (*vectors, "index", "episode_index", "embodiment")}
    for path in files:
        table = pq.read_table(path, columns=[*vectors, "index", "episode_index", layout.EMBODIMENT_ID_KEY])
        for key in vectors:
            flat = np.asarray(table.column(key).combine_chunks().flatten())
            parts[key].append(flat.reshape(len(table), -1)[:, :POSE_PREFIX])
        parts["index"].append(table.column("index").to_numpy())
        parts["episode_index"].append(table.column("episode_index").to_numpy())
        ids = table.column(layout.EMBODIMENT_ID_KEY).combine_chunks()  # int64, or a list of one int64
        ids = ids.flatten() if hasattr(ids, "flatten") else ids
        parts["embodiment"].append(np.asarray(ids).reshape(len(table), -1)[:, 0])
    columns = {key: np.concatenate(values) for key, values in parts.items()}
    order = np.argsort(columns["index"], kind="stable")
    return {key: values[order] for key, values in columns.items()}


def chunk_relative_stats(root: str | Path, chunk_size: int) -> dict[str, dict[str, tuple[np.ndarray, np.ndarray]]]:
    """Per embodiment and EE-pose action slot, the valid-only ``(mean, std)`` (each (9,), std at least
    :data:`~lerobot_egox.statistics.MIN_STD`) of the chunk-relative targets of the dataset at ``root``.

    The targets are those the policy trains on: for chunk starts at frame ``i``, every chunk step ``s`` with
    ``i + s`` inside the episode, :func:`relative_chunk` of frame ``i``'s state and frame ``i + s``'s action.
    At most :data:`STATS_MAX_CHUNKS` chunk starts per embodiment, evenly spaced over its frames, enter the sums.
    A slot never valid gets mean 0 and std 1.
    """
    columns = _read_pose_columns(Path(root))
    episode = columns["episode_index"]
    starts = np.flatnonzero(np.diff(episode, prepend=episode[:1] - 1))
    episode_end = np.repeat(np.append(starts[1:], len(episode)), np.diff(np.append(starts, len(episode))))
    out = {}
    for emb_id in np.unique(columns["embodiment"]):
        spec = embodiment_by_id(int(emb_id))
        frame = ChunkFrame(spec)
        frames = np.flatnonzero(columns["embodiment"] == emb_id)
        frames = frames[:: max(1, -(-len(frames) // STATS_MAX_CHUNKS))]
        total = np.zeros(POSE_PREFIX)
        total_sq = np.zeros(POSE_PREFIX)
        count = np.zeros(POSE_PREFIX)
        for block in np.array_split(frames, max(1, -(-len(frames) // STATS_BLOCK))):
            steps = block[:, None] + np.arange(chunk_size)
            inside = steps < episode_end[block][:, None]
            steps = np.minimum(steps, episode_end[block][:, None] - 1)
            action_valid = (columns[layout.ACTION_MASK_KEY][steps] > 0) & inside[..., None]
            rel, valid = relative_chunk(
                columns[layout.STATE_KEY][block],
                columns[layout.STATE_MASK_KEY][block] > 0,
                columns[layout.ACTION_KEY][steps],
                action_valid,
                frame.slots,
                frame.body_action,
            )
            total += np.where(valid, rel, 0.0).sum((0, 1))
            total_sq += np.where(valid, rel**2, 0.0).sum((0, 1))
            count += valid.sum((0, 1))
        mean = total / np.maximum(count, 1)
        std = np.maximum(np.sqrt(np.maximum(total_sq / np.maximum(count, 1) - mean**2, 0.0)), MIN_STD)
        never = count == 0
        mean, std = np.where(never, 0.0, mean), np.where(never, 1.0, std)
        out[spec.name] = {
            slot: (mean[layout.ACTION.offsets[slot]], std[layout.ACTION.offsets[slot]]) for slot in frame.slots
        }
    return out

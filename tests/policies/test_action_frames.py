"""Chunk-relative EE-pose actions: the transform and its inverse on real chunks (LeRobot-loaded synthetic episodes of
a moving-head human, G1 and xArm7), invariance to a rigid change of F_u, masks and padding, the statistics, and the
MXT+ option ``action_frame=chunk_relative`` that uses them."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from mxt_testing import build_policy, training_batches

from lerobot_egox import geometry, layout
from lerobot_egox.embodiments import embodiment_by_id, get_embodiment
from lerobot_egox.policies.action_frames import (
    BODY_SLOT,
    EE_POSE_SLOTS,
    ChunkFrame,
    absolute_chunk,
    chunk_relative_stats,
    relative_chunk,
)
from lerobot_egox.policies.action_masks import ChunkActionMasks
from lerobot_egox.statistics import valid_stats

REPO_ID = "local/egomotion"
EMBODIMENTS = ("human", "g1", "xarm7")
IDENTITY_POSE = geometry.pose9_from_transform(np.eye(4))
POSE_SLOTS = (BODY_SLOT, *EE_POSE_SLOTS)


@pytest.fixture(scope="module")
def egomotion_dataset(tmp_path_factory):
    """A human whose head moves (body-pose actions), G1 and xArm7 (fixed cameras); hands lost on some frames."""
    from lerobot_egox.synthetic import write_synthetic_dataset

    root = tmp_path_factory.mktemp("datasets") / "egomotion"
    return write_synthetic_dataset(root, embodiments=EMBODIMENTS, episodes=2, frames=40, seed=5, dropout=0.2)


@pytest.fixture(scope="module")
def relative_policy(egomotion_dataset):
    return build_policy(egomotion_dataset, repo_id=REPO_ID, action_frame="chunk_relative").eval()


@pytest.fixture(scope="module")
def chunks(relative_policy, egomotion_dataset):
    """Real chunks of every embodiment as lerobot-train loads them: embodiment -> (state, state mask, action, per-step
    validity), float64 NumPy, current frame only."""
    out: dict[str, list] = {name: [] for name in EMBODIMENTS}
    batches = training_batches(relative_policy, egomotion_dataset, 60, REPO_ID, seed=2)
    for _ in range(3):
        batch = next(batches)
        valid = relative_policy._target_valid(batch)
        ids = batch[layout.EMBODIMENT_ID_KEY][:, 0]
        for emb_id in ids.unique().tolist():
            rows = ids == emb_id
            values = (batch[layout.STATE_KEY][rows, 0], batch[layout.STATE_MASK_KEY][rows, 0] > 0)
            values += (batch[layout.ACTION_KEY][rows], valid[rows])
            out[embodiment_by_id(emb_id).name].append([v.double().numpy() for v in values])
    return {name: [np.concatenate(parts) for parts in zip(*lists, strict=True)] for name, lists in out.items()}


def _ee_dims(slots) -> np.ndarray:
    dims = np.zeros(layout.ACTION.size, dtype=bool)
    for slot in slots:
        dims[layout.ACTION.offsets[slot]] = True
    return dims


def _references_ok(state_mask: torch.Tensor, name: str) -> bool:
    """Whether a current frame's state mask (105,) has every EE pose the embodiment's chunk-relative actions need."""
    return all(bool(state_mask[layout.STATE.offsets[s]].all()) for s in ChunkFrame(get_embodiment(name)).slots)


def _relative(name: str, state, state_valid, action, action_valid):
    frame = ChunkFrame(get_embodiment(name))
    return relative_chunk(state, state_valid, action, action_valid, frame.slots, frame.body_action)


def _change_fu(vector: np.ndarray, mount: np.ndarray, slots) -> np.ndarray:
    """The data with F_u moved rigidly on the camera body by ``mount``: EE poses ``M E``, body pose ``M B M^-1``."""
    out = vector.copy()
    for slot in slots:
        span = layout.ACTION.offsets[slot]
        pose = geometry.transform_from_pose9(vector[..., span])
        moved = mount @ pose @ geometry.se3_inverse(mount) if slot == BODY_SLOT else mount @ pose
        out[..., span] = geometry.pose9_from_transform(moved)
    return out


@pytest.mark.parametrize("name", EMBODIMENTS)
def test_round_trip_is_exact_on_real_chunks(chunks, name):
    state, state_valid, action, action_valid = chunks[name]
    relative, valid = _relative(name, state, state_valid, action, action_valid)
    frame = ChunkFrame(get_embodiment(name))
    rows = np.stack([state_valid[:, layout.STATE.offsets[s]].all(-1) for s in frame.slots], -1).all(-1)
    assert rows.sum() >= 10, "the test needs chunks whose reference poses are all there"
    # Invalid steps hold 0; give them any rotation so that the inverse, which refuses a degenerate one, runs.
    filled = relative.copy()
    for slot in frame.slots:
        span = layout.ACTION.offsets[slot]
        filled[..., span] = np.where(valid[..., span], relative[..., span], IDENTITY_POSE)
    back = absolute_chunk(state[rows], state_valid[rows], filled[rows], frame.slots, frame.body_action)
    for slot in frame.slots:
        span = layout.ACTION.offsets[slot]
        ok = valid[rows][..., span]
        assert ok.any()
        np.testing.assert_allclose(back[..., span][ok], action[rows][..., span][ok], atol=2e-6, rtol=0)
        # The relative targets are not the absolute ones (so the comparison above could fail).
        assert np.abs(relative[rows][..., span][ok] - action[rows][..., span][ok]).max() > 0.05
    others = ~_ee_dims(frame.slots)
    np.testing.assert_array_equal(relative[..., others], action[..., others])


@pytest.mark.parametrize("name", EMBODIMENTS)
def test_targets_do_not_change_with_a_rigid_change_of_fu(chunks, name):
    state, state_valid, action, action_valid = chunks[name]
    rng = np.random.default_rng(0)
    mount = geometry.se3(geometry.rot_z(0.7) @ geometry.rot_y(-0.4) @ geometry.rot_x(1.1), rng.normal(0, 0.3, 3))
    frame = ChunkFrame(get_embodiment(name))
    action_slots = [*frame.slots, BODY_SLOT] if frame.body_action else frame.slots
    moved_state = _change_fu(state, mount, [s for s in POSE_SLOTS if state_valid[:, layout.STATE.offsets[s]].any()])
    moved_action = _change_fu(action, mount, action_slots)
    reference, valid = _relative(name, state, state_valid, action, action_valid)
    moved, moved_valid = _relative(name, moved_state, state_valid, moved_action, action_valid)
    np.testing.assert_array_equal(moved_valid, valid)
    for slot in frame.slots:
        span = layout.ACTION.offsets[slot]
        np.testing.assert_allclose(moved[..., span], reference[..., span], atol=1e-9, rtol=0)
        assert np.abs(moved_action[..., span] - action[..., span])[valid[..., span]].max() > 0.1


def test_an_end_effector_held_still_while_the_head_moves_has_identity_targets(chunks):
    """Egomotion cancels: the human's real head motion, with each hand fixed in the episode frame."""
    state, state_valid, action, action_valid = chunks["human"]
    body_0 = geometry.transform_from_pose9(state[:, layout.STATE.offsets[BODY_SLOT]])
    body_t = geometry.transform_from_pose9(action[..., layout.ACTION.offsets[BODY_SLOT]])
    assert np.abs(body_t - body_0[:, None]).max() > 0.02, "the head should move within the chunks"
    still_state, still_action = state.copy(), action.copy()
    for i, slot in enumerate(EE_POSE_SLOTS):
        span = layout.ACTION.offsets[slot]
        world = geometry.se3(geometry.rot_z(0.3 * i), [0.5, 0.2 - 0.4 * i, -0.3])
        still_state[:, span] = geometry.pose9_from_transform(geometry.se3_inverse(body_0) @ world)
        still_action[..., span] = geometry.pose9_from_transform(geometry.se3_inverse(body_t) @ world)
    relative, valid = _relative("human", still_state, state_valid, still_action, action_valid)
    for slot in EE_POSE_SLOTS:
        span = layout.ACTION.offsets[slot]
        assert valid[..., span].any()
        still = relative[..., span][valid[..., span].all(-1)]
        np.testing.assert_allclose(still, np.broadcast_to(IDENTITY_POSE, still.shape), atol=1e-9)


def test_masks_and_padding_carry_over_and_a_lost_reference_masks_its_chunk(chunks):
    state, state_valid, action, action_valid = chunks["human"]
    relative, valid = _relative("human", state, state_valid, action, action_valid)
    assert np.isfinite(relative).all()
    for slot in EE_POSE_SLOTS:
        span = layout.ACTION.offsets[slot]
        reference_ok = state_valid[:, span].all(-1) & state_valid[:, layout.STATE.offsets[BODY_SLOT]].all(-1)
        step_ok = action_valid[..., span].all(-1) & action_valid[..., layout.ACTION.offsets[BODY_SLOT]].all(-1)
        assert (~reference_ok).any() and (reference_ok[:, None] & ~step_ok).any(), "the chunks should lose hands"
        np.testing.assert_array_equal(valid[..., span], (reference_ok[:, None] & step_ok)[..., None].repeat(9, -1))
        assert (relative[..., span][~valid[..., span]] == 0).all()
    # Masked entries hold exactly 0 in the data (a degenerate rotation): nothing turns them into NaN.
    zeros = relative_chunk(np.zeros_like(state), state_valid, np.zeros_like(action), action_valid, EE_POSE_SLOTS, True)
    assert np.isfinite(zeros[0]).all() and not zeros[1][..., layout.ACTION.offsets["right_ee_pose"]].any()


def test_statistics_are_those_of_every_training_chunk(egomotion_dataset, relative_policy):
    """chunk_relative_stats against the targets of every chunk LeRobot loads (chunk steps past the episode end are
    padding and do not count), per embodiment."""
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    config = relative_policy.config
    chunk_times = resolve_delta_timestamps(config, _meta(egomotion_dataset))[layout.ACTION_KEY]
    dataset = LeRobotDataset(REPO_ID, root=egomotion_dataset, delta_timestamps={layout.ACTION_KEY: chunk_times})
    masks = ChunkActionMasks.from_dataset(egomotion_dataset)
    sums: dict[str, list[np.ndarray]] = {}
    for item in torch.utils.data.DataLoader(dataset, batch_size=64):
        step_valid = masks.gather(item["index"], config.chunk_size, item[f"{layout.ACTION_KEY}_is_pad"])
        ids = item[layout.EMBODIMENT_ID_KEY].reshape(-1)
        for emb_id in ids.unique().tolist():
            rows = ids == emb_id
            name = embodiment_by_id(emb_id).name
            rel, valid = _relative(
                name,
                item[layout.STATE_KEY][rows].double().numpy(),
                item[layout.STATE_MASK_KEY][rows].numpy() > 0,
                item[layout.ACTION_KEY][rows].double().numpy(),
                step_valid[rows].numpy(),
            )
            acc = sums.setdefault(name, [np.zeros(57), np.zeros(57), np.zeros(57)])
            acc[0] += np.where(valid, rel, 0).sum((0, 1))
            acc[1] += np.where(valid, rel**2, 0).sum((0, 1))
            acc[2] += valid.sum((0, 1))
    stats = chunk_relative_stats(egomotion_dataset, config.chunk_size)
    assert sorted(stats) == sorted(EMBODIMENTS)
    for name, (total, total_sq, count) in sums.items():
        for slot, (mean, std) in stats[name].items():
            span = layout.ACTION.offsets[slot]
            expected = total[span] / count[span]
            np.testing.assert_allclose(mean, expected, atol=1e-6)
            np.testing.assert_allclose(
                std, np.maximum(np.sqrt(total_sq[span] / count[span] - expected**2), 0.01), atol=1e-6
            )


def _meta(root):
    from mxt_testing import dataset_meta

    return dataset_meta(root, REPO_ID)


def test_the_policy_normalises_relative_targets_with_their_statistics(relative_policy, egomotion_dataset):
    stats = chunk_relative_stats(egomotion_dataset, relative_policy.config.chunk_size)
    dataset_stats = _meta(egomotion_dataset).stats
    for name in EMBODIMENTS:
        norm = relative_policy.embodiment_modules[name].normalizer
        absolute = valid_stats(dataset_stats, layout.ACTION_KEY, name)
        relative_dims = np.zeros(layout.ACTION.size, dtype=bool)
        for slot, (mean, std) in stats[name].items():
            span = layout.ACTION.offsets[slot]
            relative_dims[span] = True
            np.testing.assert_allclose(norm.action_mean[span].numpy(), mean, atol=1e-6)
            np.testing.assert_allclose(norm.action_std[span].numpy(), std, atol=1e-6)
        np.testing.assert_allclose(norm.action_mean[~relative_dims].numpy(), absolute["mean"][~relative_dims])
        np.testing.assert_allclose(norm.action_std[~relative_dims].numpy(), absolute["std"][~relative_dims])


def test_predicted_chunks_come_back_absolute(relative_policy, egomotion_dataset):
    """With every action expert outputting a constant normalised chunk c, the policy returns, for the EE poses,
    the reference pose composed with the relative pose c * std + mean (body pose cancelling for the fixed-camera
    embodiments): red if the prediction were returned relative."""
    policy = copy.deepcopy(relative_policy)
    batch = next(training_batches(policy, egomotion_dataset, 60, REPO_ID, seed=2))
    names = [embodiment_by_id(int(i)).name for i in batch[layout.EMBODIMENT_ID_KEY][:, 0]]
    rows = [
        i
        for i, name in enumerate(names)
        if name != "human" and _references_ok(batch[layout.STATE_MASK_KEY][i, 0], name)
    ]
    assert {names[i] for i in rows} == {"g1", "xarm7"}
    frame = {k: v[rows] for k, v in batch.items() if isinstance(v, torch.Tensor)}
    for name in ("g1", "xarm7"):
        for expert in policy.embodiment_modules[name].action_experts.values():
            expert[-1].weight.data.zero_()
    out = policy.predict_action_chunk(frame)
    for i, row in enumerate(rows):
        mods = policy.embodiment_modules[names[row]]
        for slot in ChunkFrame(get_embodiment(names[row])).slots:
            span = layout.ACTION.offsets[slot]
            bias = mods.action_experts[slot][-1].bias.detach().view(policy.config.chunk_size, 9)
            relative = (bias * mods.normalizer.action_std[span] + mods.normalizer.action_mean[span]).double().numpy()
            reference = geometry.transform_from_pose9(frame[layout.STATE_KEY][i, 0, span].double().numpy())
            expected = geometry.pose9_from_transform(reference @ geometry.transform_from_pose9(relative))
            np.testing.assert_allclose(out[i, :, span].numpy(), expected, atol=1e-5)
            assert np.abs(out[i, :, span].numpy() - relative).max() > 0.1


def test_a_policy_without_the_dataset_files_cannot_normalise_relative_targets(egomotion_dataset):
    from lerobot_egox.policies.modeling_mxt_plus import MXTPlusPolicy

    config = build_policy(egomotion_dataset, repo_id=REPO_ID, action_frame="chunk_relative").config
    with pytest.raises(ValueError, match="build the policy with the dataset's metadata"):
        MXTPlusPolicy(config, dataset_stats=_meta(egomotion_dataset).stats)


def test_masked_and_unreferenced_targets_do_not_change_the_loss(relative_policy, egomotion_dataset):
    policy = relative_policy
    batch = next(training_batches(policy, egomotion_dataset, 40, REPO_ID, shuffle=False))
    losses, _ = policy.forward(batch, reduction="none")
    step_valid = policy._target_valid(batch)
    ee_dims = torch.zeros(layout.ACTION.size, dtype=torch.bool)
    reference_lost = torch.zeros_like(step_valid)
    for slot in EE_POSE_SLOTS:
        span = layout.ACTION.offsets[slot]
        ee_dims[span] = True
        lost = ~(batch[layout.STATE_MASK_KEY][:, 0, span] > 0).all(-1)
        reference_lost[..., span] = lost[:, None, None]
    hidden = (~step_valid | reference_lost) & ee_dims
    assert (reference_lost & step_valid).any(), "the batch should hold chunks whose first frame lost a hand"
    changed = dict(batch)
    noise = 0.3 * torch.randn_like(batch[layout.ACTION_KEY])
    changed[layout.ACTION_KEY] = torch.where(hidden, batch[layout.ACTION_KEY] + noise, batch[layout.ACTION_KEY])
    torch.testing.assert_close(policy.forward(changed, reduction="none")[0], losses, atol=1e-6, rtol=0)
    # The same change on counted targets does change the loss.
    changed[layout.ACTION_KEY] = torch.where(
        ~hidden & ee_dims, batch[layout.ACTION_KEY] + noise, batch[layout.ACTION_KEY]
    )
    assert not torch.allclose(policy.forward(changed, reduction="none")[0], losses, atol=1e-4)


def test_checkpoint_keeps_the_relative_statistics_and_finetuning_recomputes_them(
    relative_policy, egomotion_dataset, z1_xarm7_dataset, tmp_path
):
    from lerobot_egox.policies.modeling_mxt_plus import MXTPlusPolicy

    relative_policy.save_pretrained(tmp_path)
    loaded = MXTPlusPolicy.from_pretrained(tmp_path)  # inference loading: no dataset
    assert loaded.config.action_frame == "chunk_relative" and loaded.chunk_relative_stats is None
    for name in EMBODIMENTS:
        for buffer in ("action_mean", "action_std"):
            saved = getattr(relative_policy.embodiment_modules[name].normalizer, buffer)
            torch.testing.assert_close(getattr(loaded.embodiment_modules[name].normalizer, buffer), saved)
    target = _meta(z1_xarm7_dataset)  # finetuning on another dataset (xarm7 again, and a new z1)
    tuned = MXTPlusPolicy.from_pretrained(tmp_path, dataset_stats=target.stats, dataset_meta=target)
    stats = chunk_relative_stats(z1_xarm7_dataset, tuned.config.chunk_size)
    for name in ("xarm7", "z1"):
        span = layout.ACTION.offsets["right_ee_pose"]
        mean, std = stats[name]["right_ee_pose"]
        np.testing.assert_allclose(tuned.embodiment_modules[name].normalizer.action_mean[span].numpy(), mean, atol=1e-6)
        np.testing.assert_allclose(tuned.embodiment_modules[name].normalizer.action_std[span].numpy(), std, atol=1e-6)
    old = relative_policy.embodiment_modules["xarm7"].normalizer.action_mean[span]
    assert not torch.allclose(tuned.embodiment_modules["xarm7"].normalizer.action_mean[span], old, atol=1e-3)

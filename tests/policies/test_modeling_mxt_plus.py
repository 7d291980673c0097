"""Behaviour of the MXT+ / MXT model: masking, batch independence, mixed embodiments, EMA teachers, dreaming."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch
from mxt_testing import build_policy, dataset_meta, training_batches

from lerobot_egox import layout
from lerobot_egox.embodiments import get_embodiment
from lerobot_egox.policies.modeling_mxt_plus import MXTPlusPolicy, MXTPolicy
from lerobot_egox.statistics import valid_stats

ATOL = 1e-5


def _rows(batch: dict, rows) -> dict:
    return {k: v[rows] for k, v in batch.items() if isinstance(v, torch.Tensor)}


def _ids(batch: dict) -> torch.Tensor:
    """Per-sample embodiment ids of a training batch (which carries them at every loaded frame)."""
    ids = batch[layout.EMBODIMENT_ID_KEY]
    return ids[:, 0] if ids.ndim == 2 else ids


def _mixed_batch(policy, root, size: int = 8) -> dict:
    """A batch holding both embodiments of the dataset (xarm7 = 3, g1 = 1)."""
    for batch in training_batches(policy, root, size):
        ids = _ids(batch)
        if (ids == 3).any() and (ids == 1).any():
            return batch
    raise AssertionError("unreachable")


@pytest.fixture(scope="module")
def policy(two_embodiment_dataset):
    return build_policy(two_embodiment_dataset).eval()


@pytest.fixture(scope="module")
def batch(policy, two_embodiment_dataset):
    return _mixed_batch(policy, two_embodiment_dataset)


def _slot_dims(slot: str, embodiment: str) -> slice:
    start = layout.STATE.offsets[slot].start
    return slice(start, start + get_embodiment(embodiment).slot_sizes(layout.STATE_KEY)[slot])


@pytest.mark.parametrize("missing_modality", ["mask", "placeholder"])
def test_masked_state_dimension_and_modality_do_not_change_the_output(two_embodiment_dataset, missing_modality):
    policy = build_policy(two_embodiment_dataset, missing_modality=missing_modality).eval()
    batch = _mixed_batch(policy, two_embodiment_dataset)
    xarm = _ids(batch) == 3
    reference = policy.predict_action_chunk(batch)

    masked = {k: v.clone() for k, v in batch.items() if isinstance(v, torch.Tensor)}
    state, mask = masked[layout.STATE_KEY], masked[layout.STATE_MASK_KEY]
    one_dim = _slot_dims("right_ee_pose", "xarm7").start + 2
    whole_slot = _slot_dims("ee_joints", "xarm7")
    mask[xarm, :, one_dim] = 0.0
    mask[xarm, :, whole_slot] = 0.0
    masked_out = policy.predict_action_chunk(masked)
    state[xarm, :, one_dim] = 123.0
    state[xarm, :, whole_slot] = -50.0
    torch.testing.assert_close(policy.predict_action_chunk(masked), masked_out, atol=ATOL, rtol=0)
    # The other embodiment's samples are untouched by all of this.
    torch.testing.assert_close(masked_out[~xarm], reference[~xarm], atol=ATOL, rtol=0)

    # The same change on a valid dimension does change the output, so the check above can fail.
    changed = {k: v.clone() for k, v in batch.items() if isinstance(v, torch.Tensor)}
    changed[layout.STATE_KEY][xarm, :, one_dim] = 123.0
    assert not torch.allclose(policy.predict_action_chunk(changed)[xarm], reference[xarm], atol=1e-3)


def test_one_sample_does_not_depend_on_another(policy, batch):
    single = policy.predict_action_chunk(_rows(batch, slice(0, 1)))
    full = policy.predict_action_chunk(batch)
    torch.testing.assert_close(full[:1], single, atol=ATOL, rtol=0)

    perturbed = {k: v.clone() for k, v in batch.items() if isinstance(v, torch.Tensor)}
    perturbed[layout.STATE_KEY][1:] += 5.0 * torch.randn_like(perturbed[layout.STATE_KEY][1:])
    perturbed[layout.IMAGE_KEY][1:] = torch.rand_like(perturbed[layout.IMAGE_KEY][1:])
    torch.testing.assert_close(policy.predict_action_chunk(perturbed)[:1], single, atol=ATOL, rtol=0)


def test_training_losses_are_per_sample_independent(two_embodiment_dataset):
    """In training mode too (the MXT bug was a (B, B, D) broadcast only in training): per-sample losses of a
    sample do not move when the other samples change."""
    policy = build_policy(two_embodiment_dataset).train()
    batch = _mixed_batch(policy, two_embodiment_dataset)
    losses, _ = policy.forward(batch, reduction="none")
    perturbed = {k: v.clone() for k, v in batch.items() if isinstance(v, torch.Tensor)}
    for key in (layout.STATE_KEY, layout.ACTION_KEY):
        perturbed[key][1:] += torch.randn_like(perturbed[key][1:])
    perturbed_losses, _ = policy.forward(perturbed, reduction="none")
    torch.testing.assert_close(perturbed_losses[0], losses[0], atol=ATOL, rtol=0)
    assert not torch.allclose(perturbed_losses[1:], losses[1:])


def test_mixed_batch_equals_single_embodiment_batches(policy, batch):
    mixed = policy.predict_action_chunk(batch)
    for emb_id in (1, 3):
        rows = (_ids(batch) == emb_id).nonzero().squeeze(1)
        alone = policy.predict_action_chunk(_rows(batch, rows))
        torch.testing.assert_close(mixed[rows], alone, atol=ATOL, rtol=0)
        missing = 1.0 - torch.as_tensor(get_embodiment({1: "g1", 3: "xarm7"}[emb_id]).action_mask)
        assert torch.all(alone * missing == 0), "dimensions the embodiment lacks must be 0"


def test_eval_style_inputs_give_the_training_style_answer(policy, batch):
    """lerobot-eval passes one frame and the embodiment id as a (B, 1) float."""
    chunk = policy.predict_action_chunk(batch)
    eval_batch = {key: batch[key][:, 0] for key in (layout.IMAGE_KEY, layout.STATE_KEY, layout.STATE_MASK_KEY)} | {
        layout.ACTION_MASK_KEY: batch[layout.ACTION_MASK_KEY][:, 0]
    }
    eval_batch[layout.EMBODIMENT_ID_KEY] = batch[layout.EMBODIMENT_ID_KEY][:, :1].float()
    torch.testing.assert_close(policy.predict_action_chunk(eval_batch), chunk, atol=ATOL, rtol=0)
    policy.reset()
    first = policy.select_action(eval_batch)
    torch.testing.assert_close(first, chunk[:, 0], atol=ATOL, rtol=0)
    for step in range(1, policy.config.n_action_steps):
        torch.testing.assert_close(policy.select_action(eval_batch), chunk[:, step], atol=ATOL, rtol=0)


def test_actions_are_unnormalised_with_the_embodiments_statistics(policy, batch, two_embodiment_dataset):
    """A prediction of exactly 0 (normalised) comes out as the embodiment's valid-only action mean."""
    stats = dataset_meta(two_embodiment_dataset).stats
    for name in ("xarm7", "g1"):
        modules = policy.embodiment_modules[name]
        expected = valid_stats(stats, layout.ACTION_KEY, name)
        torch.testing.assert_close(modules.normalizer.action_mean, torch.as_tensor(expected["mean"]))
        torch.testing.assert_close(modules.normalizer.action_std, torch.as_tensor(expected["std"]))


def test_ema_teacher_moves_by_the_decay_and_gets_no_gradient(two_embodiment_dataset):
    policy = build_policy(two_embodiment_dataset, ema_decay=0.9).train()
    batch = _mixed_batch(policy, two_embodiment_dataset)
    teacher = policy.teachers["xarm7"]
    assert not any(p.requires_grad for p in teacher.parameters())
    optimizer = torch.optim.SGD(policy.get_optim_params(), lr=0.1)
    before = [p.detach().clone() for p in teacher.parameters()]
    loss, info = policy.forward(batch)
    loss.backward()
    assert all(p.grad is None for p in teacher.parameters())
    assert info["dream_loss"] > 0
    optimizer.step()
    student = [p.detach().clone() for p in policy.embodiment_modules["xarm7"].teacher_modules().parameters()]
    assert any(not torch.equal(s, t) for s, t in zip(student, before, strict=True)), "the student did not move"
    policy.update()
    for t_old, s_new, t_new in zip(before, student, teacher.parameters(), strict=True):
        torch.testing.assert_close(t_new, 0.9 * t_old + 0.1 * s_new, atol=1e-6, rtol=0)


def test_training_lowers_action_and_dream_losses(two_embodiment_dataset):
    policy = build_policy(two_embodiment_dataset).train()
    optimizer = torch.optim.AdamW(policy.get_optim_params(), lr=1e-3)
    history = []
    batches = list(itertools.islice(training_batches(policy, two_embodiment_dataset, 16), 6))
    for batch in itertools.islice(itertools.cycle(batches), 48):
        loss, info = policy.forward(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        policy.update()
        history.append((info["action_loss"], info["dream_loss"]))
    history = np.array(history)
    first, last = history[:5].mean(0), history[-5:].mean(0)
    assert last[0] < 0.75 * first[0], f"action loss {first[0]:.3f} -> {last[0]:.3f}"
    assert last[1] < 0.7 * first[1], f"dream loss {first[1]:.3f} -> {last[1]:.3f}"


def test_dream_loss_is_masked_past_the_episode_end(two_embodiment_dataset):
    policy = build_policy(two_embodiment_dataset).train()
    batch = _mixed_batch(policy, two_embodiment_dataset)
    pad_keys = [f"{layout.STATE_KEY}_is_pad", f"{layout.IMAGE_KEY}_is_pad"]
    assert all(batch[key].shape == (batch[layout.STATE_KEY].shape[0], 3) for key in pad_keys)
    # LeRobot marks the future frames past an episode's end: the last frame of an episode has no future.
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    meta = dataset_meta(two_embodiment_dataset)
    dataset = LeRobotDataset(
        meta.repo_id, root=two_embodiment_dataset, delta_timestamps=resolve_delta_timestamps(policy.config, meta)
    )
    last = dataset[meta.episodes["length"][0] - 1]
    assert last[pad_keys[0]].tolist() == [False, True, True] and last[pad_keys[1]].tolist() == [False, True, True]
    padded = {k: v.clone() for k, v in batch.items() if isinstance(v, torch.Tensor)}
    for key in pad_keys:
        padded[key][:, 2] = True  # the last offset lies past the episode end for every sample
    losses, _ = policy.forward(padded, reduction="none")
    changed = {k: v.clone() for k, v in padded.items()}
    changed[layout.STATE_KEY][:, 2] += 10.0 * torch.randn_like(changed[layout.STATE_KEY][:, 2])
    changed[layout.IMAGE_KEY][:, 2] = torch.rand_like(changed[layout.IMAGE_KEY][:, 2])
    torch.testing.assert_close(policy.forward(changed, reduction="none")[0], losses, atol=ATOL, rtol=0)
    # With every offset padded there is nothing to dream about.
    for key in pad_keys:
        padded[key][:, 1:] = True
    assert policy.forward(padded)[1]["dream_loss"] == 0.0
    # And an unpadded future does count.
    changed = {k: v.clone() for k, v in batch.items() if isinstance(v, torch.Tensor)}
    changed[layout.IMAGE_KEY][:, 2] = torch.rand_like(changed[layout.IMAGE_KEY][:, 2])
    assert not torch.allclose(policy.forward(changed, reduction="none")[0], policy.forward(batch, reduction="none")[0])


def test_raw_state_dream_mode_trains(two_embodiment_dataset):
    policy = build_policy(two_embodiment_dataset, dream_target="state").train()
    assert len(policy.teachers) == 0
    batch = _mixed_batch(policy, two_embodiment_dataset)
    loss, info = policy.forward(batch)
    loss.backward()
    assert info["dream_loss"] > 0
    assert policy.embodiment_modules["g1"].dream_expert[0].weight.grad is not None


def test_select_action_runs_no_dream_module_and_matches_mxt(two_embodiment_dataset):
    plus = build_policy(two_embodiment_dataset).eval()
    batch = _mixed_batch(plus, two_embodiment_dataset)
    calls = []
    dream_modules = [m.dream_expert for m in plus.embodiment_modules.values()] + list(plus.teachers.values())
    hooks = [mod.register_forward_hook(lambda *_: calls.append(1)) for m in dream_modules for mod in m.modules()]
    plus.reset()
    action = plus.select_action(batch)
    assert calls == []
    plus.forward(batch)
    assert calls, "the hooks must see the dreaming modules during training"
    for hook in hooks:
        hook.remove()

    mxt = build_policy(two_embodiment_dataset, "mxt").eval()
    assert isinstance(mxt, MXTPolicy) and not mxt.config.dreaming
    missing, unexpected = mxt.load_state_dict(plus.state_dict(), strict=False)
    assert not missing and all(k.startswith("teachers.") or ".dream_expert." in k for k in unexpected)
    mxt.reset()
    torch.testing.assert_close(mxt.select_action(batch), action, atol=ATOL, rtol=0)

    # Different dreaming weights (as after dreaming training) leave the actions unchanged.
    with torch.no_grad():
        for module in dream_modules:
            for p in module.parameters():
                p.add_(torch.randn_like(p))
    plus.reset()
    torch.testing.assert_close(plus.select_action(batch), action, atol=ATOL, rtol=0)


def test_unknown_embodiment_at_inference_says_what_to_do(policy, batch):
    z1 = {k: v.clone() for k, v in batch.items() if isinstance(v, torch.Tensor)}
    z1[layout.EMBODIMENT_ID_KEY][:] = get_embodiment("z1").id
    with pytest.raises(ValueError, match=r"'z1'.*unknown.*--policy.path"):
        policy.predict_action_chunk(z1)


def test_dream_offsets_beyond_the_episodes_fail_clearly(two_embodiment_dataset):
    with pytest.raises(ValueError, match=r"longest episode.*30 frames.*--policy.dream_offsets"):
        build_policy(two_embodiment_dataset, dream_offsets=[10, 30])


def test_a_dataset_without_egox_features_fails_clearly(two_embodiment_dataset):
    from lerobot.policies.factory import make_policy_config
    from lerobot.utils.feature_utils import dataset_to_policy_features

    features = dataset_to_policy_features(dataset_meta(two_embodiment_dataset).features)
    config = make_policy_config("mxt", device="cpu")
    config.output_features = {layout.ACTION_KEY: features.pop(layout.ACTION_KEY)}
    config.input_features = {k: v for k, v in features.items() if k != layout.STATE_MASK_KEY}
    with pytest.raises(ValueError, match=r"needs an EgoX dataset.*observation.state_mask.*egox-convert"):
        MXTPlusPolicy(config)

    config.input_features = features
    stats = dataset_meta(two_embodiment_dataset).stats
    plain_stats = {key: value for key, value in stats.items() if "@" not in key}
    config.embodiments = ["xarm7"]
    with pytest.raises(ValueError, match=r"no per-embodiment entries.*egox-convert"):
        MXTPlusPolicy(config, dataset_stats=plain_stats)


def test_finetune_from_pretrained_keeps_known_weights_and_takes_new_stats(
    two_embodiment_dataset, z1_xarm7_dataset, tmp_path
):
    pretrained = build_policy(two_embodiment_dataset)
    pretrained.save_pretrained(tmp_path / "pretrained")
    target_stats = dataset_meta(z1_xarm7_dataset, "local/z1_xarm7").stats

    tuned = MXTPlusPolicy.from_pretrained(tmp_path / "pretrained", dataset_stats=target_stats)
    assert tuned.config.embodiments == ["g1", "xarm7", "z1"]
    reference = pretrained.state_dict()
    for key, value in tuned.state_dict().items():
        if key.startswith(("embodiment_modules.z1.", "teachers.z1.")) or ".normalizer." in key:
            continue
        assert torch.equal(value, reference[key]), key
    for name in ("z1", "xarm7"):
        expected = valid_stats(target_stats, layout.STATE_KEY, name)
        torch.testing.assert_close(
            tuned.embodiment_modules[name].normalizer.state_mean, torch.as_tensor(expected["mean"])
        )
    assert not torch.allclose(
        tuned.embodiment_modules["xarm7"].normalizer.state_mean,
        pretrained.embodiment_modules["xarm7"].normalizer.state_mean,
    ), "the two datasets' xarm7 statistics should differ for this test to mean anything"
    torch.testing.assert_close(
        tuned.embodiment_modules["g1"].normalizer.state_mean, pretrained.embodiment_modules["g1"].normalizer.state_mean
    )
    # Without statistics (inference), the checkpoint's own statistics are used.
    plain = MXTPlusPolicy.from_pretrained(tmp_path / "pretrained")
    for key, value in plain.state_dict().items():
        assert torch.equal(value, reference[key]), key


def test_temporal_ensembling_starts_from_the_first_chunk(two_embodiment_dataset):
    policy = build_policy(two_embodiment_dataset, n_action_steps=1, temporal_ensemble_coeff=0.01).eval()
    batch = _mixed_batch(policy, two_embodiment_dataset)
    chunk = policy.predict_action_chunk(batch)
    policy.reset()
    torch.testing.assert_close(policy.select_action(batch), chunk[:, 0], atol=ATOL, rtol=0)
    # The next step averages the first chunk's step 1 with the new chunk's step 0 (both from the same input).
    w = torch.exp(-0.01 * torch.arange(2.0))
    expected = (chunk[:, 1] * w[0] + chunk[:, 0] * w[1]) / w.sum()
    torch.testing.assert_close(policy.select_action(batch), expected, atol=ATOL, rtol=0)


@pytest.mark.parametrize("dream_target", ["latent", "state"])
def test_embodiments_without_joints_train_in_one_batch(human_z1_dataset, dream_target):
    repo_id = "local/human_z1"
    policy = build_policy(human_z1_dataset, repo_id=repo_id, dream_target=dream_target).train()
    human, z1 = policy.embodiment_modules["human"], policy.embodiment_modules["z1"]
    assert human.dream_sources == ["image"] and z1.dream_sources == ["image", "robot_joints"]
    assert set(human.action_experts) == {
        "body_pose",
        "left_ee_pose",
        "right_ee_pose",
        "left_ee_keypoints",
        "right_ee_keypoints",
    }
    assert set(z1.action_experts) == {"right_ee_pose"}
    # In raw-state mode the human has no joint state to dream about, so it has no dreaming expert.
    assert (human.dream_expert is None) == (dream_target == "state")
    batch = next(b for b in training_batches(policy, human_z1_dataset, 12, repo_id) if _ids(b).unique().numel() == 2)
    loss, info = policy.forward(batch)
    loss.backward()
    assert np.isfinite(info["action_loss"]) and info["dream_loss"] > 0
    assert z1.dream_expert[0].weight.grad is not None


def test_paper_preset_builds_and_trains_a_step(two_embodiment_dataset):
    policy = build_policy(two_embodiment_dataset, preset="paper").train()
    assert policy.config.image_backbone == "resnet18" and policy.config.dim_model == 192
    batch = _mixed_batch(policy, two_embodiment_dataset, size=4)
    loss, info = policy.forward(batch)
    loss.backward()
    assert torch.isfinite(loss) and info["dream_loss"] > 0


def test_a_merged_dataset_gives_each_embodiment_its_own_statistics(tmp_path):
    from lerobot_egox.merging import merge_datasets
    from lerobot_egox.synthetic import write_synthetic_dataset

    parts = {
        name: write_synthetic_dataset(tmp_path / name, embodiments=(name,), episodes=1, frames=16, seed=seed)
        for name, seed in (("xarm7", 4), ("g1", 5))
    }
    merged = merge_datasets(list(parts.values()), tmp_path / "merged", repo_id="local/merged")
    policy = build_policy(merged, repo_id="local/merged", dream_offsets=[4, 8]).train()
    assert policy.config.embodiments == ["g1", "xarm7"]
    for name, root in parts.items():
        own = valid_stats(dataset_meta(root, f"local/{name}").stats, layout.STATE_KEY, name)
        torch.testing.assert_close(
            policy.embodiment_modules[name].normalizer.state_mean, torch.as_tensor(own["mean"]), atol=1e-5, rtol=1e-5
        )
    batch = next(b for b in training_batches(policy, merged, 12, "local/merged") if _ids(b).unique().numel() == 2)
    loss, info = policy.forward(batch)
    assert torch.isfinite(loss) and info["dream_loss"] > 0


def test_loss_weights_per_action_slot_and_per_embodiment_dreaming(two_embodiment_dataset):
    policy = build_policy(two_embodiment_dataset).train()
    batch = _mixed_batch(policy, two_embodiment_dataset)
    loss, info = policy.forward(batch)
    assert loss.item() == pytest.approx(info["action_loss"] + 0.5 * info["dream_loss"], rel=1e-5)
    policy.config.dream_loss_weights = {"g1": 0.0, "xarm7": 0.0}
    loss, info = policy.forward(batch)
    assert loss.item() == pytest.approx(info["action_loss"], rel=1e-6) and info["dream_loss"] > 0
    policy.config.action_loss_weights = {"right_ee_pose": 0.0, "xarm7.right_ee_keypoints": 0.0}
    weighted = policy.forward(batch)[1]["action_loss"]
    policy.config.action_loss_weights = {"right_ee_pose": 0.0, "right_ee_keypoints": 0.0}
    assert policy.forward(batch)[1]["action_loss"] < weighted  # g1's right keypoints now weigh 0 too

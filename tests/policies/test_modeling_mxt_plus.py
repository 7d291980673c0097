"""Behaviour of the MXT+ / MXT model: masking, batch independence, mixed embodiments, EMA teachers, dreaming."""

from __future__ import annotations

import copy
import itertools
import json
import logging
import shutil
import threading
import time

import numpy as np
import pytest
import torch
from lerobot.configs import PreTrainedConfig
from mxt_testing import build_policy, dataset_meta, training_batches

from lerobot_egox import layout
from lerobot_egox.embodiments import get_embodiment
from lerobot_egox.policies.configuration_mxt_plus import DREAM_IMAGE_SOURCE, DREAM_STATE_SOURCES
from lerobot_egox.policies.modeling_mxt_plus import ACTION_PAD_KEY, COMPILED_METHODS, MXTPlusPolicy, MXTPolicy
from lerobot_egox.statistics import valid_stats

ATOL = 1e-5
RESULT_TIMEOUT_S = 30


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


def _dream_loss(policy, name: str, hidden: torch.Tensor, batch: dict, rows):
    """The dreaming loss of one embodiment's ``rows`` of ``batch`` at ``hidden``, drawn and computed as a training
    step does it."""
    plan = policy._dream_plan(name, batch, rows)
    target = policy._start_dream_targets(batch, [(name, rows)], {name: plan}).result()[name]
    return policy._dream_loss(name, hidden, plan, target)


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
    # Both calls start from the same state: the dreaming centre (moved by each training call) and the random shifts.
    centers = copy.deepcopy(policy.dream_centers.state_dict())
    torch.manual_seed(1)
    losses, _ = policy.forward(batch, reduction="none")
    perturbed = {k: v.clone() for k, v in batch.items() if isinstance(v, torch.Tensor)}
    for key in (layout.STATE_KEY, layout.ACTION_KEY):
        perturbed[key][1:] += torch.randn_like(perturbed[key][1:])
    policy.dream_centers.load_state_dict(centers)
    torch.manual_seed(1)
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


def test_inference_from_training_mode_runs_in_eval_mode(policy, batch):
    """A policy left in training mode (dropout, random shift) predicts, acts and dreams as in eval mode, and is in
    eval mode afterwards, every submodule with it."""
    expected = policy.eval().predict_action_chunk(batch)
    one_embodiment = _rows(batch, (_ids(batch) == _ids(batch)[0]).nonzero().squeeze(1))
    for infer, inputs in (
        (policy.predict_action_chunk, batch),
        (policy.select_action, batch),
        (policy.dream, one_embodiment),
    ):
        policy.train()
        infer(inputs)
        assert not any(module.training for module in policy.modules()), infer.__name__
    policy.reset()
    policy.train()
    torch.testing.assert_close(policy.predict_action_chunk(batch), expected, atol=ATOL, rtol=0)


def test_each_embodiments_normaliser_holds_its_valid_only_action_statistics(policy, batch, two_embodiment_dataset):
    """The action mean and std each embodiment un-normalises with are its own valid-only statistics."""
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


@pytest.mark.parametrize(("dream_offset_sampling", "autocast"), [("all", False), ("one", False), ("all", True)])
def test_the_teacher_thread_gives_the_inline_training_step(two_embodiment_dataset, dream_offset_sampling, autocast):
    """On a CPU the teachers encode the future frames on the teacher thread, and the step (loss, logged values,
    gradients, dreaming centres) is the one computed inline, random shift and sampled offsets included, under bf16
    autocast too."""
    threaded = build_policy(two_embodiment_dataset, dream_offset_sampling=dream_offset_sampling).train()
    inline = build_policy(
        two_embodiment_dataset, dream_offset_sampling=dream_offset_sampling, dream_teacher_thread=False
    ).train()
    inline.load_state_dict(threaded.state_dict())
    batch = _mixed_batch(threaded, two_embodiment_dataset)
    steps = {}
    for name, policy in (("threaded", threaded), ("inline", inline)):
        threads = []

        def note_thread(*_, seen=threads) -> None:
            seen.append(threading.current_thread().name)

        hooks = [t["image_encoder"].register_forward_pre_hook(note_thread) for t in policy.teachers.values()]
        torch.manual_seed(1)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
            loss, info = policy.forward(batch)
        loss.backward()
        for hook in hooks:
            hook.remove()
        grads = {key: p.grad for key, p in policy.named_parameters() if p.grad is not None}
        centres = {key: centre.mean.clone() for key, centre in policy.dream_centers.items()}
        steps[name] = (loss, info, grads, centres, threads)
    assert len(steps["threaded"][4]) == 2 and all(t.startswith("egox-teacher") for t in steps["threaded"][4])
    assert steps["inline"][4] == [threading.current_thread().name] * 2
    for threaded_part, inline_part in zip(steps["threaded"][:4], steps["inline"][:4], strict=True):
        torch.testing.assert_close(threaded_part, inline_part, atol=0, rtol=0)


def test_a_failed_training_step_waits_for_its_teachers(two_embodiment_dataset, monkeypatch):
    """A forward that fails after handing the teachers their job returns only when the job is done, so that no
    dreaming centre moves after the caller has seen the error."""
    policy = build_policy(two_embodiment_dataset).train()
    batch = _mixed_batch(policy, two_embodiment_dataset)
    finished_jobs = []
    failed = threading.Event()

    def slow_teacher(*_) -> None:  # finishes only after the training thread has failed
        failed.wait(RESULT_TIMEOUT_S)
        time.sleep(0.3)
        finished_jobs.append(threading.current_thread().name)

    for teacher in policy.teachers.values():
        teacher["embodiment_tokenizer"].register_forward_hook(slow_teacher)

    def fail(_batch):
        failed.set()
        raise ValueError("not this dataset's batch")

    monkeypatch.setattr(policy, "_target_valid", fail)
    with pytest.raises(ValueError, match="not this dataset's batch"):
        policy.forward(batch)
    assert len(finished_jobs) == 2 and all(name.startswith("egox-teacher") for name in finished_jobs)


def test_optimizer_groups_take_the_trainable_parameters_with_fused_kernels(two_embodiment_dataset):
    """The policy's preset optimizer (LeRobot's AdamW config) runs torch's fused CPU kernel on every trainable
    parameter and none of the EMA teachers', and steps like the per-tensor AdamW."""
    policy = build_policy(two_embodiment_dataset).train()
    (group,) = policy.get_optim_params()
    assert group["fused"] is True
    teacher_ids = {id(p) for p in policy.teachers.parameters()}
    trainable = [p for p in policy.parameters() if id(p) not in teacher_ids]
    assert {id(p) for p in group["params"]} == {id(p) for p in trainable}
    optimizer = policy.config.get_optimizer_preset().build(policy.get_optim_params())
    reference_params = [p.detach().clone().requires_grad_(True) for p in group["params"]]
    preset = policy.config.get_optimizer_preset()
    reference = torch.optim.AdamW(
        reference_params, lr=preset.lr, betas=preset.betas, eps=preset.eps, weight_decay=preset.weight_decay
    )
    assert not reference.param_groups[0]["fused"]
    loss, _ = policy.forward(_mixed_batch(policy, two_embodiment_dataset))
    loss.backward()
    for ref, param in zip(reference_params, group["params"], strict=True):
        ref.grad = None if param.grad is None else param.grad.clone()
    optimizer.step()
    reference.step()
    for ref, param in zip(reference_params, group["params"], strict=True):
        torch.testing.assert_close(param.detach(), ref.detach(), atol=1e-6, rtol=1e-5)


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
        history.append((info["action_loss"], info["dream_loss"], info["dream_vs_constant"], info["dream_target_cos"]))
    history = np.array(history)
    first, last = history[:5].mean(0), history[-5:].mean(0)
    assert last[0] < 0.75 * first[0], f"action loss {first[0]:.3f} -> {last[0]:.3f}"
    assert last[1] < 0.7 * first[1], f"dream loss {first[1]:.3f} -> {last[1]:.3f}"
    # The dreams beat the best constant prediction of the targets, and the targets of different frames differ.
    assert last[2] < 0.9, f"dream loss / constant predictor's: {first[2]:.3f} -> {last[2]:.3f}"
    assert history[:, 3].max() < 0.9, f"targets' mean pairwise cosine up to {history[:, 3].max():.3f}"


def test_dreaming_targets_are_centred_by_the_running_teacher_mean(two_embodiment_dataset):
    """The targets are the teacher's latents minus a running centre that training steps move toward their mean;
    their norms are not all alike (the latent is not layer-normed)."""
    policy = build_policy(two_embodiment_dataset).train()
    batch = _mixed_batch(policy, two_embodiment_dataset)
    rows = (_ids(batch) == 3).nonzero().squeeze(1)
    center = policy.dream_centers["xarm7"]
    assert not bool(center.initialised)
    raw = policy._dream_targets("xarm7", batch, rows)  # centre 0 before the first step: raw latents
    valid = ~policy._dream_pad(batch, rows)
    torch.testing.assert_close(center.mean, raw[valid].mean(0), atol=ATOL, rtol=0)
    norms = raw[valid].norm(dim=-1)
    assert norms.std() > 1e-3 * norms.mean()
    second = policy._dream_targets("xarm7", batch, rows)
    torch.testing.assert_close(second, raw - raw[valid].mean(0), atol=ATOL, rtol=0)
    torch.testing.assert_close(center.mean, raw[valid].mean(0), atol=ATOL, rtol=0)  # same batch: same mean
    # Another batch moves the centre by the momentum toward its latents' mean ...
    other = {**batch, layout.STATE_KEY: batch[layout.STATE_KEY] + 1.0}
    previous = center.mean.clone()
    other_raw = policy._dream_targets("xarm7", other, rows) + previous
    momentum = policy.config.dream_center_momentum
    expected = momentum * previous + (1.0 - momentum) * other_raw[valid].mean(0)
    assert not torch.allclose(other_raw[valid].mean(0), previous, atol=1e-3)
    torch.testing.assert_close(center.mean, expected, atol=ATOL, rtol=0)
    # ... and evaluation does not move it.
    policy.eval()
    policy._dream_targets("xarm7", other, rows)
    torch.testing.assert_close(center.mean, expected, atol=ATOL, rtol=0)


def test_one_sampled_dream_offset_is_drawn_uniformly_among_the_valid_ones(two_embodiment_dataset):
    policy = build_policy(two_embodiment_dataset, dream_offset_sampling="one").train()
    valid = torch.tensor([[True, True]] * 4000 + [[False, True]] * 10 + [[True, False]] * 10 + [[False, False]] * 10)
    torch.manual_seed(0)
    chosen = policy._chosen_offsets(valid)
    assert abs(chosen[:4000].float().mean().item() - 0.5) < 0.03  # both offsets alike
    assert (chosen[4000:4010] == 1).all() and (chosen[4010:4020] == 0).all()  # never a padded one
    assert chosen.shape == (valid.shape[0],)
    assert policy.eval()._chosen_offsets(valid) is None  # evaluation and validation losses use every offset
    assert build_policy(two_embodiment_dataset).train()._chosen_offsets(valid) is None  # the default: all


def test_one_sampled_dream_offset_is_the_loss_of_that_offset_at_a_kth_of_the_teacher_images(two_embodiment_dataset):
    """With one valid offset per row, the sampled loss is the every-offset loss, row by row, and the teacher
    encodes one future image per row instead of K."""
    every = build_policy(two_embodiment_dataset, image_augmentation="none").train()
    one = build_policy(two_embodiment_dataset, image_augmentation="none", dream_offset_sampling="one").train()
    one.load_state_dict(every.state_dict())
    batch = _mixed_batch(every, two_embodiment_dataset)
    rows = (_ids(batch) == 3).nonzero().squeeze(1)
    n = rows.shape[0]
    assert n >= 2
    only = torch.arange(n) % 2  # the only valid offset of each row: 0, 1, 0, 1, ...
    for key in (f"{layout.STATE_KEY}_is_pad", f"{layout.IMAGE_KEY}_is_pad"):
        pad = batch[key].clone()
        pad[rows, 1:] = torch.nn.functional.one_hot(1 - only, 2).bool()
        batch[key] = pad
    hidden = torch.randn(n, every.config.n_output_tokens, every.config.dim_model)
    seen = []
    hook = one.teachers["xarm7"]["image_encoder"].register_forward_pre_hook(lambda _, args: seen.append(args[0]))
    sampled = _dream_loss(one, "xarm7", hidden, batch, rows)
    hook.remove()
    reference = _dream_loss(every, "xarm7", hidden, batch, rows)
    assert seen[0].shape[0] == n  # not n * K
    torch.testing.assert_close(seen[0], batch[layout.IMAGE_KEY][rows, 1 + only], atol=0, rtol=0)
    assert sampled.ok.all() and reference.ok.all()
    torch.testing.assert_close(sampled.per_sample, reference.per_sample, atol=ATOL, rtol=0)


def test_state_dreaming_draws_only_offsets_with_a_valid_dreamed_dimension(two_embodiment_dataset):
    policy = build_policy(two_embodiment_dataset, dream_target="state", dream_offset_sampling="one").train()
    batch = _mixed_batch(policy, two_embodiment_dataset)
    rows = (_ids(batch) == 3).nonzero().squeeze(1)
    for key in (f"{layout.STATE_KEY}_is_pad", f"{layout.IMAGE_KEY}_is_pad"):
        batch[key] = torch.zeros_like(batch[key])
    mask = batch[layout.STATE_MASK_KEY].clone()
    for slot in ("robot_joints", "ee_joints"):
        mask[rows, 1, layout.STATE.offsets[slot]] = 0.0  # nothing to dream at the first offset
    batch[layout.STATE_MASK_KEY] = mask
    hidden = torch.randn(rows.shape[0], policy.config.n_output_tokens, policy.config.dim_model)
    for _ in range(8):
        assert _dream_loss(policy, "xarm7", hidden, batch, rows).ok.all()
        plan = policy._dream_plan("xarm7", batch, rows)
        assert (plan.chosen == 1).all(), "drew the offset with nothing to dream"
        assert plan.valid.all() and (plan.dims.sum(-1) > 0).all()


@pytest.mark.slow  # compiling takes minutes on 2 cores
def test_compiled_policy_predicts_and_trains_as_the_eager_one(two_embodiment_dataset):
    eager = build_policy(two_embodiment_dataset, image_augmentation="none")
    compiled = build_policy(two_embodiment_dataset, image_augmentation="none", compile_model=True)
    compiled.load_state_dict(eager.state_dict())
    assert all(hasattr(getattr(compiled, m), "_torchdynamo_orig_callable") for m in COMPILED_METHODS)
    assert torch._dynamo.config.recompile_limit >= 2 * 4 * len(compiled.config.embodiments)  # no silent eager
    batch = _mixed_batch(eager, two_embodiment_dataset)
    torch.testing.assert_close(
        compiled.eval().predict_action_chunk(batch), eager.eval().predict_action_chunk(batch), atol=ATOL, rtol=0
    )
    losses = [policy.train().forward(batch)[0] for policy in (compiled, eager)]
    torch.testing.assert_close(losses[0], losses[1], atol=ATOL, rtol=0)
    losses[0].backward()
    assert compiled.embodiment_modules["xarm7"].image_encoder.proj.weight.grad is not None
    # A deep copy runs its own modules, not the original's.
    copied = copy.deepcopy(compiled).eval()
    with torch.no_grad():
        copied.embodiment_modules["xarm7"].image_encoder.proj.weight.mul_(2.0)
    assert not torch.allclose(copied.predict_action_chunk(batch), compiled.eval().predict_action_chunk(batch))


def test_random_shift_crops_each_image_at_its_own_integer_offset():
    from lerobot_egox.policies.modeling_mxt_plus import random_shift

    pixels, size = 4, 12
    images = torch.arange(64 * 3 * size * size, dtype=torch.float32).view(64, 3, size, size)
    torch.manual_seed(0)
    shifted = random_shift(images, pixels)
    padded = torch.nn.functional.pad(images, (pixels,) * 4, mode="replicate")
    offsets = set()
    for i in range(images.shape[0]):
        matches = [
            (dy, dx)
            for dy in range(2 * pixels + 1)
            for dx in range(2 * pixels + 1)
            if torch.equal(shifted[i], padded[i, :, dy : dy + size, dx : dx + size])
        ]
        assert len(matches) == 1
        offsets.add(matches[0])
    assert len(offsets) > 20, "offsets are drawn per sample"
    assert torch.equal(random_shift(images, 0), images)
    # channel-first and contiguous, as the images came: a channels-last result would send the first convolution
    # and its GroupNorm down their slow CPU paths
    assert shifted.is_contiguous()


def test_images_are_shifted_in_training_only(two_embodiment_dataset):
    shifted = build_policy(two_embodiment_dataset)
    plain = build_policy(two_embodiment_dataset, image_augmentation="none")
    plain.load_state_dict(shifted.state_dict())
    batch = _mixed_batch(shifted, two_embodiment_dataset)
    seen = []
    for policy in (shifted, plain):
        hook = policy.embodiment_modules["xarm7"].image_encoder.register_forward_pre_hook(
            lambda _, args: seen.append(args[0])
        )
        policy.train().forward(batch)
        hook.remove()
    rows = _ids(batch) == 3
    current = batch[layout.IMAGE_KEY][rows, 0]
    assert not torch.equal(seen[0], current) and torch.equal(seen[1], current)
    torch.testing.assert_close(shifted.predict_action_chunk(batch), plain.predict_action_chunk(batch), atol=0, rtol=0)


@pytest.mark.parametrize(("preset", "grid"), [("small", (6, 6)), ("medium", (12, 12)), ("paper", (6, 6))])
def test_presets_give_a_fine_enough_image_grid_at_96x96(preset, grid):
    from lerobot_egox.policies.configuration_mxt_plus import PRESETS
    from lerobot_egox.policies.modeling_mxt_plus import ImageEncoder

    encoder = ImageEncoder(PRESETS[preset]["image_backbone"], int(PRESETS[preset]["dim_model"]))
    assert tuple(encoder(torch.zeros(1, 3, 96, 96)).shape[-2:]) == grid
    assert PRESETS[preset]["n_image_tokens"] < grid[0] * grid[1]


def test_dream_loss_is_masked_past_the_episode_end(two_embodiment_dataset):
    # Evaluation mode: losses without random shifts and without moving the dreaming centre between calls.
    policy = build_policy(two_embodiment_dataset).eval()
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


def test_the_dreaming_centre_moves_with_the_unpadded_offsets_only(two_embodiment_dataset):
    """A training step's teacher latents of frames past the episode end do not move the running centre; those of the
    frames inside it do."""
    policy = build_policy(two_embodiment_dataset)
    batch = _mixed_batch(policy, two_embodiment_dataset)
    padded = {k: v.clone() for k, v in batch.items() if isinstance(v, torch.Tensor)}
    for key in (f"{layout.STATE_KEY}_is_pad", f"{layout.IMAGE_KEY}_is_pad"):
        padded[key][:, 2] = True  # the last offset lies past the episode end for every sample

    def centres_after_a_step(inputs: dict, offset: int | None = None) -> dict:
        if offset is not None:  # another future frame at that offset
            inputs = {k: v.clone() for k, v in inputs.items()}
            inputs[layout.STATE_KEY][:, offset] += 10.0 * torch.randn_like(inputs[layout.STATE_KEY][:, offset])
            inputs[layout.IMAGE_KEY][:, offset] = torch.rand_like(inputs[layout.IMAGE_KEY][:, offset])
        fresh = build_policy(two_embodiment_dataset).train()  # the same initial weights each time
        fresh.forward(inputs)
        return {name: center.mean for name, center in fresh.dream_centers.items()}

    reference = centres_after_a_step(padded)
    assert set(reference) == {"xarm7", "g1"}
    for name, mean in centres_after_a_step(padded, offset=2).items():
        torch.testing.assert_close(mean, reference[name], atol=ATOL, rtol=0)
    for name, mean in centres_after_a_step(padded, offset=1).items():
        assert not torch.allclose(mean, reference[name], atol=1e-4), name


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
    assert not missing and all(
        k.startswith(("teachers.", "dream_centers.")) or ".dream_expert." in k for k in unexpected
    )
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
    with pytest.raises(ValueError, match=r"no per-embodiment entries.*egox-validate --root DIR --repair"):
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
        if key.startswith(("embodiment_modules.z1.", "teachers.z1.", "dream_centers.z1.")) or ".normalizer." in key:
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


@pytest.mark.parametrize(
    ("saved", "finetuned"),
    [
        ({"dreaming": False}, {"dreaming": True}),
        ({"dream_sources": [DREAM_IMAGE_SOURCE]}, {"dream_sources": [DREAM_IMAGE_SOURCE, *DREAM_STATE_SOURCES]}),
    ],
)
def test_finetuning_into_dreaming_starts_each_missing_teacher_weight_as_its_loaded_student(
    two_embodiment_dataset, tmp_path, saved, finetuned
):
    """A checkpoint without teachers (dreaming=false), or whose teachers lack the joint encoders (image-only
    dreaming), finetuned with them: each missing teacher weight copies the student's loaded from the checkpoint,
    not the random weights the policy was constructed with."""
    build_policy(two_embodiment_dataset, **saved).save_pretrained(tmp_path / "saved")
    config = PreTrainedConfig.from_pretrained(tmp_path / "saved")
    for field, value in finetuned.items():
        setattr(config, field, value)
    torch.manual_seed(1)  # construction weights unlike the saved ones
    tuned = MXTPlusPolicy.from_pretrained(tmp_path / "saved", config=config)
    assert set(tuned.teachers) == {"g1", "xarm7"}
    for name, teacher in tuned.teachers.items():
        assert "slot_encoders" in teacher
        student = tuned.embodiment_modules[name].teacher_modules().state_dict()
        for key, value in teacher.state_dict().items():
            assert torch.equal(value, student[key]), f"{name}: {key}"
    # A checkpoint with teachers keeps its own (they differ from the students after a step and an EMA update).
    latent = build_policy(two_embodiment_dataset).train()
    loss, _ = latent.forward(_mixed_batch(latent, two_embodiment_dataset))
    loss.backward()
    torch.optim.SGD(latent.get_optim_params(), lr=0.1).step()
    latent.update()
    latent.save_pretrained(tmp_path / "latent")
    loaded = MXTPlusPolicy.from_pretrained(tmp_path / "latent")
    for key, value in loaded.teachers.state_dict().items():
        assert torch.equal(value, latent.teachers.state_dict()[key]), key
    assert not torch.equal(
        loaded.teachers["xarm7"]["embodiment_tokenizer"].out[1].weight,
        loaded.embodiment_modules["xarm7"].embodiment_tokenizer.out[1].weight,
    )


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


def _sample_weights(policy, batch) -> torch.Tensor:
    names = [{1: "g1", 3: "xarm7"}[int(i)] for i in _ids(batch)]
    extra = policy.config.embodiment_loss_weights
    return torch.tensor([policy.mixture_weights[name] * extra.get(name, 1.0) for name in names])


def test_loss_is_the_mixture_weighted_mean_of_per_sample_losses(two_embodiment_dataset):
    # Evaluation mode: the same losses at every call (no random shift, no move of the dreaming centre).
    policy = build_policy(
        two_embodiment_dataset, dream_loss_weights={"g1": 0.0, "xarm7": 0.0}, embodiment_loss_weights={"g1": 3.0}
    ).eval()
    batch = _mixed_batch(policy, two_embodiment_dataset)
    per_sample, info = policy.forward(batch, reduction="none")
    weights = _sample_weights(policy, batch)
    assert not torch.allclose(weights, weights[:1].expand_as(weights)), "the mixture weights must differ here"
    loss, _ = policy.forward(batch)
    # reduction="none" gives each sample's loss times its embodiment weight (what --sample_weighting then scales)
    assert loss.item() == pytest.approx((per_sample.sum() / weights.sum()).item(), rel=1e-5)
    # Without dreaming in the loss, the loss is the logged action loss.
    assert loss.item() == pytest.approx(info["action_loss"], rel=1e-5) and info["dream_loss"] > 0
    policy.config.dream_loss_weights = {}
    with_dreams = policy.forward(batch, reduction="none")[0]
    assert torch.all(with_dreams >= per_sample) and not torch.allclose(with_dreams, per_sample)


def test_a_samples_action_loss_is_the_mean_over_its_slots(two_embodiment_dataset):
    """Scaling every slot's weight leaves the loss unchanged (its scale does not grow with the number of slots);
    zeroing one slot's weight gives the mean over the other slots."""
    policy = build_policy(two_embodiment_dataset, dream_loss_weights={"g1": 0.0, "xarm7": 0.0}).eval()
    batch = _mixed_batch(policy, two_embodiment_dataset)
    reference = policy.forward(batch, reduction="none")[0]
    slots = set(get_embodiment("g1").slot_sizes(layout.ACTION_KEY)) | set(
        get_embodiment("xarm7").slot_sizes(layout.ACTION_KEY)
    )
    policy.config.action_loss_weights = dict.fromkeys(slots, 3.0)
    torch.testing.assert_close(policy.forward(batch, reduction="none")[0], reference, atol=ATOL, rtol=1e-5)
    # One sample, one slot weighed out: the loss is the mean of the remaining slots' losses.
    xarm = int((_ids(batch) == 3).nonzero()[0])
    hidden, _ = policy._encode_batch(batch)
    valid = policy._target_valid(batch)
    rows = (_ids(batch) == 3).nonzero().squeeze(1)
    per_slot = policy._action_losses("xarm7", hidden[rows], batch, rows, valid)
    row = int((rows == xarm).nonzero())
    policy.config.action_loss_weights = {"xarm7.right_ee_keypoints": 0.0}
    expected = per_slot["right_ee_pose"][0][row]
    assert policy.forward(batch, reduction="none")[0][xarm].item() == pytest.approx(expected.item(), rel=1e-5)
    policy.config.action_loss_weights = {}
    expected = (per_slot["right_ee_pose"][0][row] + per_slot["right_ee_keypoints"][0][row]) / 2
    assert reference[xarm].item() == pytest.approx(expected.item(), rel=1e-5)


def test_a_chunk_step_without_a_target_counts_zero_over_the_horizon(two_embodiment_dataset):
    """Eq. 17's 1/h: a sample whose last chunk steps are padding (near its episode's end) has the sum of its valid
    steps' errors (each the mean over the step's valid dims) over the whole horizon, not the mean of its valid steps,
    so that it weighs as many steps as it has."""
    policy = build_policy(two_embodiment_dataset).eval()
    batch = _mixed_batch(policy, two_embodiment_dataset)
    horizon = policy.config.chunk_size
    padded_from = horizon // 3
    batch[ACTION_PAD_KEY] = batch[ACTION_PAD_KEY].clone()
    batch[ACTION_PAD_KEY][:, padded_from:] = True
    hidden, _ = policy._encode_batch(batch)
    valid = policy._target_valid(batch)
    rows = (_ids(batch) == 3).nonzero().squeeze(1)
    per_slot = policy._action_losses("xarm7", hidden[rows], batch, rows, valid)
    norm = policy.embodiment_modules["xarm7"].normalizer
    weight = valid[rows].float()
    target = (batch[layout.ACTION_KEY][rows] - norm.action_mean) / norm.action_std * weight
    error = policy._action_errors("xarm7", hidden[rows], target) * weight
    sl = layout.ACTION.offsets["right_ee_pose"]
    step_error = error[..., sl].sum(2) / weight[..., sl].sum(2).clamp_min(1.0)
    assert (weight[:, padded_from:, sl] == 0).all() and (weight[:, :padded_from, sl].sum(2) > 0).any()
    loss, has_target = per_slot["right_ee_pose"]
    torch.testing.assert_close(loss, step_error[:, :padded_from].sum(1) / horizon)
    assert not torch.allclose(loss, step_error[:, :padded_from].mean(1))  # the mean of the valid steps differs
    assert has_target.all()


def test_mixture_weights_make_embodiments_weigh_alike():
    from lerobot_egox.policies.modeling_mxt_plus import mixture_weights

    frames = {"xarm7": 100, "human": 900}
    balanced = mixture_weights(frames, 1.0)
    totals = {name: balanced[name] * count for name, count in frames.items()}
    assert totals["xarm7"] == pytest.approx(totals["human"])
    assert sum(totals.values()) == pytest.approx(sum(frames.values()))  # weights average 1 over frames
    assert mixture_weights(frames, 0.0) == {"xarm7": 1.0, "human": 1.0}
    half = mixture_weights(frames, 0.5)
    assert balanced["xarm7"] > half["xarm7"] > 1.0 > half["human"] > balanced["human"]


def test_policy_takes_its_mixture_weights_from_the_dataset_frame_counts(two_embodiment_dataset):
    from lerobot_egox.statistics import frame_count

    policy = build_policy(two_embodiment_dataset)
    stats = dataset_meta(two_embodiment_dataset).stats
    for name in ("g1", "xarm7"):
        assert policy.mixture_weights[name] * frame_count(stats, name) == pytest.approx(
            sum(frame_count(stats, n) for n in ("g1", "xarm7")) / 2
        )
    assert build_policy(two_embodiment_dataset, mixture_balance=0.0).mixture_weights == {"g1": 1.0, "xarm7": 1.0}


def test_loss_weights_per_embodiment(two_embodiment_dataset):
    policy = build_policy(two_embodiment_dataset, embodiment_loss_weights={"g1": 0.0}).eval()
    batch = _mixed_batch(policy, two_embodiment_dataset)
    xarm = (_ids(batch) == 3).nonzero().squeeze(1)
    torch.testing.assert_close(policy.forward(batch)[0], policy.forward(_rows(batch, xarm))[0], atol=ATOL, rtol=1e-5)


def _masked_xarm_inputs(policy, batch):
    """xArm7 rows of a batch with two right-EE-pose dimensions and the whole ee_joints slot masked, as the policy
    sees them (normalised, masked), plus the kept dimension indices of the right EE pose."""
    rows = (_ids(batch) == 3).nonzero().squeeze(1)
    masked = {k: v.clone() for k, v in batch.items() if isinstance(v, torch.Tensor)}
    pose = _slot_dims("right_ee_pose", "xarm7")
    masked[layout.STATE_MASK_KEY][:, :, pose.start + 1] = 0.0
    masked[layout.STATE_MASK_KEY][:, :, pose.start + 4] = 0.0
    masked[layout.STATE_MASK_KEY][:, :, _slot_dims("ee_joints", "xarm7")] = 0.0
    keep = [i for i in range(pose.stop - pose.start) if i not in (1, 4)]
    return policy._normalised_inputs("xarm7", masked, rows), keep


def _slot_features(mods, slot: str, state: torch.Tensor) -> torch.Tensor:
    """The per-dimension features (n, size, d) of one state slot's values in ``state``, all taken as valid."""
    tokenizers = mods.slot_tokenizers
    values, _ = tokenizers.gather(state, torch.ones_like(state))
    position = tokenizers.slots.index(slot)
    return tokenizers.encoders(values)[:, position, : tokenizers.sizes[position]]


def test_masked_state_dimensions_act_as_if_physically_removed(policy, batch):
    """The state tokenizer's attention over a slot's dimensions equals the attention over only the valid ones: it
    goes red if the boolean key-padding mask is dropped or passed as a 0/1 float (which attention adds to the
    logits, the MXT bug), even though masked values are zeroed before encoding."""
    (images, state, mask), keep = _masked_xarm_inputs(policy, batch)
    mods = policy.embodiment_modules["xarm7"]
    group = policy._tokenize("xarm7", images, state, mask)
    tokens, present = group.tokens, group.present
    slot_index = [s.name for s in layout.STATE.slots].index("right_ee_pose")
    start = policy.config.n_image_tokens + slot_index * policy.n_tokens_per_slot
    got = tokens[:, start : start + policy.n_tokens_per_slot]
    tokenizers = mods.slot_tokenizers
    slot = tokenizers.index_of(["right_ee_pose"])
    features = _slot_features(mods, "right_ee_pose", state)[:, keep]
    removed = tokenizers.aggregators(features.unsqueeze(1), None, slot)[:, 0]
    torch.testing.assert_close(got, removed, atol=ATOL, rtol=0)
    assert present[:, start : start + policy.n_tokens_per_slot].all()


def test_absent_tokens_act_as_if_physically_removed_from_the_trunk(policy, batch):
    """The trunk output with absent tokens masked equals the trunk run on the present tokens only (each with its
    own position embedding): red if the encoder's or decoder's padding mask is dropped or made a float."""
    (images, state, mask), _ = _masked_xarm_inputs(policy, batch)
    group = policy._tokenize("xarm7", images, state, mask)
    tokens, present = group.tokens, group.present
    assert not present.all(), "the masked ee_joints slot and the slots xArm7 lacks must be absent"
    hidden = policy._trunk(group)
    trunk = policy.trunk
    for row in range(tokens.shape[0]):
        keep = present[row]
        memory = trunk.encoder((tokens[row] + trunk.token_pos)[keep].unsqueeze(0))
        removed = trunk.decoder(trunk.output_queries.unsqueeze(0), memory)
        torch.testing.assert_close(hidden[row : row + 1], removed, atol=ATOL, rtol=0)


def test_embodiment_latent_ignores_masked_joint_dimensions(policy, batch):
    """A_e reads a joint slot's features only at valid dimensions: garbage features at masked ones change
    nothing, at valid ones they do."""
    (images, state, _), _ = _masked_xarm_inputs(policy, batch)
    mods = policy.embodiment_modules["xarm7"]
    image_map = mods.image_encoder(images)
    joints = _slot_dims("robot_joints", "xarm7")
    values = state[:, joints]
    valid = torch.ones_like(values, dtype=torch.bool)
    valid[:, 2] = False
    feats = _slot_features(mods, "robot_joints", state)
    sources = {"image": (image_map, None), "robot_joints": (feats, valid)}
    sources["ee_joints"] = (
        _slot_features(mods, "ee_joints", state),
        torch.zeros_like(state[:, _slot_dims("ee_joints", "xarm7")], dtype=torch.bool),
    )
    reference = mods.embodiment_tokenizer(sources)
    garbage = feats.clone()
    garbage[:, 2] = 100.0 * torch.randn_like(garbage[:, 2])
    changed = dict(sources, robot_joints=(garbage, valid))
    torch.testing.assert_close(mods.embodiment_tokenizer(changed), reference, atol=ATOL, rtol=0)
    garbage[:, 3] += 1.0
    assert not torch.allclose(mods.embodiment_tokenizer(changed), reference, atol=1e-3)


def test_per_embodiment_statistics_dropped_by_stock_tools_are_derived_from_the_data(two_embodiment_dataset, tmp_path):
    """LeRobot's delete_episodes and split rewrite meta/stats.json without the per-embodiment entries; built on
    such a dataset, the policy computes them from its data files and normalises as with the originals."""
    root = tmp_path / "stripped"
    shutil.copytree(two_embodiment_dataset, root)
    stats_path = root / "meta" / "stats.json"
    stats = json.loads(stats_path.read_text())
    stats_path.write_text(json.dumps({key: value for key, value in stats.items() if "@" not in key}))
    stripped = build_policy(root)
    original = build_policy(two_embodiment_dataset)
    assert stripped.mixture_weights == pytest.approx(original.mixture_weights)
    # Finetuning a checkpoint on the stripped dataset (lerobot-train's --policy.path) derives them the same way.
    original.save_pretrained(tmp_path / "pretrained")
    meta = dataset_meta(root, "local/stripped")
    tuned = MXTPlusPolicy.from_pretrained(tmp_path / "pretrained", dataset_stats=meta.stats, dataset_meta=meta)
    for name in ("xarm7", "g1"):
        for buffer, value in original.embodiment_modules[name].normalizer.state_dict().items():
            torch.testing.assert_close(stripped.embodiment_modules[name].normalizer.state_dict()[buffer], value)
            torch.testing.assert_close(tuned.embodiment_modules[name].normalizer.state_dict()[buffer], value)


def test_actions_are_unnormalised_with_the_embodiment_statistics(two_embodiment_dataset):
    """With every action expert's last layer outputting a constant normalised chunk c, the policy returns
    c * std + mean of that embodiment on its valid dims and 0 elsewhere: red without the un-normalisation."""
    policy = build_policy(two_embodiment_dataset).eval()
    batch = _mixed_batch(policy, two_embodiment_dataset)
    generator = torch.Generator().manual_seed(5)
    constants = {}
    with torch.no_grad():
        for name, mods in policy.embodiment_modules.items():
            norm = mods.normalizer
            norm.action_mean.copy_(10.0 + 5.0 * torch.randn(layout.ACTION.size, generator=generator))
            norm.action_std.copy_(0.5 + torch.rand(layout.ACTION.size, generator=generator))
            constants[name] = torch.zeros(policy.config.chunk_size, layout.ACTION.size)
            for slot, expert in mods.action_experts.items():
                last = expert[-1]
                last.weight.zero_()
                last.bias.copy_(torch.randn(last.bias.shape, generator=generator))
                span = layout.ACTION.offsets[slot]
                size = mods.action_slots[slot]
                constants[name][:, span.start : span.start + size] = last.bias.view(policy.config.chunk_size, size)
    chunk = policy.predict_action_chunk(batch)
    for emb_id, name in ((1, "g1"), (3, "xarm7")):
        norm = policy.embodiment_modules[name].normalizer
        structural = torch.as_tensor(get_embodiment(name).action_mask)
        expected = (constants[name] * norm.action_std + norm.action_mean) * structural
        rows = _ids(batch) == emb_id
        torch.testing.assert_close(chunk[rows], expected.expand(int(rows.sum()), -1, -1), atol=1e-4, rtol=1e-5)


def test_states_are_normalised_with_the_embodiment_statistics(policy, batch):
    """Shifting each embodiment's valid state dims and its own state mean alike (a different shift per embodiment)
    leaves the output unchanged; shifting the state alone does not (red if the state were fed unnormalised, or
    normalised with another embodiment's statistics)."""
    reference = policy.predict_action_chunk(batch)
    shifted = {k: v.clone() for k, v in batch.items() if isinstance(v, torch.Tensor)}
    shifts = {"xarm7": 0.3 * torch.ones(layout.STATE.size), "g1": -0.7 * torch.ones(layout.STATE.size)}
    for emb_id, name in ((1, "g1"), (3, "xarm7")):
        rows = _ids(batch) == emb_id
        shifted[layout.STATE_KEY][rows] += shifts[name] * shifted[layout.STATE_MASK_KEY][rows]
    assert not torch.allclose(policy.predict_action_chunk(shifted), reference, atol=1e-3)
    means = {name: mods.normalizer.state_mean.clone() for name, mods in policy.embodiment_modules.items()}
    try:
        for name, mods in policy.embodiment_modules.items():
            mods.normalizer.state_mean.add_(shifts[name])
        torch.testing.assert_close(policy.predict_action_chunk(shifted), reference, atol=ATOL, rtol=0)
    finally:
        for name, mods in policy.embodiment_modules.items():
            mods.normalizer.state_mean.copy_(means[name])


def test_dream_gives_the_dreams_and_targets_the_dreaming_loss_compares(policy, batch, two_embodiment_dataset):
    """The dreaming loss of a training batch, rebuilt from ``dream`` on its frame 0 (the dreams) and on its frame at
    each offset (that frame's target), equals the loss ``forward`` reports."""
    one = _rows(batch, _ids(batch) == get_embodiment("xarm7").id)
    keys = (layout.IMAGE_KEY, layout.STATE_KEY, layout.STATE_MASK_KEY, layout.EMBODIMENT_ID_KEY)

    def frame(j: int) -> dict:
        return {key: one[key][:, j] for key in keys}

    dreams, _ = policy.dream(frame(0))
    offsets = policy.config.dream_offsets
    assert dreams.shape == (len(one[layout.STATE_KEY]), len(offsets), policy.config.dim_model)
    targets = torch.stack([policy.dream(frame(1 + j))[1] for j in range(len(offsets))], 1)
    valid = ~(one["observation.state_is_pad"][:, 1:] | one[f"{layout.IMAGE_KEY}_is_pad"][:, 1:])
    magnitude = torch.nn.functional.smooth_l1_loss(dreams.norm(dim=-1), targets.norm(dim=-1), reduction="none")
    cosine = torch.nn.functional.cosine_similarity(dreams, targets, dim=-1)
    per_offset = 1 - cosine + policy.config.dream_beta * magnitude
    count = valid.sum(1)
    per_sample = (per_offset * valid).sum(1) / count.clamp_min(1)
    expected = per_sample[count > 0].mean().item()
    assert policy.forward(one)[1]["dream_loss"] == pytest.approx(expected, rel=1e-5)
    mxt = build_policy(two_embodiment_dataset, "mxt").eval()
    assert mxt.dream(frame(0)) is None, "MXT does not dream"


HUMAN_XARM7 = "local/human_xarm7"


def _human_rows_batch(policy, root) -> dict:
    batch = next(b for b in training_batches(policy, root, 12, HUMAN_XARM7) if _ids(b).unique().numel() == 2)
    return {k: v.clone() for k, v in batch.items() if isinstance(v, torch.Tensor)}


def test_the_humans_retargeted_hand_joints_are_read_by_the_robots_tokenizer(retargeted_human_xarm7_dataset, tmp_path):
    root = retargeted_human_xarm7_dataset
    policy = build_policy(root, repo_id=HUMAN_XARM7, human_hand_tokenizer="xarm7").eval()
    ignoring = build_policy(root, repo_id=HUMAN_XARM7).eval()
    batch = _human_rows_batch(policy, root)
    human = _ids(batch) == 0
    hand = _slot_dims("ee_joints", "xarm7")
    assert (batch[layout.STATE_MASK_KEY][human][..., hand] > 0).all(), "the fixture's human rows carry the hand"
    changed = {k: v.clone() for k, v in batch.items()}
    changed[layout.STATE_KEY][human, :, hand.start] += 1.0
    for reader, reads in ((policy, True), (ignoring, False)):
        before, after = reader.predict_action_chunk(batch), reader.predict_action_chunk(changed)
        assert torch.allclose(before[human], after[human], atol=ATOL) != reads
        torch.testing.assert_close(before[~human], after[~human], atol=ATOL, rtol=0)

    # It is xArm7's own tokenizer that reads them, so human data trains it.
    policy.train()
    human_only = _rows(batch, human.nonzero().squeeze(1))
    policy.forward(human_only)[0].backward()
    xarm7 = policy.embodiment_modules["xarm7"]
    scale_grad = xarm7.slot_tokenizers.encoders.scale.grad.abs().sum((1, 2))
    hand = xarm7.slot_tokenizers.slots.index("ee_joints")
    assert scale_grad[hand] > 0 and scale_grad.sum() == scale_grad[hand], "only xArm7's hand tokenizer is borrowed"
    assert xarm7.image_encoder.proj.weight.grad is None
    # One joint angle is one input whoever made it: the human's hand is normalised with xArm7's statistics.
    norms = {name: policy.embodiment_modules[name].normalizer for name in ("human", "xarm7")}
    span = layout.STATE.offsets["ee_joints"]
    torch.testing.assert_close(norms["human"].state_mean[span], norms["xarm7"].state_mean[span])
    torch.testing.assert_close(norms["human"].state_std[span], norms["xarm7"].state_std[span])
    assert not torch.allclose(
        ignoring.embodiment_modules["human"].normalizer.state_mean[span], norms["xarm7"].state_mean[span]
    )

    policy.eval().save_pretrained(tmp_path)
    loaded = MXTPlusPolicy.from_pretrained(tmp_path).eval()
    assert loaded.config.human_hand_tokenizer == "xarm7"
    torch.testing.assert_close(loaded.predict_action_chunk(changed), policy.predict_action_chunk(changed))


def test_a_policy_reading_human_hands_finetunes_on_robot_data(
    retargeted_human_xarm7_dataset, z1_xarm7_dataset, tmp_path
):
    """As lerobot-train --policy.path does: the finetuning data has no human episodes, and needs none."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import make_policy

    root = retargeted_human_xarm7_dataset
    build_policy(root, repo_id=HUMAN_XARM7, human_hand_tokenizer="xarm7").save_pretrained(tmp_path)
    config = PreTrainedConfig.from_pretrained(tmp_path)
    config.pretrained_path = tmp_path
    tuned = make_policy(config, ds_meta=dataset_meta(z1_xarm7_dataset, "local/z1_xarm7"))
    assert tuned.config.embodiments == ["human", "xarm7", "z1"]
    span = layout.STATE.offsets["ee_joints"]
    norms = {name: tuned.embodiment_modules[name].normalizer for name in ("human", "xarm7")}
    # The new xArm7 statistics are the human hand's too.
    torch.testing.assert_close(norms["human"].state_std[span], norms["xarm7"].state_std[span])
    expected = valid_stats(dataset_meta(z1_xarm7_dataset, "local/z1_xarm7").stats, layout.STATE_KEY, "xarm7")
    torch.testing.assert_close(norms["human"].state_std[span], torch.as_tensor(expected["std"])[span])


def test_human_hand_tokenizer_must_name_the_datas_retargeted_hand(retargeted_human_xarm7_dataset, human_z1_dataset):
    with pytest.raises(ValueError, match=r"retargeted to \['xarm7'\]"):
        build_policy(retargeted_human_xarm7_dataset, repo_id=HUMAN_XARM7, human_hand_tokenizer="g1", embodiments=["g1"])
    with pytest.raises(ValueError, match=r"no source in .* records retarget_hand"):
        build_policy(human_z1_dataset, repo_id="local/human_z1", human_hand_tokenizer="xarm7", embodiments=["xarm7"])
    with pytest.raises(ValueError, match="lack g1"):
        build_policy(retargeted_human_xarm7_dataset, repo_id=HUMAN_XARM7, human_hand_tokenizer="g1")


def test_human_hand_tokenizer_without_a_human_says_it_does_nothing(two_embodiment_dataset, caplog):
    with caplog.at_level(logging.WARNING):
        policy = build_policy(two_embodiment_dataset, human_hand_tokenizer="xarm7")
    assert "has no effect: the policy has no human embodiment" in caplog.text
    assert all(owner == name for name, slots in policy.state_tokenizer_owners.items() for owner in slots.values())

"""The flow-matching action expert: it fits a bimodal chunk distribution that the L1 expert averages, samples with a
fixed number of integration steps, and as the MXT+ option ``action_head=flow`` trains with the same masks."""

from __future__ import annotations

import pytest
import torch
from mxt_testing import build_policy, training_batches

from lerobot_egox import layout
from lerobot_egox.embodiments import embodiment_by_id
from lerobot_egox.policies.flow_head import FlowMatchingExpert
from lerobot_egox.policies.modeling_mxt_plus import _action_expert

CHUNK, SLOT = 4, 2
MODE = 1.5  # the two modes are the chunks +MODE and -MODE everywhere, as two ways around an obstacle
SPREAD = 0.05  # per-element noise around each mode


def _toy_config(action_head: str):
    """A tiny MXT+ config: the experts read a 16-wide condition (1 output token of width 16)."""
    from lerobot.policies.factory import make_policy_config  # after lerobot_egox, which picks the video decoder

    return make_policy_config(
        "mxt_plus",
        device="cpu",
        action_head=action_head,
        chunk_size=CHUNK,
        n_action_steps=CHUNK,
        dim_model=16,
        n_heads=4,
        n_output_tokens=1,
        expert_hidden_dim=128,
        flow_steps=10,
    )


def _bimodal(n: int, generator: torch.Generator) -> torch.Tensor:
    """(n, CHUNK * SLOT) chunks, each +MODE or -MODE with probability 1/2, plus noise."""
    sign = torch.randint(0, 2, (n, 1), generator=generator) * 2.0 - 1.0
    return sign * MODE + SPREAD * torch.randn(n, CHUNK * SLOT, generator=generator)


def _train(expert: torch.nn.Module, condition: torch.Tensor, steps: int = 800) -> None:
    generator = torch.Generator().manual_seed(1)
    optimizer = torch.optim.Adam(expert.parameters(), lr=2e-3)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # these MLPs are too small to share out; on a busy CPU threads only wait for each other
    try:
        _steps(expert, condition, optimizer, generator, steps)
    finally:
        torch.set_num_threads(threads)


def _steps(expert, condition, optimizer, generator, steps: int) -> None:
    for _ in range(steps):
        target = _bimodal(256, generator)
        cond = condition.expand(256, -1)
        if isinstance(expert, FlowMatchingExpert):
            loss = expert.velocity_error(cond, target).mean()
        else:
            loss = (expert(cond) - target).abs().mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()


def test_flow_expert_fits_both_modes_that_the_l1_expert_averages():
    torch.manual_seed(0)
    condition = torch.randn(1, 16)
    flow, l1 = (_action_expert(_toy_config(head), SLOT) for head in ("flow", "l1"))
    assert isinstance(flow, FlowMatchingExpert) and not isinstance(l1, FlowMatchingExpert)
    _train(flow, condition)
    _train(l1, condition)
    with torch.no_grad():
        samples = flow(condition.expand(1000, -1)).view(-1, CHUNK, SLOT)
        l1_chunk = l1(condition).view(CHUNK, SLOT)
    # Each sampled chunk follows one mode throughout; both modes appear about equally often; few lie in between.
    position = samples.mean((1, 2))
    near_plus = (samples - MODE).abs().amax((1, 2)) < 0.5
    near_minus = (samples + MODE).abs().amax((1, 2)) < 0.5
    assert 0.35 < near_plus.float().mean() < 0.65 and 0.35 < near_minus.float().mean() < 0.65
    assert (near_plus | near_minus).float().mean() > 0.9
    assert (position.abs() < MODE / 2).float().mean() < 0.05
    # The L1 expert gives one chunk for the observation, between the modes, far from every demonstration.
    assert l1_chunk.mean().abs() < 0.75 * MODE
    assert (l1_chunk.abs() - MODE).abs().min() > 0.2


def test_sampling_takes_the_configured_number_of_integration_steps_and_follows_the_seed():
    expert = FlowMatchingExpert(condition_dim=8, chunk_size=3, slot_size=2, hidden_dim=32, n_steps=7)
    calls = []
    expert.net.register_forward_hook(lambda *_: calls.append(1))
    condition = torch.randn(5, 8)
    torch.manual_seed(3)
    first = expert(condition)
    assert len(calls) == 7 and first.shape == (5, 6) and torch.isfinite(first).all()
    torch.manual_seed(3)
    torch.testing.assert_close(expert(condition), first, atol=0, rtol=0)
    assert not torch.allclose(expert(condition), first)  # fresh noise, another sample


@pytest.fixture(scope="module")
def flow_policy_and_batch(hand_leaves_dataset):
    policy = build_policy(hand_leaves_dataset, repo_id="local/hand_leaves", action_head="flow").eval()
    batch = next(training_batches(policy, hand_leaves_dataset, 16, "local/hand_leaves"))
    return policy, batch


def _seeded_losses(policy, batch) -> torch.Tensor:
    torch.manual_seed(0)  # the same flow times and noise for every call
    return policy.forward(batch, reduction="none")[0]


def test_masked_future_and_padded_targets_do_not_change_the_flow_loss(flow_policy_and_batch):
    policy, batch = flow_policy_and_batch
    valid = policy._target_valid(batch)
    assert (~valid & (batch[layout.ACTION_MASK_KEY][:, :1] > 0)).any(), "the batch should hold masked future steps"
    assert batch[f"{layout.ACTION_KEY}_is_pad"].any(), "the batch should hold padded chunk steps"
    losses = _seeded_losses(policy, batch)
    changed = dict(batch)
    noise = 5.0 * torch.randn_like(batch[layout.ACTION_KEY])
    changed[layout.ACTION_KEY] = torch.where(valid, batch[layout.ACTION_KEY], batch[layout.ACTION_KEY] + noise)
    torch.testing.assert_close(_seeded_losses(policy, changed), losses, atol=1e-6, rtol=0)
    changed[layout.ACTION_KEY] = torch.where(valid, batch[layout.ACTION_KEY] + noise, batch[layout.ACTION_KEY])
    assert not torch.allclose(_seeded_losses(policy, changed), losses, atol=1e-3)


def test_flow_policy_trains_and_samples_reproducible_chunks_with_structural_zeros(two_embodiment_dataset):
    from lerobot_egox.embodiments import get_embodiment

    policy = build_policy(two_embodiment_dataset, action_head="flow", flow_steps=4).eval()
    batch = next(training_batches(policy, two_embodiment_dataset, 8))
    loss, info = policy.forward(batch)
    assert torch.isfinite(loss) and info["action_loss"] > 0
    torch.manual_seed(1)
    chunk = policy.predict_action_chunk(batch)
    assert chunk.shape == (8, policy.config.chunk_size, layout.ACTION.size) and torch.isfinite(chunk).all()
    for row, emb_id in enumerate(batch[layout.EMBODIMENT_ID_KEY][:, 0].tolist()):
        name = embodiment_by_id(emb_id).name
        structural = torch.as_tensor(get_embodiment(name).action_mask) > 0
        assert (chunk[row][:, ~structural] == 0).all()
    torch.manual_seed(1)
    torch.testing.assert_close(policy.predict_action_chunk(batch), chunk, atol=0, rtol=0)

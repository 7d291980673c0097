"""The stacked state-slot tokenizers compute what one encoder and one cross-attention aggregator per slot would."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from lerobot_egox import layout
from lerobot_egox.policies.modeling_mxt_plus import TokenAggregator
from lerobot_egox.policies.slot_tokenizers import SlotTokenizers

DIM, QUERIES, HEADS = 16, 2, 4
SLOTS = {"right_ee_pose": 9, "robot_joints": 7, "ee_joints": 16}
ATOL = 1e-5


def _reference_aggregator(tokenizers: SlotTokenizers, position: int) -> TokenAggregator:
    """A ``TokenAggregator`` (nn.MultiheadAttention) holding one slot's weights of the stack."""
    agg, ref = tokenizers.aggregators, TokenAggregator(DIM, QUERIES, HEADS, 0.0).eval()
    with torch.no_grad():
        ref.queries.copy_(agg.queries[position])
        ref.attn.in_proj_weight.copy_(agg.in_weight[position])
        ref.attn.in_proj_bias.copy_(agg.in_bias[position])
        ref.attn.out_proj.weight.copy_(agg.out_weight[position])
        ref.attn.out_proj.bias.copy_(agg.out_bias[position])
        ref.norm1.weight.copy_(agg.norm1_weight[position])
        ref.norm1.bias.copy_(agg.norm1_bias[position])
        ref.ffn[0].weight.copy_(agg.ffn_in_weight[position])
        ref.ffn[0].bias.copy_(agg.ffn_in_bias[position])
        ref.ffn[2].weight.copy_(agg.ffn_out_weight[position])
        ref.ffn[2].bias.copy_(agg.ffn_out_bias[position])
        ref.norm2.weight.copy_(agg.norm2_weight[position])
        ref.norm2.bias.copy_(agg.norm2_bias[position])
    return ref


def _reference_features(tokenizers: SlotTokenizers, position: int, values: torch.Tensor) -> torch.Tensor:
    """The per-dimension MLP of one slot, written out: (n, size) -> (n, size, dim)."""
    enc, size = tokenizers.encoders, values.shape[1]
    hidden = F.silu(values.unsqueeze(-1) * enc.scale[position, :size] + enc.bias[position, :size])
    return hidden @ enc.out_weight[position].T + enc.out_bias[position] + enc.dim_embedding[position, :size]


@pytest.fixture
def tokenizers():
    torch.manual_seed(0)
    tokenizers = SlotTokenizers(SLOTS, DIM, QUERIES, HEADS, dropout=0.0).eval()
    with torch.no_grad():  # affine LayerNorms and biases away from their initial 1 and 0, so that they count
        for param in tokenizers.aggregators.parameters():
            param.add_(0.1 * torch.randn_like(param))
    return tokenizers


def test_each_slot_is_tokenized_as_by_its_own_modules(tokenizers):
    n = 5
    state = torch.randn(n, layout.STATE.size)
    mask = (torch.rand(n, layout.STATE.size) > 0.3).float()
    mask[0, layout.STATE.offsets["robot_joints"]] = 0.0  # a row with no valid dimension in a slot
    features, valid, tokens, any_valid = tokenizers(state, mask)
    for position, (slot, size) in enumerate(SLOTS.items()):
        dims = slice(layout.STATE.offsets[slot].start, layout.STATE.offsets[slot].start + size)
        slot_valid = mask[:, dims] > 0
        values = state[:, dims] * slot_valid
        expected_features = _reference_features(tokenizers, position, values)
        torch.testing.assert_close(features[:, position, :size], expected_features, atol=ATOL, rtol=0)
        assert torch.equal(valid[:, position, :size], slot_valid) and not valid[:, position, size:].any()
        torch.testing.assert_close(any_valid[:, position], slot_valid.any(-1))
        # Each row attends to its valid dimensions only (all of its dimensions where none is valid).
        padding = ~slot_valid & slot_valid.any(-1, keepdim=True)
        expected = _reference_aggregator(tokenizers, position)(expected_features, padding)
        torch.testing.assert_close(tokens[:, position], expected, atol=ATOL, rtol=0)
    assert not any_valid[0, 1]


def test_some_slots_alone_give_the_same_tokens_and_padding_positions_count_nothing(tokenizers):
    state, mask = torch.randn(3, layout.STATE.size), torch.ones(3, layout.STATE.size)
    full = tokenizers(state, mask)
    alone = tokenizers(state, mask, index=[2])
    torch.testing.assert_close(alone[2][:, 0], full[2][:, 2], atol=ATOL, rtol=0)
    assert torch.equal(tokenizers.positions([2]), tokenizers.positions()[2:])
    # Weights past a slot's size (robot_joints has 7 of the 16 positions) do not reach its tokens, nor their
    # gradients.
    encoders = tokenizers.encoders
    with torch.no_grad():
        for param in (encoders.scale, encoders.bias, encoders.dim_embedding):
            param[1, 7:] = 1e3
    tokens = tokenizers(state, mask)[2]
    torch.testing.assert_close(tokens, full[2], atol=ATOL, rtol=0)
    tokens.sum().backward()
    for param in (encoders.scale, encoders.bias, encoders.dim_embedding):
        assert param.grad[1, 7:].abs().max() == 0 and param.grad[1, :7].abs().max() > 0


def test_attention_dropout_acts_in_training_only():
    torch.manual_seed(0)
    tokenizers = SlotTokenizers(SLOTS, DIM, QUERIES, HEADS, dropout=0.5)
    state, mask = torch.randn(4, layout.STATE.size), torch.ones(4, layout.STATE.size)
    tokenizers.train()
    first, second = tokenizers(state, mask)[2], tokenizers(state, mask)[2]
    assert not torch.allclose(first, second)
    tokenizers.eval()
    features, _, tokens, _ = tokenizers(state, mask)
    expected = _reference_aggregator(tokenizers, 0)(features[:, 0, : SLOTS["right_ee_pose"]])
    torch.testing.assert_close(tokens[:, 0], expected, atol=ATOL, rtol=0)


def test_tokenizers_are_placed_in_the_layout_order():
    tokenizers = SlotTokenizers({"ee_joints": 3, "body_pose": 9}, DIM, QUERIES, HEADS, 0.0)
    order = [slot.name for slot in layout.STATE.slots]
    assert tokenizers.positions().tolist() == [order.index("ee_joints"), order.index("body_pose")]

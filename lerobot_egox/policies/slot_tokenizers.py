"""The state-slot tokenizers of one embodiment, stacked so that one batched call tokenizes every slot.

Per state slot ``s`` (its leading ``size_s`` dimensions, padded to the largest slot's ``L``) MXT+ has its own
tokenizer: a per-dimension MLP (:class:`SlotEncoders`) and a one-layer cross-attention from ``n_queries`` learned
queries to the slot's dimensions (:class:`SlotAggregators`, the computation of ``TokenAggregator``). Their weights
are stacked along a slot axis and applied with batched matrix products, so a slot costs no kernels of its own,
which is most of a small model's time on a CPU (docs/mxt_plus.md, "Speed"). Dimensions beyond a slot's size
never enter the attention: their encoder weights get a zero gradient, as do the weights of slots a batch does not
use (separate modules had none, so AdamW's weight decay now also reaches them).

``index`` (a list of slot positions) runs the tokenizers of some slots only: the EMA teacher encodes the dreaming
sources' slots, and a human's retargeted ``ee_joints`` go through the robot's ``ee_joints`` tokenizer.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from lerobot_egox import layout


def _stacked(tensors: list[Tensor]) -> nn.Parameter:
    return nn.Parameter(torch.stack([t.detach() for t in tensors]))


def _select(value: Tensor, index: list[int] | None) -> Tensor:
    return value if index is None else value[index]


class SlotEncoders(nn.Module):
    """Per slot, each dimension's value -> a feature vector plus a learned dimension embedding:
    (B, S, L) -> (B, S, L, dim). The first layer is per dimension with unit-scale random weights and biases, so the
    features keep the value's magnitude (a LayerNorm here would keep only its sign)."""

    def __init__(self, n_slots: int, length: int, dim: int) -> None:
        super().__init__()
        self.scale = nn.Parameter(torch.randn(n_slots, length, dim))
        self.bias = nn.Parameter(torch.randn(n_slots, length, dim))
        outs = [nn.Linear(dim, dim) for _ in range(n_slots)]
        self.out_weight = _stacked([o.weight for o in outs])
        self.out_bias = _stacked([o.bias for o in outs])
        self.dim_embedding = nn.Parameter(torch.randn(n_slots, length, dim) * 0.02)

    def forward(self, values: Tensor, index: list[int] | None = None) -> Tensor:
        scale, bias = _select(self.scale, index), _select(self.bias, index)
        hidden = F.silu(values.unsqueeze(-1) * scale + bias)
        out = torch.einsum("bsld,sed->bsle", hidden, _select(self.out_weight, index))
        return out + _select(self.out_bias, index).unsqueeze(1) + _select(self.dim_embedding, index)


def _slot_layer_norm(x: Tensor, weight: Tensor, bias: Tensor) -> Tensor:
    """LayerNorm of (B, S, n, dim) with each slot's own affine (S, dim)."""
    return F.layer_norm(x, x.shape[-1:]) * weight.unsqueeze(1) + bias.unsqueeze(1)


class SlotAggregators(nn.Module):
    """Per slot, ``n_queries`` learned queries cross-attend to its features, then residual, LayerNorm, feed-forward,
    residual, LayerNorm: (B, S, L, dim) -> (B, S, n_queries, dim), ``TokenAggregator``'s computation and
    initialisation for every slot at once. ``padding`` (B, S, L) is True where a feature is excluded; every row of
    every slot must keep at least one."""

    def __init__(self, n_slots: int, dim: int, n_queries: int, n_heads: int, dropout: float) -> None:
        super().__init__()
        self.n_heads, self.dropout = n_heads, dropout
        attns = [nn.MultiheadAttention(dim, n_heads, batch_first=True) for _ in range(n_slots)]
        ffns = [(nn.Linear(dim, 2 * dim), nn.Linear(2 * dim, dim)) for _ in range(n_slots)]
        self.queries = nn.Parameter(torch.randn(n_slots, n_queries, dim) * 0.02)
        self.in_weight = _stacked([a.in_proj_weight for a in attns])
        self.in_bias = _stacked([a.in_proj_bias for a in attns])
        self.out_weight = _stacked([a.out_proj.weight for a in attns])
        self.out_bias = _stacked([a.out_proj.bias for a in attns])
        self.ffn_in_weight = _stacked([f[0].weight for f in ffns])
        self.ffn_in_bias = _stacked([f[0].bias for f in ffns])
        self.ffn_out_weight = _stacked([f[1].weight for f in ffns])
        self.ffn_out_bias = _stacked([f[1].bias for f in ffns])
        self.norm1_weight = nn.Parameter(torch.ones(n_slots, dim))
        self.norm1_bias = nn.Parameter(torch.zeros(n_slots, dim))
        self.norm2_weight = nn.Parameter(torch.ones(n_slots, dim))
        self.norm2_bias = nn.Parameter(torch.zeros(n_slots, dim))

    def forward(self, features: Tensor, padding: Tensor | None = None, index: list[int] | None = None) -> Tensor:
        batch, n_slots, length, dim = features.shape
        heads, head_dim = self.n_heads, dim // self.n_heads
        queries = _select(self.queries, index)
        w_q, w_kv = _select(self.in_weight, index).split((dim, 2 * dim), 1)
        b_q, b_kv = _select(self.in_bias, index).split((dim, 2 * dim), 1)
        q = torch.baddbmm(b_q.unsqueeze(1), queries, w_q.transpose(1, 2))
        kv = torch.einsum("bsld,sed->bsle", features, w_kv) + b_kv.unsqueeze(1)
        k, v = kv.view(batch, n_slots, length, 2, heads, head_dim).permute(3, 0, 1, 4, 2, 5)
        q = q.view(1, n_slots, -1, heads, head_dim).transpose(2, 3).expand(batch, -1, -1, -1, -1)
        mask = None if padding is None else ~padding[:, :, None, None, :]
        dropout = self.dropout if self.training else 0.0
        attended = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=dropout)
        attended = attended.transpose(2, 3).reshape(batch, n_slots, -1, dim)
        attended = torch.einsum("bsnd,sed->bsne", attended, _select(self.out_weight, index))
        attended = attended + _select(self.out_bias, index).unsqueeze(1)
        tokens = _slot_layer_norm(
            queries.unsqueeze(0) + attended, _select(self.norm1_weight, index), _select(self.norm1_bias, index)
        )
        hidden = torch.einsum("bsnd,sed->bsne", tokens, _select(self.ffn_in_weight, index))
        hidden = F.gelu(hidden + _select(self.ffn_in_bias, index).unsqueeze(1))
        out = torch.einsum("bsne,sde->bsnd", hidden, _select(self.ffn_out_weight, index))
        out = out + _select(self.ffn_out_bias, index).unsqueeze(1)
        return _slot_layer_norm(tokens + out, _select(self.norm2_weight, index), _select(self.norm2_bias, index))


class SlotTokenizers(nn.Module):
    """The tokenizers of an embodiment's state slots (``slot_sizes``: slot -> leading dimensions it fills), and
    where their dimensions sit in ``observation.state`` and in the trunk's token layout."""

    def __init__(self, slot_sizes: dict[str, int], dim: int, n_queries: int, n_heads: int, dropout: float) -> None:
        super().__init__()
        self.slots, self.sizes = list(slot_sizes), list(slot_sizes.values())
        length = max(self.sizes)
        self.encoders = SlotEncoders(len(self.slots), length, dim)
        self.aggregators = SlotAggregators(len(self.slots), dim, n_queries, n_heads, dropout)
        dims = torch.zeros(len(self.slots), length, dtype=torch.long)
        exists = torch.zeros(len(self.slots), length, dtype=torch.bool)
        for s, (slot, size) in enumerate(slot_sizes.items()):
            start = layout.STATE.offsets[slot].start
            dims[s, :size] = torch.arange(start, start + size)
            exists[s, :size] = True
        order = [slot.name for slot in layout.STATE.slots]
        # Derived from the layout, not saved: the state dimension of each (slot, position), whether the slot has
        # that position, and each slot's place among the layout's state slots.
        self.register_buffer("dims", dims, persistent=False)
        self.register_buffer("exists", exists, persistent=False)
        positions = torch.tensor([order.index(slot) for slot in self.slots])
        self.register_buffer("layout_positions", positions, persistent=False)

    def index_of(self, slots: list[str]) -> list[int]:
        """The positions of ``slots`` among this embodiment's."""
        return [self.slots.index(slot) for slot in slots]

    def positions(self, index: list[int] | None = None) -> Tensor:
        """The places, among the layout's state slots, of the slots at ``index`` (None: all)."""
        return _select(self.layout_positions, index)

    def gather(self, state: Tensor, mask: Tensor, index: list[int] | None = None) -> tuple[Tensor, Tensor]:
        """The slots' dimensions of (n, 105) state and mask, masked to 0, and their validity: ((n, S, L), (n, S, L)
        bool), False beyond each slot's size."""
        dims, exists = _select(self.dims, index), _select(self.exists, index)
        valid = (mask[:, dims] > 0) & exists
        return state[:, dims] * valid, valid

    def forward(
        self, state: Tensor, mask: Tensor, index: list[int] | None = None
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Per-dimension features (n, S, L, dim) with their validity (n, S, L), and the tokens (n, S, n_queries, dim)
        with whether each row has any valid dimension in each slot (n, S). A row with none in a slot attends to
        its zeros (finite); its tokens are then dropped."""
        values, valid = self.gather(state, mask, index)
        any_valid = valid.any(-1)
        padding = ~(valid | (_select(self.exists, index) & ~any_valid.unsqueeze(-1)))
        features = self.encoders(values, index)
        return features, valid, self.aggregators(features, padding, index), any_valid

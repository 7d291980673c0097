"""Tokens that carry their presence, as Octo's ``TokenGroup`` carries its mask.

A :class:`TokenGroup` is ``tokens`` (n, T, d) with ``present`` (n, T) bool. MXT+ builds one per input (the image,
the state slots, the embodiment token), concatenates them along T and merges the groups of different embodiments
row by row into the batch, so the tokens and their presence can never fall out of step.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass(frozen=True)
class TokenGroup:
    """``tokens`` (n, T, d) and whether each is present (``present``, (n, T) bool)."""

    tokens: Tensor
    present: Tensor

    @classmethod
    def of(cls, tokens: Tensor) -> TokenGroup:
        """``tokens`` present in every row."""
        n, count = tokens.shape[:2]
        return cls(tokens, torch.ones(n, count, dtype=torch.bool, device=tokens.device))

    @classmethod
    def of_slots(cls, tokens: Tensor, present: Tensor) -> TokenGroup:
        """Slots' tokens (n, S, k, d), slot after slot, each slot's ``k`` present where ``present`` (n, S) holds."""
        n, slots, k, dim = tokens.shape
        return cls(tokens.reshape(n, slots * k, dim), present.repeat_interleave(k, 1))

    @classmethod
    def absent(cls, n: int, count: int, dim: int, like: Tensor) -> TokenGroup:
        """``count`` zero tokens of width ``dim`` that are absent in all ``n`` rows (dtype and device of ``like``)."""
        return cls(like.new_zeros(n, count, dim), torch.zeros(n, count, dtype=torch.bool, device=like.device))

    @classmethod
    def concatenate(cls, groups: Sequence[TokenGroup]) -> TokenGroup:
        """The groups side by side along the token axis."""
        return cls(torch.cat([g.tokens for g in groups], 1), torch.cat([g.present for g in groups], 1))

    @classmethod
    def merge_rows(cls, parts: Sequence[tuple[Tensor | None, TokenGroup]], batch_size: int) -> TokenGroup:
        """One group for the whole batch from ``(rows, group)`` parts that cover its rows (``rows`` None: all)."""
        if len(parts) == 1 and parts[0][0] is None:
            return parts[0][1]
        first = parts[0][1]
        tokens = first.tokens.new_zeros(batch_size, *first.tokens.shape[1:])
        present = first.present.new_zeros(batch_size, first.present.shape[1])
        for rows, group in parts:
            tokens = tokens.index_copy(0, rows, group.tokens)
            present = present.index_copy(0, rows, group.present)
        return cls(tokens, present)

"""TokenGroup: tokens that carry their presence through concatenation and the row merge of a mixed batch."""

import torch

from lerobot_egox.policies.token_group import TokenGroup


def test_presence_follows_the_tokens_through_concatenation():
    tokens = torch.randn(3, 2, 4)
    rows = torch.tensor([True, False, True])
    group = TokenGroup.concatenate(
        [
            TokenGroup.of(tokens),
            TokenGroup.of_slots(tokens.unsqueeze(1), rows[:, None]),
            TokenGroup.absent(3, 1, 4, like=tokens),
        ]
    )
    assert group.tokens.shape == (3, 5, 4)
    expected = torch.tensor([[1, 1, 1, 1, 0], [1, 1, 0, 0, 0], [1, 1, 1, 1, 0]], dtype=torch.bool)
    assert torch.equal(group.present, expected)
    assert torch.equal(group.tokens[:, 4], torch.zeros(3, 4))


def test_slots_keep_their_order_and_their_presence():
    tokens = torch.arange(3 * 2 * 1.0).view(1, 3, 2, 1).expand(2, -1, -1, -1)
    group = TokenGroup.of_slots(tokens, torch.tensor([[True, False, True], [False, True, True]]))
    assert group.tokens[0, :, 0].tolist() == [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]
    assert group.present.tolist() == [[True, True, False, False, True, True], [False, False, True, True, True, True]]


def test_merge_rows_puts_each_embodiments_rows_back_in_batch_order():
    first = TokenGroup.of_slots(torch.full((2, 1, 3, 4), 1.0), torch.tensor([[True], [False]]))
    second = TokenGroup.of(torch.full((1, 3, 4), 2.0))
    merged = TokenGroup.merge_rows([(torch.tensor([0, 2]), first), (torch.tensor([1]), second)], batch_size=3)
    assert merged.tokens[:, 0, 0].tolist() == [1.0, 2.0, 1.0]
    assert merged.present[:, 0].tolist() == [True, True, False]
    assert TokenGroup.merge_rows([(None, second)], batch_size=1) is second

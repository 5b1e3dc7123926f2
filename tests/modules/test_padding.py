"""Padding of variable-length sequences into a batch, against hand-built tensors."""

from __future__ import annotations

import pytest
import torch

from oaaformer.modules.padding import pad_rows, sequence_mask, unpad_rows


def test_pad_and_unpad_rows_round_trip_with_empty_sequences():
    sizes = [2, 0, 3]
    flat = torch.arange(5 * 2, dtype=torch.float64).reshape(5, 2).requires_grad_(True)
    padded = pad_rows(flat, sizes)
    want = torch.zeros(3, 3, 2, dtype=torch.float64)
    want[0, :2], want[2, :3] = flat.detach()[:2], flat.detach()[2:]
    assert torch.equal(padded, want)
    assert torch.equal(sequence_mask(sizes), torch.tensor([[1, 1, 0], [0, 0, 0], [1, 1, 1]], dtype=torch.bool))
    back = unpad_rows(padded, sizes)
    assert torch.equal(back, flat.detach())
    (back * torch.arange(10.0).reshape(5, 2)).sum().backward()  # the gradient reaches every row once
    assert torch.equal(flat.grad, torch.arange(10.0, dtype=torch.float64).reshape(5, 2))
    assert torch.equal(unpad_rows(padded[2:], [3]), flat.detach()[2:])


def test_sizes_must_fit():
    with pytest.raises(ValueError, match="pad_rows: sizes"):
        pad_rows(torch.zeros(4, 2), [2, 3])
    with pytest.raises(ValueError, match="unpad_rows: 1 sizes for 2 sequences"):
        unpad_rows(torch.zeros(2, 3, 2), [3])
    assert pad_rows(torch.zeros(0, 2), []).shape == (0, 0, 2)

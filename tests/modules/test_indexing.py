"""index_rows against advanced indexing: values and gradients, float64."""

import itertools

import pytest
import torch

from oaaformer.modules.indexing import index_rows


@pytest.mark.parametrize("m,c,shape", list(itertools.product([1, 7, 50], [1, 5], [(0,), (9,), (4, 6), (2, 3, 5)])))
def test_index_rows_matches_advanced_indexing(m, c, shape):
    g = torch.Generator().manual_seed(m * 100 + c)
    table = torch.randn(m, c, dtype=torch.float64, generator=g, requires_grad=True)
    index = torch.randint(0, m, shape, generator=g)  # repeated rows: their gradients accumulate
    ref = table[index]
    out = index_rows(table, index)
    assert out.shape == ref.shape == (*shape, c)
    assert torch.equal(out, ref)
    upstream = torch.randn(out.shape, dtype=torch.float64, generator=g)
    (grad_ref,) = torch.autograd.grad(ref, table, upstream)
    (grad_out,) = torch.autograd.grad(out, table, upstream)
    torch.testing.assert_close(grad_out, grad_ref, rtol=0, atol=1e-12)


def test_index_rows_gradient_is_the_scatter_sum():
    table = torch.zeros(3, 2, dtype=torch.float64, requires_grad=True)
    index = torch.tensor([[0, 2, 2], [2, 0, 1]])
    out = index_rows(table, index)
    out.backward(torch.ones_like(out))
    # row r receives one unit per occurrence of r in index
    assert table.grad.tolist() == [[2.0, 2.0], [1.0, 1.0], [3.0, 3.0]]


def test_index_rows_refuses_a_table_that_is_not_2d():
    with pytest.raises(ValueError, match="table expected"):
        index_rows(torch.zeros(3), torch.tensor([0]))


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_index_rows_cuda_gradient_matches_cpu():
    g = torch.Generator().manual_seed(3)
    table = torch.randn(200, 16, dtype=torch.float64, generator=g)
    index = torch.randint(0, 200, (500, 30), generator=g)
    up = torch.randn(500, 30, 16, dtype=torch.float64, generator=g)
    grads = []
    for dev in ("cpu", "cuda"):
        t = table.to(dev).requires_grad_()
        index_rows(t, index.to(dev)).backward(up.to(dev))
        grads.append(t.grad.cpu())
    torch.testing.assert_close(grads[1], grads[0], rtol=1e-12, atol=1e-12)

"""Region selection against a brute-force python set construction."""

import math

import numpy as np
import pytest
import torch

from oaaformer.modules.fine.region import region_from_nodes, select_region


def _partition(rng, a=12, K=5, m=40):
    """Disjoint random patches with some padding (pads = m, mask False) and some empty nodes."""
    perm = rng.permutation(m)
    idx = np.full((a, K), m, dtype=np.int64)
    mask = np.zeros((a, K), dtype=bool)
    pos = 0
    for j in range(a):
        cnt = 0 if j % 5 == 4 else int(rng.integers(1, K + 1))
        cnt = min(cnt, m - pos)
        idx[j, :cnt] = perm[pos : pos + cnt]
        mask[j, :cnt] = True
        pos += cnt
    return torch.from_numpy(idx), torch.from_numpy(mask)


def _brute(nodes, idx, mask):
    out = set()
    for j in nodes:
        for s in range(idx.shape[1]):
            if mask[j, s]:
                out.add(int(idx[j, s]))
    return sorted(out)


def test_region_from_nodes_vs_brute(rng):
    idx, mask = _partition(rng)
    for _ in range(5):
        sel = torch.from_numpy(rng.random(idx.shape[0]) < 0.5)
        got = region_from_nodes(sel, idx, mask)
        assert got.dtype == torch.int64
        assert got.tolist() == _brute(np.flatnonzero(sel.numpy()), idx.numpy(), mask.numpy())


def test_overlapping_patches_are_deduplicated():
    idx = torch.tensor([[3, 1, 9], [1, 2, 9]])
    mask = torch.tensor([[True, True, False], [True, True, False]])
    assert region_from_nodes(torch.tensor([True, True]), idx, mask).tolist() == [1, 2, 3]


def test_sources_vs_brute(rng):
    idx, mask = _partition(rng)
    a = idx.shape[0]
    O = torch.from_numpy(rng.permutation(a) / a).float()
    gt = torch.tensor([0, 3, 3, 7])
    pred = np.flatnonzero(O.numpy() > 0.5)
    r = select_region(idx, mask, O, 0.5, source="pred")
    assert r.indices.tolist() == _brute(pred, idx.numpy(), mask.numpy()) and not r.guard_used
    assert r.node_selection.tolist() == (O > 0.5).tolist()
    r = select_region(idx, mask, O, 0.5, gt_nodes=gt, source="gt")
    assert r.indices.tolist() == _brute([0, 3, 7], idx.numpy(), mask.numpy())
    r = select_region(idx, mask, O, 0.5, gt_nodes=gt, source="union")
    assert r.indices.tolist() == _brute(sorted(set(pred) | {0, 3, 7}), idx.numpy(), mask.numpy())
    # ODM off: the patches of the matched superpoints.
    r = select_region(idx, mask, None, matched_nodes=torch.tensor([2, 5, 2]), source="pred")
    assert r.indices.tolist() == _brute([2, 5], idx.numpy(), mask.numpy())
    r = select_region(idx, mask, None, matched_nodes=torch.tensor([2]), gt_nodes=gt, source="union")
    assert r.indices.tolist() == _brute([0, 2, 3, 7], idx.numpy(), mask.numpy())


def test_empty_region_guard_takes_top_ten_percent(rng):
    idx, mask = _partition(rng, a=25, K=4, m=90)
    O = torch.from_numpy(rng.permutation(25) / 100.0).float()  # all < theta_o
    r = select_region(idx, mask, O, 0.5, source="pred")
    assert r.guard_used
    non_empty = np.flatnonzero(mask.numpy().any(1))
    take = max(1, math.ceil(0.1 * len(non_empty)))
    top = non_empty[np.argsort(-O.numpy()[non_empty])[:take]]
    assert sorted(np.flatnonzero(r.node_selection.numpy())) == sorted(top)
    assert r.indices.tolist() == _brute(top, idx.numpy(), mask.numpy()) and r.indices.numel() > 0
    # A selected superpoint with an empty patch still yields an empty region -> guard.
    empty_node = int(np.flatnonzero(~mask.numpy().any(1))[0])
    r = select_region(idx, mask, None, matched_nodes=torch.tensor([empty_node]))
    assert r.guard_used and r.indices.tolist() == _brute(non_empty, idx.numpy(), mask.numpy())


def test_errors():
    idx = torch.zeros(3, 2, dtype=torch.int64)
    mask = torch.ones(3, 2, dtype=torch.bool)
    with pytest.raises(ValueError, match="source"):
        select_region(idx, mask, torch.rand(3), source="all")
    with pytest.raises(ValueError, match="gt_nodes"):
        select_region(idx, mask, torch.rand(3), source="gt")
    with pytest.raises(ValueError, match="matched_nodes"):
        select_region(idx, mask, None)
    with pytest.raises(ValueError, match="gt_nodes must index"):
        select_region(idx, mask, torch.rand(3), gt_nodes=torch.tensor([3]), source="union")
    with pytest.raises(ValueError, match="patch_mask"):
        select_region(idx, mask[:, :1], torch.rand(3))

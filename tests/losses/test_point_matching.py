"""Fine NLL L_f: hand-computed case and a brute-force loop reference."""

import numpy as np
import pytest
import torch

from oaaformer.losses.point_matching import fine_gt_map, point_matching_labels, point_matching_loss

# 90 degrees about z, then +1 in z: T p = (-p_y, p_x, p_z + 1)
_T = torch.tensor([[0.0, -1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 1.0], [0.0, 0.0, 0.0, 1.0]])


def test_hand_computed_case():
    ref = torch.tensor([[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], [[0.0, 0.0, 0.0], [0.01, 0.0, 0.0]]])
    src = torch.tensor(
        [
            [[0.0, -1.01, -1.0], [3.0, 3.0, 3.0]],  # T p0 = (1.01, 0, 0) ~ q1
            [[0.0, 0.0, -1.0], [0.0, 0.0, -1.0]],
        ]
    )  # T p0 = (0, 0, 0) = q0
    ref_masks = torch.tensor([[True, True], [True, False]])
    src_masks = torch.tensor([[True, True], [True, False]])
    Z = torch.full((2, 3, 3), -9.0)
    Z[0] = torch.tensor([[-0.1, -2.0, -3.0], [-4.0, -5.0, -0.3], [-6.0, -0.7, -8.0]])
    Z[1, 0, 0] = -0.2
    Z.requires_grad_(True)
    labels = point_matching_labels(ref, src, ref_masks, src_masks, _T, 0.05)
    expected = torch.zeros(2, 3, 3, dtype=torch.bool)
    expected[0, 1, 0] = True  # GT match q1 <-> p0
    expected[0, 0, 2] = True  # q0 unmatched -> dustbin column
    expected[0, 2, 1] = True  # p1 unmatched -> dustbin row
    expected[1, 0, 0] = True  # the masked q1 / p1 get no label
    assert torch.equal(labels, expected)
    loss = point_matching_loss(Z, ref, src, ref_masks, src_masks, _T, 0.05)
    assert float(loss.detach()) == pytest.approx((4.0 + 3.0 + 0.7 + 0.2) / 4)
    loss.backward()
    assert torch.allclose(Z.grad[expected], torch.tensor(-0.25)) and torch.all(Z.grad[~expected] == 0)
    # a rotation applied the wrong way round (R^T) would not find the match
    wrong = _T.clone()
    wrong[:3, :3] = _T[:3, :3].T
    assert not fine_gt_map(ref, src, ref_masks, src_masks, wrong, 0.05)[0, 1, 0]


def test_vs_brute_force_loops(rng):
    M, K, L, r = 3, 6, 5, 0.3
    ref = rng.uniform(0, 1, size=(M, K, 3))
    src_in_ref = ref[:, :L] + rng.normal(scale=0.15, size=(M, L, 3))
    R, t = _T[:3, :3].double().numpy(), _T[:3, 3].double().numpy()
    src = (src_in_ref - t) @ R  # so that T src = src_in_ref
    rmask = rng.random((M, K)) < 0.8
    cmask = rng.random((M, L)) < 0.8
    Z = rng.normal(size=(M, K + 1, L + 1))
    T = torch.from_numpy
    loss = point_matching_loss(T(Z), T(ref), T(src), T(rmask), T(cmask), _T.double(), r)
    terms = []
    for b in range(M):
        gt = np.zeros((K, L), dtype=bool)
        for u in range(K):
            for v in range(L):
                gt[u, v] = rmask[b, u] and cmask[b, v] and np.linalg.norm(ref[b, u] - src_in_ref[b, v]) < r
                if gt[u, v]:
                    terms.append(Z[b, u, v])
        for u in range(K):
            if rmask[b, u] and not gt[u].any():
                terms.append(Z[b, u, L])
        for v in range(L):
            if cmask[b, v] and not gt[:, v].any():
                terms.append(Z[b, K, v])
    assert float(loss) == pytest.approx(-np.mean(terms), rel=1e-12)
    gt_count = int(fine_gt_map(T(ref), T(src), T(rmask), T(cmask), _T.double(), r).sum())
    assert 0 < gt_count < len(terms)  # the case exercises both GT and dustbin labels


def test_no_labels_gives_zero_with_graph_and_errors():
    Z = torch.randn(1, 3, 3, requires_grad=True)
    masks = torch.zeros(1, 2, dtype=torch.bool)
    loss = point_matching_loss(Z, torch.zeros(1, 2, 3), torch.zeros(1, 2, 3), masks, masks, torch.eye(4), 0.05)
    assert float(loss.detach()) == 0.0 and loss.requires_grad
    loss.backward()
    with pytest.raises(ValueError, match="matching_scores"):
        point_matching_loss(
            torch.zeros(1, 2, 2), torch.zeros(1, 2, 3), torch.zeros(1, 2, 3), masks, masks, torch.eye(4), 0.05
        )
    with pytest.raises(ValueError, match="transform"):
        fine_gt_map(torch.zeros(1, 2, 3), torch.zeros(1, 2, 3), masks, masks, torch.eye(3), 0.05)

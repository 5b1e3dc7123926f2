"""Point-to-node partition and ground truth against numpy brute force."""

import numpy as np
import pytest
import torch

from oaaformer.modules.ground_truth import NodeCorrespondences, overlap_labels, sample_gt_matches, superpoint_overlaps
from oaaformer.modules.partition import gather_rows, nearest_node, point_to_node_partition


def partition_reference(points, nodes, k):
    d = np.linalg.norm(points[:, None] - nodes[None], axis=2)
    p2n = d.argmin(1)
    idx = np.full((len(nodes), k), len(points))
    for j in range(len(nodes)):
        mine = np.flatnonzero(p2n == j)
        order = mine[np.argsort(d[mine, j], kind="stable")][:k]
        idx[j, : len(order)] = order
    width = min(k, np.bincount(p2n).max())  # no column that is padding in every patch
    return p2n, idx[:, :width]


@pytest.mark.parametrize("k", [1, 4, 50])
def test_partition_bruteforce(rng, k):
    points = rng.uniform(size=(200, 3))
    nodes = np.concatenate([points[rng.choice(200, 12, replace=False)], [[5.0, 5.0, 5.0]]])  # last: empty
    part = point_to_node_partition(torch.from_numpy(points), torch.from_numpy(nodes), k)
    p2n, idx = partition_reference(points, nodes, k)
    np.testing.assert_array_equal(part.point_to_node.numpy(), p2n)
    np.testing.assert_array_equal(part.patch_idx.numpy(), idx)
    np.testing.assert_array_equal(part.patch_mask.numpy(), idx < 200)
    assert idx.shape[1] == (k if k < 20 else np.bincount(p2n).max())  # 200 points on 12 nodes
    assert not bool(part.node_masks[-1]) and bool(part.node_masks[:-1].all())


def test_partition_of_an_empty_cloud_has_one_pad_column():
    part = point_to_node_partition(torch.zeros(0, 3), torch.rand(4, 3), 64)
    assert part.patch_idx.shape == (4, 1) and not bool(part.patch_mask.any()) and not bool(part.node_masks.any())
    part = point_to_node_partition(torch.rand(5, 3), torch.zeros(0, 3), 64)
    assert part.patch_idx.shape == (0, 1) and part.point_to_node.shape == (5,)


def test_nearest_node_chunked_and_ties():
    nodes = torch.tensor([[0.0, 0, 0], [2.0, 0, 0]])
    pts = torch.tensor([[1.0, 0, 0], [1.9, 0, 0], [-3.0, 0, 0]])  # first is a tie -> lower index
    idx, _ = nearest_node(pts, nodes, chunk_elements=1)
    assert idx.tolist() == [0, 1, 0]


def overlaps_reference(ref_nodes, src_nodes, ref_patches, src_patches, T, r):
    """All pairs (no sphere pruning), loops."""
    src_patches = [p @ T[:3, :3].T + T[:3, 3] for p in src_patches]
    out = {}
    for j, rp in enumerate(ref_patches):
        for i, sp in enumerate(src_patches):
            if len(rp) == 0 or len(sp) == 0:
                continue
            d = np.linalg.norm(rp[:, None] - sp[None], axis=2)
            o = ((d < r).any(1).mean() + (d < r).any(0).mean()) / 2
            if o > 0:
                out[(j, i)] = o
    return out


def test_superpoint_overlaps_bruteforce(rng):
    ref = rng.uniform(size=(300, 3))
    angle = 0.4
    R = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [0.3, -0.1, 0.2]
    src = (ref[rng.permutation(300)[:250]] + rng.normal(0, 0.01, (250, 3)) - T[:3, 3]) @ R  # ~ T^-1 ref
    ref_nodes, src_nodes = ref[::15], src[::15]
    k, r = 16, 0.06
    rp = point_to_node_partition(torch.from_numpy(ref), torch.from_numpy(ref_nodes), k)
    sp = point_to_node_partition(torch.from_numpy(src), torch.from_numpy(src_nodes), k)
    rpts = gather_rows(torch.from_numpy(ref), rp.patch_idx)
    spts = gather_rows(torch.from_numpy(src), sp.patch_idx)
    gt = superpoint_overlaps(
        torch.from_numpy(ref_nodes),
        torch.from_numpy(src_nodes),
        rpts,
        spts,
        rp.patch_mask,
        sp.patch_mask,
        torch.from_numpy(T),
        r,
        chunk_elements=1000,
    )
    ref_patches = [ref[rp.patch_idx[j][rp.patch_mask[j]].numpy()] for j in range(len(ref_nodes))]
    src_patches = [src[sp.patch_idx[j][sp.patch_mask[j]].numpy()] for j in range(len(src_nodes))]
    expect = overlaps_reference(ref_nodes, src_nodes, ref_patches, src_patches, T, r)
    assert len(expect) > 10
    got = {tuple(p): o for p, o in zip(gt.indices.tolist(), gt.overlaps.tolist())}
    assert got.keys() == expect.keys()
    for key in expect:
        assert got[key] == pytest.approx(expect[key], rel=1e-9)
    keys = gt.indices[:, 0] * 1000 + gt.indices[:, 1]
    assert torch.equal(keys, torch.sort(keys)[0])


def test_labels_and_sampling():
    corr = NodeCorrespondences(torch.tensor([[0, 1], [2, 1], [3, 4], [1, 0]]), torch.tensor([0.5, 0.05, 0.3, 0.2]))
    ref, src = overlap_labels(corr, 5, 6)
    assert ref.tolist() == [1, 1, 1, 1, 0] and src.tolist() == [1, 1, 0, 0, 1, 0]
    ref, src = overlap_labels(corr, 5, 6, label_overlap=0.25)
    assert ref.tolist() == [1, 0, 0, 1, 0] and src.tolist() == [0, 1, 0, 0, 1, 0]
    s = sample_gt_matches(corr, 10, 0.1)
    assert s.indices.tolist() == [[0, 1], [3, 4], [1, 0]]
    g = torch.Generator().manual_seed(0)
    s = sample_gt_matches(corr, 2, 0.1, generator=g)
    assert s.indices.shape == (2, 2) and bool((s.overlaps > 0.1).all())
    assert len({tuple(x) for x in s.indices.tolist()}) == 2

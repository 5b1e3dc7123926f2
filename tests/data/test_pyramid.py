"""build_pyramid against brute-force grid subsampling and radius search."""

import numpy as np
import pytest

from oaaformer.data.pyramid import build_pyramid, default_neighbor_limits, histogram_bound

from ._helpers import brute_grid_subsample, brute_radius, random_clouds, sort_rows_per_cloud


def _check_against_brute(pyr, points, lengths, num_stages, v, r, limits, subsample_first):
    assert len(pyr["points"]) == len(pyr["lengths"]) == len(pyr["neighbors"]) == num_stages
    assert len(pyr["subsampling"]) == len(pyr["upsampling"]) == num_stages - 1
    prev_pts, prev_len = points, lengths
    for level in range(num_stages):
        pts, lens = pyr["points"][level], pyr["lengths"][level]
        assert pts.dtype == np.float32 and lens.dtype == np.int64 and pts.shape == (lens.sum(), 3)
        if level == 0 and not subsample_first:
            np.testing.assert_array_equal(pts, points)
            np.testing.assert_array_equal(lens, lengths)
        else:
            ref_pts, ref_len = brute_grid_subsample(prev_pts, prev_len, v * 2**level)
            np.testing.assert_array_equal(lens, ref_len)
            np.testing.assert_allclose(sort_rows_per_cloud(pts, lens), ref_pts, atol=1e-6)
        prev_pts, prev_len = pts, lens
    for level in range(num_stages):
        rl = r * 2**level
        P, L = pyr["points"], pyr["lengths"]
        nb = pyr["neighbors"][level]
        assert nb.dtype == np.int64
        np.testing.assert_array_equal(nb, brute_radius(P[level], P[level], L[level], L[level], rl, limits[level]))
        if level < num_stages - 1:
            np.testing.assert_array_equal(
                pyr["subsampling"][level],
                brute_radius(P[level + 1], P[level], L[level + 1], L[level], rl, limits[level]),
            )
            np.testing.assert_array_equal(
                pyr["upsampling"][level],
                brute_radius(P[level], P[level + 1], L[level], L[level + 1], 2 * rl, limits[level + 1]),
            )


@pytest.mark.parametrize(
    "sizes,limits,subsample_first",
    [
        ([300, 500, 200, 250], [20, 15, 0], False),
        ([400, 0, 350, 120], [0, 0, 0], False),  # an empty cloud; unlimited neighbours
        ([600, 450], [10, 9, 8], True),
    ],
)
def test_pyramid_matches_brute_force(sizes, limits, subsample_first):
    rng = np.random.default_rng(len(sizes) + sum(limits))
    points, lengths = random_clouds(rng, sizes, extent=0.5)
    v, r = 0.05, 0.125
    pyr = build_pyramid(points, lengths, 3, v, r, limits, subsample_first_level=subsample_first)
    _check_against_brute(pyr, points, lengths, 3, v, r, limits, subsample_first)


def test_pyramid_one_level_and_duplicates():
    # duplicated points: both copies are neighbours of each other at distance 0 (ties -> index)
    base = np.random.default_rng(3).uniform(0, 0.3, (50, 3)).astype(np.float32)
    points = np.concatenate([base, base])
    lengths = np.array([100], np.int64)
    pyr = build_pyramid(points, lengths, 1, 0.05, 0.1, [0])
    assert pyr["subsampling"] == [] and pyr["upsampling"] == []
    nb = pyr["neighbors"][0]
    np.testing.assert_array_equal(nb, brute_radius(points, points, lengths, lengths, 0.1, 0))
    np.testing.assert_array_equal(nb[:50, :2], np.stack([np.arange(50), np.arange(50) + 50], 1))


def test_histogram_bound_values():
    # 180 for 3DMatch (v=2.5 cm, r=6.25 cm) and ModelNet, 607 for KITTI (0.3 m, 1.275 m)
    assert histogram_bound(0.025, 0.0625) == 180
    assert histogram_bound(0.05, 0.125) == 180
    assert histogram_bound(0.3, 1.275) == 607
    assert default_neighbor_limits(4, 0.025, 0.0625) == [180] * 4


def test_default_limits_do_not_truncate_subsampled_levels():
    rng = np.random.default_rng(0)
    points, lengths = random_clouds(rng, [3000, 2000], extent=0.4)
    pyr = build_pyramid(points, lengths, 3, 0.05, 0.125, None, subsample_first_level=True)
    unlimited = build_pyramid(points, lengths, 3, 0.05, 0.125, [0, 0, 0], subsample_first_level=True)
    for a, b in zip(pyr["neighbors"], unlimited["neighbors"]):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(num_stages=0), "num_stages"),
        (dict(voxel_size=0.0), "voxel_size"),
        (dict(radius=float("nan")), "radius"),
        (dict(neighbor_limits=[10, 10]), "neighbor_limits expected 3"),
        (dict(lengths=np.array([5, 5])), "lengths"),
        (dict(points=np.zeros((20, 2), np.float32)), "points expected shape"),
    ],
)
def test_pyramid_bad_input(kwargs, match):
    args = dict(
        points=np.zeros((20, 3), np.float32),
        lengths=np.array([10, 10]),
        num_stages=3,
        voxel_size=0.05,
        radius=0.125,
        neighbor_limits=[10, 10, 10],
    )
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        build_pyramid(**args)


def test_decoder_levels_keep_the_nearest_point_of_the_full_lists(rng):
    """``decoder_levels`` builds only column 0 (the nearest coarse point, what the decoder reads)
    of the chosen levels' upsampling and empty arrays elsewhere; the rest of the pyramid is unchanged."""
    points, lengths = random_clouds(rng, [300, 0, 240], extent=0.6)
    args = (points, lengths, 4, 0.05, 0.125, [20, 18, 16, 16])
    full = build_pyramid(*args)
    lean = build_pyramid(*args, decoder_levels=range(1, 3))
    for key in ("points", "lengths", "neighbors", "subsampling"):
        for a, b in zip(full[key], lean[key]):
            np.testing.assert_array_equal(a, b)
    assert lean["upsampling"][0].shape == (len(full["points"][0]), 0)
    for level in (1, 2):
        up = lean["upsampling"][level]
        assert up.shape == (len(full["points"][level]), 1) and up.dtype == np.int64
        np.testing.assert_array_equal(up[:, 0], full["upsampling"][level][:, 0])
        # and by brute force: the nearest support within 2 r_l (ties: the lower index), else the pad
        P, L = full["points"], full["lengths"]
        want = brute_radius(P[level], P[level + 1], L[level], L[level + 1], 2 * 0.125 * 2**level, 1)
        np.testing.assert_array_equal(up, want)

"""Synthetic objects: surface sampling, asymmetry filter, the ModelNet crop protocol
and the ``SyntheticPairs(kind="objects")`` items, checked against brute-force numpy oracles."""

from __future__ import annotations

import copy

import numpy as np
import pytest
from scipy.spatial import cKDTree

from oaaformer.data import synthetic_objects as so
from oaaformer.data.synthetic import SyntheticPairs
from oaaformer.data.synthetic_geometry import axis_angle_to_matrix, random_rotation, rot_x, rot_y, rot_z

from ._helpers import assert_proper_rigid as _proper_rigid

JITTER_MAX = 0.05 * np.sqrt(3)  # per-axis clip of the protocol's Gaussian jitter


# ------------------------------------------------------------------------------ surface sampling


def test_box_faces_sampled_by_area():
    half = (0.5, 0.2, 0.1)
    box = so.Primitive("box", half, np.eye(3), np.zeros(3))
    n = 20000
    q = so.sample_local(box, n, np.random.default_rng(0))
    # every point on the surface: one coordinate at +-half, the others inside
    on_face = np.isclose(np.abs(q), half, atol=1e-12)
    assert np.all(on_face.sum(1) >= 1) and np.all(np.abs(q) <= np.asarray(half) + 1e-12)
    areas = np.array([half[1] * half[2], half[0] * half[2], half[0] * half[1]])  # x, y, z face pairs
    frac = on_face.sum(0) / n
    expected = areas / areas.sum()
    # binomial standard error ~ 0.0035; allow 5 sigma
    np.testing.assert_allclose(frac, expected, atol=0.018)
    assert abs(so.primitive_area(box) - 8 * areas.sum()) < 1e-12


@pytest.mark.parametrize(
    "kind,params,area",
    [
        ("sphere", (0.7,), 4 * np.pi * 0.49),
        ("cylinder", (0.3, 1.2), 2 * np.pi * 0.3 * 1.2 + 2 * np.pi * 0.09),
        ("cone", (0.4, 0.9), np.pi * 0.4 * np.hypot(0.4, 0.9) + np.pi * 0.16),
        ("torus", (0.5, 0.2), 4 * np.pi**2 * 0.1),
    ],
)
def test_primitive_points_on_surface_and_area(kind, params, area):
    p = so.Primitive(kind, params, np.eye(3), np.zeros(3))
    q = so.sample_local(p, 5000, np.random.default_rng(1))
    x, y, z = q.T
    rho = np.hypot(x, y)
    if kind == "sphere":
        dist = np.abs(np.linalg.norm(q, axis=1) - params[0])
    elif kind == "cylinder":
        r, h = params
        dist = np.minimum(
            np.abs(rho - r) + np.maximum(np.abs(z) - h / 2, 0), np.abs(np.abs(z) - h / 2) + np.maximum(rho - r, 0)
        )
    elif kind == "cone":
        r, h = params
        # lateral surface: rho = r (h/2 - z) / h; base: z = -h/2, rho <= r
        dist = np.minimum(np.abs(rho - r * (h / 2 - z) / h), np.abs(z + h / 2) + np.maximum(rho - r, 0))
    else:
        big, small = params
        dist = np.abs(np.hypot(rho - big, z) - small)
    assert dist.max() < 1e-9
    assert abs(so.primitive_area(p) - area) < 1e-12


def test_cylinder_caps_fraction_matches_area():
    r, h = 0.3, 1.2
    q = so.sample_local(so.Primitive("cylinder", (r, h), np.eye(3), np.zeros(3)), 20000, np.random.default_rng(2))
    caps = np.isclose(np.abs(q[:, 2]), h / 2)
    expected = (2 * np.pi * r * r) / (2 * np.pi * r * h + 2 * np.pi * r * r)
    assert abs(caps.mean() - expected) < 0.02
    # uniform on a cap disc: mean of rho^2 is r^2 / 2
    rho2 = (q[caps, :2] ** 2).sum(1)
    assert abs(rho2.mean() - r * r / 2) < 0.01


def test_union_surface_has_no_interior_points_and_is_normalised():
    rng = np.random.default_rng(3)
    for _ in range(5):
        prims = so.random_composition(rng)
        assert 2 <= len(prims) <= 5
        assert sum(p.kind == "sphere" for p in prims) <= 1
        pts = so.sample_union_surface(prims, 2048, rng)
        assert pts.shape == (2048, 3)
        for p in prims:  # brute-force inside tests with a margin
            assert not np.any(so.inside_local(p, so.to_local(p, pts), eps=1e-4))
        x = so.normalise_unit_sphere(pts)
        np.testing.assert_allclose(x.mean(0), 0, atol=1e-12)
        assert abs(np.linalg.norm(x, axis=1).max() - 1.0) < 1e-12


# ------------------------------------------------------------------------------ asymmetry


@pytest.mark.parametrize(
    "prims",
    [
        [("sphere", (0.8,), (0, 0, 0))],
        [("box", (0.5, 0.3, 0.2), (0, 0, 0))],
        [("box", (0.4, 0.4, 0.4), (0, 0, 0))],
        [("cylinder", (0.3, 1.0), (0, 0, 0))],
        [("cone", (0.5, 1.0), (0, 0, 0))],
        [("torus", (0.5, 0.15), (0, 0, 0))],
        [("sphere", (0.4,), (0, 0, 0)), ("sphere", (0.3,), (0.5, 0.1, 0.2))],  # two spheres: axial
        [("box", (0.8, 0.5, 0.4), (0, 0, 0)), ("sphere", (0.1,), (0.1, 0.1, 0.1))],  # part hidden inside
    ],
    ids=["sphere", "box", "cube", "cylinder", "cone", "torus", "two-spheres", "hidden-part"],
)
def test_symmetric_shapes_are_rejected(prims):
    rng = np.random.default_rng(4)
    objs = [so.Primitive(k, p, random_rotation(rng), np.asarray(c, float)) for k, p, c in prims]
    pts = so.normalise_unit_sphere(so.sample_union_surface(objs, 2048, rng))
    assert not so.is_asymmetric(pts)


def test_generated_objects_are_asymmetric_under_random_rotations():
    """Independent check: no rotation by 30-180 degrees about a random axis (300 of them, plus the
    180 degree turns about the principal axes) maps a generated object onto itself up to 1.5 times
    its point spacing (a symmetric shape scores ~1)."""
    rng = np.random.default_rng(5)
    for i in range(6):
        raw, _ = so.generate_object(np.random.default_rng([11, i]))
        c = raw - raw.mean(0)
        tree = cKDTree(c)
        spacing = tree.query(c, k=2)[0][:, 1].mean()
        rots = [axis_angle_to_matrix(rng.normal(size=3), np.deg2rad(rng.uniform(30, 180))) for _ in range(300)]
        evecs = np.linalg.eigh(c.T @ c)[1]
        rots += [2 * np.outer(a, a) - np.eye(3) for a in evecs.T]
        q = c[::8]
        best = min(tree.query(q @ r.T)[0].mean() for r in rots)
        assert best > 1.5 * spacing


# ------------------------------------------------------------------------------ crop protocol


def _oracle_crop(points, p_keep, phi, cos_t):
    sin_t = np.sqrt(1 - cos_t**2)
    n = np.array([sin_t * np.cos(phi), sin_t * np.sin(phi), cos_t])
    d = (points - points.mean(0)) @ n
    return d > np.percentile(d, 100 * (1 - p_keep))


@pytest.mark.parametrize("p_keep", [0.7, 0.5])
def test_protocol_against_oracle(p_keep):
    raw, _ = so.generate_object(np.random.default_rng(6))
    rng = np.random.default_rng(7)
    twin = copy.deepcopy(rng)  # replay the reference's draw order: phi, cos(theta) for src, then ref
    out = so.modelnet_protocol(raw, p_keep, rng)
    a = _oracle_crop(raw, p_keep, twin.uniform(0, 2 * np.pi), twin.uniform(-1, 1))
    b = _oracle_crop(raw, p_keep, twin.uniform(0, 2 * np.pi), twin.uniform(-1, 1))
    assert abs(a.sum() - p_keep * len(raw)) <= 1
    assert np.all(a[out["src_index"]]) and np.all(b[out["ref_index"]])
    assert len(set(out["src_index"])) == 717 and len(set(out["ref_index"])) == 717
    assert out["overlap"] == pytest.approx((a & b).sum() / min(a.sum(), b.sum()), abs=1e-12)
    # Euler angles in [0, 45 deg], R = Rx Ry Rz, t in [-0.5, 0.5]^3; transform is the inverse
    ax, ay, az = (twin.uniform() * np.pi / 4 for _ in range(3))
    t = twin.uniform(-0.5, 0.5, 3)
    r = rot_x(ax) @ rot_y(ay) @ rot_z(az)
    np.testing.assert_allclose(out["transform"][:3, :3], r.T, atol=1e-12)
    np.testing.assert_allclose(out["transform"][:3, 3], -r.T @ t, atol=1e-12)
    # clouds = clean raw points (+ motion for src) plus clipped jitter
    src_back = out["src_points"] @ out["transform"][:3, :3].T + out["transform"][:3, 3]
    jit_s = src_back - raw[out["src_index"]]
    jit_r = out["ref_points"] - raw[out["ref_index"]]
    for j in (jit_s, jit_r):
        assert np.abs(j).max() <= 0.05 + 1e-9
        assert 0.008 < j.std() < 0.012


def test_full_keep_gives_full_overlap():
    raw, _ = so.generate_object(np.random.default_rng(8))
    out = so.modelnet_protocol(raw, 1.0, np.random.default_rng(9))
    assert out["overlap"] == 1.0


# ------------------------------------------------------------------------------ dataset items


def test_item_shapes_dtypes_and_metadata():
    for overlap in ("normal", "lo"):
        ds = SyntheticPairs("objects", overlap, num_pairs=5, seed=3, split="val")
        item = ds[4]
        assert item["src_points"].shape == (717, 3) and item["src_points"].dtype == np.float32
        assert item["ref_points"].shape == (717, 3) and item["ref_points"].dtype == np.float32
        assert item["raw_points"].shape == (2048, 3) and item["raw_points"].dtype == np.float32
        assert item["src_points"].flags.c_contiguous and item["ref_points"].flags.c_contiguous
        _proper_rigid(item["transform"])
        assert isinstance(item["overlap"], float) and 0 <= item["overlap"] <= 1
        assert (item["kind"], item["setting"], item["split"], item["seed"], item["index"]) == (
            "objects",
            overlap,
            "val",
            3,
            4,
        )
        assert abs(np.linalg.norm(item["raw_points"], axis=1).max() - 1.0) < 1e-6


def test_transform_maps_src_onto_raw_and_ref():
    ds = SyntheticPairs("objects", "normal", num_pairs=20, seed=1)
    for i in range(0, 20, 4):
        it = ds[i]
        t = it["transform"]
        src = it["src_points"].astype(np.float64) @ t[:3, :3].T + t[:3, 3]
        raw_tree = cKDTree(it["raw_points"].astype(np.float64))
        d_src = raw_tree.query(src)[0]
        d_ref = raw_tree.query(it["ref_points"].astype(np.float64))[0]
        assert d_src.max() <= JITTER_MAX + 1e-5 and d_ref.max() <= JITTER_MAX + 1e-5
        assert np.median(d_src) < 0.03
        # a wrong transform (5 degrees off) must fail the same check
        wrong = axis_angle_to_matrix(np.array([1.0, 2.0, 3.0]), np.deg2rad(5)) @ t[:3, :3]
        d_wrong = raw_tree.query(it["src_points"].astype(np.float64) @ wrong.T + t[:3, 3])[0]
        assert np.median(d_wrong) > 1.5 * np.median(d_src)


def test_crop_overlap_in_protocol_range():
    for overlap, (mean_lo, mean_hi) in (("normal", (0.64, 0.78)), ("lo", (0.43, 0.58))):
        ds = SyntheticPairs("objects", overlap, num_pairs=60, seed=2, split="test")
        ov = np.array([ds[i]["overlap"] for i in range(60)])
        p = 0.7 if overlap == "normal" else 0.5
        # two half-space crops keeping p each share at least (2p - 1) / p of either
        assert ov.min() >= (2 * p - 1) / p - 0.01 and ov.max() <= 1.0
        assert mean_lo < ov.mean() < mean_hi


def test_normal_and_lo_share_the_object():
    a = SyntheticPairs("objects", "normal", num_pairs=3, seed=5)[2]
    b = SyntheticPairs("objects", "lo", num_pairs=3, seed=5)[2]
    np.testing.assert_array_equal(a["raw_points"], b["raw_points"])
    assert not np.array_equal(a["src_points"], b["src_points"])


def test_augment_keeps_ground_truth_consistent():
    plain = SyntheticPairs("objects", "normal", num_pairs=4, seed=4)
    aug = SyntheticPairs("objects", "normal", num_pairs=4, seed=4, augment=True)
    for i in range(4):
        it = aug[i]
        _proper_rigid(it["transform"])
        t = it["transform"]
        src = it["src_points"].astype(np.float64) @ t[:3, :3].T + t[:3, 3]
        tree = cKDTree(it["raw_points"].astype(np.float64))
        assert tree.query(src)[0].max() <= JITTER_MAX + 1e-4
        assert tree.query(it["ref_points"].astype(np.float64))[0].max() <= JITTER_MAX + 1e-4
        assert not np.allclose(it["transform"], plain[i]["transform"])
        np.testing.assert_array_equal(it["src_points"], aug[i]["src_points"])

"""Neighbour-limit calibration against an independent count on brute-force neighbour lists."""

import json

import numpy as np
import pytest

from oaaformer.config import load_config
from oaaformer.data import calibration as C
from oaaformer.data.pyramid import build_pyramid

from ._helpers import brute_radius


def test_limits_from_histogram_hand_case():
    # bins 0..4 with frequencies 0, 1, 1, 1, 7 (cumulative 0, 1, 2, 3, 10): 4 bins below 80 % of 10
    hist = np.array([[0, 1, 1, 1, 7], [10, 0, 0, 0, 0]])
    assert C.limits_from_histogram(hist, 0.8) == [4, 0]
    assert C.limits_from_histogram(np.array([[0, 5, 5]]), 0.5) == [1]


class _Clouds:
    def __init__(self, n, seed=0):
        rng = np.random.default_rng(seed)
        self.items = [
            dict(
                src_points=rng.uniform(-0.6, 0.6, (700, 3)).astype(np.float32),
                ref_points=rng.uniform(-0.6, 0.6, (650, 3)).astype(np.float32),
            )
            for _ in range(n)
        ]
        self.reads = 0

    def __len__(self):
        return len(self.items)

    def __getitem__(self, i):
        self.reads += 1
        return self.items[i]


def _brute_limits(items, cfg, keep, threshold):
    bb = cfg.backbone
    h = C.histogram_bound(bb.init_voxel_size, bb.init_radius)
    hist = np.zeros((bb.num_stages, h), np.int64)
    used = 0
    for it in items:
        pts = np.concatenate([it["ref_points"], it["src_points"]])
        lens = np.array([len(it["ref_points"]), len(it["src_points"])])
        pyr = build_pyramid(pts, lens, bb.num_stages, bb.init_voxel_size, bb.init_radius, [0] * bb.num_stages)
        for l, (p, n) in enumerate(zip(pyr["points"], pyr["lengths"])):
            nb = brute_radius(p, p, n, n, bb.init_radius * 2**l, 0)
            counts = np.minimum((nb < len(p)).sum(1), h)  # the search is capped at h
            for c in counts[counts < h]:
                hist[l, c] += 1
        used += 1
        if hist.sum(1).min() > threshold:
            break
    # the number of bins whose cumulative count is below keep * total, summed bin by bin
    limits = []
    for row in hist:
        total = row.sum()
        limits.append(int(sum(1 for c in range(h) if row[: c + 1].sum() < keep * total)))
    return limits, used


def test_calibration_matches_brute_force_and_caches(tmp_path, monkeypatch):
    cfg = load_config("modelnet")
    ds = _Clouds(12)
    expected, used = _brute_limits(ds.items, cfg, 0.8, 2000)
    cache = tmp_path / "limits.json"
    limits = C.calibrate_neighbor_limits(ds, cfg, cache_path=cache)
    assert limits == expected and ds.reads == used < 12
    stored = json.loads(cache.read_text())
    (entry,) = stored.values()
    assert entry["neighbor_limits"] == limits and entry["items"] == used
    monkeypatch.setattr(C, "neighbor_histogram", lambda *a: pytest.fail("recomputed despite the cache"))
    assert C.calibrate_neighbor_limits(ds, cfg, cache_path=cache) == limits
    assert cfg.backbone.neighbor_limits is None
    assert C.ensure_neighbor_limits(cfg, ds, cache_path=cache) == limits
    assert cfg.backbone.neighbor_limits == limits


def test_calibration_key_separates_geometry(tmp_path):
    ds = _Clouds(3)
    a = C.calibration_key(ds, load_config("modelnet").backbone, 0.8, 2000)
    b = C.calibration_key(ds, load_config("modelnet", "backbone.init_radius=0.1").backbone, 0.8, 2000)
    assert a != b


def test_calibration_bad_input(tmp_path):
    cfg = load_config("modelnet")
    with pytest.raises(ValueError, match="keep_ratio expected"):
        C.calibrate_neighbor_limits(_Clouds(1), cfg, keep_ratio=0)
    with pytest.raises(ValueError, match="at least one item"):
        C.calibrate_neighbor_limits(_Clouds(0), cfg)
    bad = tmp_path / "c.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        C.calibrate_neighbor_limits(_Clouds(1), cfg, cache_path=bad)

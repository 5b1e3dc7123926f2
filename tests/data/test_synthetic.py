"""``SyntheticPairs`` as a dataset: determinism per (seed, index) whatever the order or worker,
the fixed evaluation sets, epochs, configuration and bad arguments."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from oaaformer.data import synthetic
from oaaformer.data.synthetic import BENCHMARKS, SyntheticPairs, benchmark_dataset, synthetic_eval_set

ARRAYS = ("src_points", "ref_points", "transform", "raw_points")


def _digest(item: dict) -> str:
    """Checksum of an item's arrays and scalar metadata (computed here, never hard-coded)."""
    h = hashlib.sha256()
    for k in sorted(item):
        v = item[k]
        if isinstance(v, torch.Tensor):
            v = v.numpy()
        if isinstance(v, np.ndarray):
            h.update(k.encode() + str(v.dtype).encode() + str(v.shape).encode())
            h.update(np.ascontiguousarray(v).tobytes())
        else:
            h.update(f"{k}={v!r}".encode())
    return h.hexdigest()


def _first(batch):  # collate_fn for batch_size=1: the item itself, untouched (module level: picklable)
    return batch[0]


def _assert_same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        if k in ARRAYS:
            np.testing.assert_array_equal(a[k], b[k])
            assert a[k].dtype == b[k].dtype
        else:
            assert a[k] == b[k]


def test_items_depend_only_on_seed_and_index():
    ds = SyntheticPairs("objects", "normal", num_pairs=8, seed=3)
    forward = [ds[i] for i in range(8)]
    fresh = SyntheticPairs("objects", "normal", num_pairs=8, seed=3)
    backward = {i: fresh[i] for i in reversed(range(8))}
    for i in range(8):
        _assert_same(forward[i], backward[i])
    _assert_same(ds[-1], forward[7])
    # a longer dataset with the same seed has the same first items
    _assert_same(SyntheticPairs("objects", "normal", num_pairs=100, seed=3)[5], forward[5])


def test_dataloader_workers_give_the_same_items():
    for kind, n in (("objects", 6), ("scenes", 2)):
        ds = SyntheticPairs(kind, "normal", num_pairs=n, seed=4)
        order = list(reversed(range(n)))
        loader = DataLoader(ds, batch_size=1, sampler=order, num_workers=2, collate_fn=_first)
        via_workers = {it["index"]: _digest(it) for it in loader}
        direct = {i: _digest(ds[i]) for i in range(n)}
        assert via_workers == direct


def test_seeds_splits_and_indices_differ():
    base = SyntheticPairs("objects", "normal", num_pairs=3, seed=0)
    others = [
        SyntheticPairs("objects", "normal", num_pairs=3, seed=1),
        SyntheticPairs("objects", "normal", num_pairs=3, seed=0, split="val"),
        SyntheticPairs("objects", "normal", num_pairs=3, seed=0, split="test"),
    ]
    a = base[1]
    for ds in others:
        b = ds[1]
        assert not np.allclose(a["raw_points"], b["raw_points"])
        assert not np.allclose(a["transform"], b["transform"])
    assert not np.allclose(base[0]["raw_points"], base[1]["raw_points"])
    s0 = SyntheticPairs("scenes", "normal", num_pairs=1, seed=0)[0]
    s1 = SyntheticPairs("scenes", "normal", num_pairs=1, seed=1)[0]
    assert s0["src_points"].shape != s1["src_points"].shape or not np.allclose(s0["src_points"], s1["src_points"])


def test_epochs_give_fresh_but_reproducible_pairs():
    ds = SyntheticPairs("objects", "normal", num_pairs=2, seed=0)
    e0 = ds[1]
    ds.set_epoch(2)
    e2 = ds[1]
    assert not np.allclose(e0["raw_points"], e2["raw_points"]) and e0["scene"] != e2["scene"]
    again = SyntheticPairs("objects", "normal", num_pairs=2, seed=0)
    again.set_epoch(2)
    _assert_same(again[1], e2)
    again.set_epoch(0)
    _assert_same(again[1], e0)


@pytest.mark.parametrize("name", sorted(BENCHMARKS))
def test_eval_sets_are_fixed(name):
    spec = BENCHMARKS[name]
    ds = benchmark_dataset(name)
    assert (ds.kind, ds.overlap, ds.split, ds.seed, len(ds), ds.augment) == (
        spec["kind"],
        spec["overlap"],
        "test",
        synthetic.EVAL_SEED,
        spec["num_pairs"],
        False,
    )
    assert len(ds) == (1000 if spec["kind"] == "objects" else 200)
    picks = [0, len(ds) - 1] if spec["kind"] == "objects" else [len(ds) - 1]
    first = [_digest(ds[i]) for i in picks]
    again = benchmark_dataset(name)
    assert [_digest(again[i]) for i in reversed(picks)][::-1] == first
    kind, overlap = spec["kind"], spec["overlap"]
    assert _digest(synthetic_eval_set(kind, overlap)[picks[0]]) == first[0]


def test_eval_sets_differ_from_training_and_between_settings():
    test_obj = benchmark_dataset("synthetic")[0]
    train_obj = SyntheticPairs("objects", "normal", num_pairs=1, seed=synthetic.EVAL_SEED, split="train")[0]
    assert not np.allclose(test_obj["raw_points"], train_obj["raw_points"])
    lo_obj = benchmark_dataset("synthetic-lo")[0]
    np.testing.assert_array_equal(test_obj["raw_points"], lo_obj["raw_points"])  # same shapes ...
    assert test_obj["overlap"] > lo_obj["overlap"]  # ... tighter crops


def test_objects_all_overlap_draws_p_keep_between_the_two_protocols(monkeypatch):
    """ "all" keeps the shape of each index and draws p_keep ~ U[0.5, 0.7] per pair from its own
    stream, so the "normal" and "lo" pairs are unchanged."""
    import oaaformer.data.synthetic as synthetic

    normal = SyntheticPairs("objects", "normal", num_pairs=6, seed=5)
    before = [_digest(normal[i]) for i in range(6)]
    seen = []
    real = synthetic.modelnet_protocol
    monkeypatch.setattr(synthetic, "modelnet_protocol", lambda raw, p, rng: seen.append(p) or real(raw, p, rng))
    mixed = SyntheticPairs("objects", "all", num_pairs=6, seed=5)
    items = [mixed[i] for i in range(6)]
    assert all(0.5 <= p <= 0.7 for p in seen) and len(set(seen)) == 6
    assert all(np.array_equal(a["raw_points"], normal[i]["raw_points"]) for i, a in enumerate(items))
    assert all(_digest(a) != before[i] for i, a in enumerate(items))  # other crops of the same shape
    monkeypatch.setattr(synthetic, "modelnet_protocol", real)
    assert [_digest(normal[i]) for i in range(6)] == before


def test_from_config_train_overlap():
    from oaaformer.config import load_config
    from oaaformer.config.loader import apply_overrides

    cfg = apply_overrides(load_config("synthetic"), ["data.train_overlap=all"])
    assert SyntheticPairs.from_config(cfg, "train").overlap == "all"
    assert SyntheticPairs.from_config(cfg, "val").overlap == "normal"  # validation keeps data.overlap
    bad = apply_overrides(load_config("synthetic"), ["data.train_overlap=most"])
    with pytest.raises(ValueError, match="data.train_overlap expected one of"):
        SyntheticPairs.from_config(bad, "train")


def test_from_config_for_the_presets():
    from oaaformer.config import load_config

    cfg = load_config("synthetic")
    train = SyntheticPairs.from_config(cfg, "train")
    assert (train.kind, train.overlap, train.split, train.augment) == ("objects", "normal", "train", False)
    assert len(train) == cfg.train.iterations_per_epoch * cfg.train.batch_size
    test = SyntheticPairs.from_config(cfg, "test")
    assert _digest(test[3]) == _digest(benchmark_dataset("synthetic")[3])
    scenes = load_config("synthetic-scenes")
    tr = SyntheticPairs.from_config(scenes, "train")
    assert (tr.kind, tr.overlap, tr.augment, tr.augment_noise) == ("scenes", "all", True, scenes.data.augment_noise)
    assert tr.point_limit == scenes.data.point_limit == 30000
    val = SyntheticPairs.from_config(scenes, "val")
    assert (val.kind, val.overlap, val.split, val.point_limit) == ("scenes", "normal", "val", None)
    with pytest.raises(ValueError, match="from_config: cfg.data.dataset"):
        SyntheticPairs.from_config(load_config("3dmatch"), "train")


def test_augmented_scene_transform_is_consistent():
    from scipy.spatial import cKDTree

    plain = SyntheticPairs("scenes", "normal", num_pairs=1, seed=6)[0]
    aug = SyntheticPairs("scenes", "normal", num_pairs=1, seed=6, augment=True)[0]
    assert abs(np.linalg.det(aug["transform"][:3, :3]) - 1) < 1e-9
    # the same pair up to one rigid rotation of one cloud: the overlap under the new GT is unchanged
    t = aug["transform"]
    s = aug["src_points"].astype(np.float64) @ t[:3, :3].T + t[:3, 3]
    r = aug["ref_points"].astype(np.float64)
    small, big = (s, r) if len(s) <= len(r) else (r, s)
    measured = np.mean(cKDTree(big).query(small)[0] < 0.0375)
    assert measured == pytest.approx(plain["overlap"], abs=0.03)
    assert (
        np.abs(aug["ref_points"] - plain["ref_points"]).max() > 0.01
        or np.abs(aug["src_points"] - plain["src_points"]).max() > 0.01
    )


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(kind="mesh"), "kind expected one of"),
        (dict(overlap="high"), "overlap expected one of"),
        (dict(split="training"), "split expected one of"),
        (dict(num_pairs=0), "num_pairs expected a positive int"),
        (dict(num_pairs=2.5), "num_pairs expected a positive int"),
        (dict(seed=-1), "seed expected a non-negative int"),
        (dict(augment_noise=-0.1), "augment_noise expected"),
    ],
)
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=f"SyntheticPairs: {match}"):
        SyntheticPairs(**kwargs)


def test_bad_index_and_names():
    ds = SyntheticPairs(num_pairs=3)
    with pytest.raises(IndexError, match="out of range"):
        ds[3]
    with pytest.raises(IndexError):
        ds[-4]
    with pytest.raises(TypeError, match="index expected an int"):
        ds[1.0]
    with pytest.raises(ValueError, match="benchmark_dataset: name expected one of"):
        benchmark_dataset("modelnet")
    with pytest.raises(TypeError, match="augment expected a bool"):
        SyntheticPairs(augment="yes")
    assert len(list(iter(SyntheticPairs(num_pairs=2)))) == 2  # the sequence protocol stops cleanly


def test_point_limit_keeps_a_random_subset_of_larger_clouds():
    full = SyntheticPairs("objects", "normal", num_pairs=3, seed=5, split="train")
    n = len(full[0]["ref_points"])
    limited = SyntheticPairs("objects", "normal", num_pairs=3, seed=5, split="train", point_limit=n - 100)
    roomy = SyntheticPairs("objects", "normal", num_pairs=3, seed=5, split="train", point_limit=10 * n)
    for i in range(3):
        a, b, c = full[i], limited[i], roomy[i]
        assert _digest(c) == _digest(a)  # under the limit: unchanged
        np.testing.assert_array_equal(b["transform"], a["transform"])
        for key in ("ref_points", "src_points"):
            assert len(b[key]) == min(len(a[key]), n - 100)
            rows = {tuple(p) for p in a[key].tolist()}
            assert all(tuple(p) in rows for p in b[key].tolist())  # a subset of the same points
        assert _digest(limited[i]) == _digest(b)  # reproducible
    with pytest.raises(ValueError, match="point_limit"):
        SyntheticPairs("objects", point_limit=0)

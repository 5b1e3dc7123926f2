"""oaaformer.register / register_many / load_model on synthetic and real pairs.

No ground truth is ever given to the calls; it is used afterwards to check the answers. With the
initial (untrained) weights only the machinery can be checked: inputs of every kind, shapes, finite
values, the unit conversions (a similarity-transformed input must give the similarity-transformed
answer), diagnostics recomputed independently, warnings and errors. Accuracy checks need trained
weights: they are in the ``needs bundled weights`` tests below, which skip with that reason while
``oaaformer/weights/`` holds no file and run as soon as one is shipped.
"""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
import torch

import oaaformer
from oaaformer import api, pretrained
from oaaformer.api import OAAFormerWarning, RegistrationInputError
from oaaformer.registration.confidence import success_signal

pytestmark = pytest.mark.filterwarnings("ignore:the model is UNTRAINED")


@pytest.fixture(scope="module")
def tiny():
    """The tiny object-scale model with its (seeded) initial weights."""
    return api.load_model("untrained", config="tiny", device="cpu")


@pytest.fixture(scope="module")
def pair():
    return api.demo_pair(0)


@pytest.fixture(scope="module")
def result(tiny, pair):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", OAAFormerWarning)
        return oaaformer.register(pair["src_points"], pair["ref_points"], model=tiny, estimator="svd")


def _similar(T: np.ndarray, k: float, c: np.ndarray) -> np.ndarray:
    """The transform in coordinates x' = k x + c: S T S^-1."""
    S = np.eye(4)
    S[:3, :3] *= k
    S[:3, 3] = c
    return S @ T @ np.linalg.inv(S)


def _needs_bundled(name: str):
    if name not in api.bundled_weights():
        pytest.skip(
            f"needs bundled weights oaaformer/weights/{name}.pth (absent from this checkout): "
            f"this accuracy check runs once they exist"
        )


# ------------------------------------------------------------------------------- the result


def test_result_shapes_and_values(result, pair):
    r = result
    T = r.transform
    assert T.shape == (4, 4) and T.dtype == np.float64 and np.isfinite(T).all()
    np.testing.assert_allclose(T[3], [0, 0, 0, 1])
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6)
    assert np.linalg.det(T[:3, :3]) > 0
    k = r.num_correspondences
    assert r.src_corr_points.shape == r.ref_corr_points.shape == (k, 3)
    assert r.corr_scores.shape == r.corr_inliers.shape == (k,)
    assert np.isfinite(r.src_corr_points).all() and np.isfinite(r.corr_scores).all()
    assert r.src_overlap.shape == (len(r.src_overlap_points),) and r.ref_overlap.shape == (len(r.ref_overlap_points),)
    assert ((0 <= r.src_overlap) & (r.src_overlap <= 1)).all() and ((0 <= r.ref_overlap) & (r.ref_overlap <= 1)).all()
    assert 0 <= r.num_inliers <= k and 0 <= r.inlier_ratio <= 1
    assert 0 <= r.estimated_overlap <= 1 and 0 <= r.confidence <= 1
    assert r.success is False and r.status.startswith("untrained model (checks: ")  # never a success
    assert set(r.timings) >= {"model", "preprocess", "collate", "network", "pose", "total"}
    assert all(v >= 0 for v in r.timings.values())
    assert r.trained is False and "UNTRAINED" in r.summary() and "UNTRAINED" in r.warnings[-1]
    assert r.src_points.shape == (717, 3) and r.preprocessing["src"]["num_used"] == 717
    # the correspondences are points of the clouds the network saw (input frames and units)
    from scipy.spatial import cKDTree

    assert cKDTree(r.src_points).query(r.src_corr_points)[0].max() < 1e-5
    assert cKDTree(r.ref_points).query(r.ref_corr_points)[0].max() < 1e-5
    json.dumps(r.to_dict(arrays=True))  # JSON-ready
    assert "RegisterResult(" in repr(r)


def test_diagnostics_recomputed_independently(result):
    r = result
    R, t = r.rotation, r.translation
    resid = np.linalg.norm(r.src_corr_points @ R.T + t - r.ref_corr_points, axis=1)
    np.testing.assert_array_equal(r.corr_inliers, resid < r.inlier_radius)
    assert r.num_inliers == int((resid < r.inlier_radius).sum())
    # estimated overlap by brute force (float64 pairwise distances)
    moved = r.src_points @ R.T + t
    d = np.sqrt(((moved[:, None, :] - r.ref_points[None, :, :]) ** 2).sum(-1)).min(1)
    assert r.estimated_overlap == pytest.approx(float((d < r.overlap_radius).mean()), abs=1e-9)
    d_ref = np.sqrt(((r.ref_points[:, None, :] - moved[None, :, :]) ** 2).sum(-1)).min(1)
    assert r.estimated_overlap_ref == pytest.approx(float((d_ref < r.overlap_radius).mean()), abs=1e-9)
    theta = 0.5
    assert r.predicted_overlap_src == pytest.approx(float((r.src_overlap > theta).mean()))
    # the support margin: the competing pose may only use correspondences beyond 2x the radius
    assert r.support_margin == pytest.approx(r.num_inliers / max(1, r.num_competing_inliers))
    assert 0 <= r.num_competing_inliers <= int((resid >= api.SUPPORT_EXCLUSION * r.inlier_radius).sum())
    ok, conf, status = success_signal(r.num_inliers, r.support_margin, r.estimated_overlap)
    assert conf == r.confidence and status in r.status and r.success is False  # untrained
    # the heuristic itself, by hand
    assert success_signal(20, 2.0, 0.10)[0] and not success_signal(19, 5.0, 0.5)[0]
    assert not success_signal(100, 1.99, 0.5)[0] and not success_signal(100, 5.0, 0.099)[0]
    assert "support margin 1.20" in success_signal(100, 1.2, 0.5)[2]
    assert success_signal(50, 3.0, 0.3)[1] == pytest.approx(1.0)
    assert success_signal(25, 3.0, 0.3)[1] == pytest.approx(0.5 ** (1 / 3))
    assert success_signal(50, 2.0, 0.3)[1] == pytest.approx(0.5 ** (1 / 3))
    assert success_signal(50, 1.0, 0.3)[1] == 0.0  # a tie: no confidence at all
    np.testing.assert_allclose(r.apply(r.src_points), moved)


def _same_answer(tiny, result, kinds):
    for s, r in kinds:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", OAAFormerWarning)
            other = oaaformer.register(s, r, model=tiny, estimator="svd")
        np.testing.assert_allclose(other.transform, result.transform, atol=1e-5)


def test_every_input_kind_gives_the_same_answer(tiny, pair, result, tmp_path):
    src, ref = pair["src_points"], pair["ref_points"]
    np.save(tmp_path / "src.npy", src)
    torch.save(torch.from_numpy(ref), tmp_path / "ref.pth")
    _same_answer(
        tiny,
        result,
        [
            (str(tmp_path / "src.npy"), tmp_path / "ref.pth"),  # file paths (str, Path)
            (
                np.hstack([src, np.ones((len(src), 2))]).tolist(),  # lists, extra columns dropped
                torch.from_numpy(ref).float(),
            ),
        ],
    )  # a float32 tensor


@pytest.mark.open3d
def test_open3d_clouds_give_the_same_answer(tiny, pair, result):
    import open3d as o3d

    src, ref = pair["src_points"], pair["ref_points"]
    o3d_ref = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(ref))
    o3d_t_src = o3d.t.geometry.PointCloud(o3d.core.Tensor(src))
    _same_answer(tiny, result, [(o3d_t_src, o3d_ref)])  # tensor and legacy clouds


def test_similarity_equivariance_units_and_offsets(tiny, pair, result):
    """Millimetres with voxel_size=, and a large common offset: the network sees the same input, and
    the answer comes back in the caller's coordinates."""
    src, ref = pair["src_points"], pair["ref_points"]
    k, c = 1000.0, np.array([5.0e5, -2.0e5, 1.0e3])
    with warnings.catch_warnings():
        warnings.simplefilter("error", OAAFormerWarning)  # correct units: no units warning
        warnings.filterwarnings("ignore", "the model is UNTRAINED", OAAFormerWarning)
        mm = oaaformer.register(
            src * k + c, ref * k + c, model=tiny, estimator="svd", voxel_size=k * tiny.cfg.backbone.init_voxel_size
        )
    expected = _similar(result.transform, k, c)
    np.testing.assert_allclose(mm.transform[:3, :3], expected[:3, :3], atol=1e-5)
    np.testing.assert_allclose(mm.transform[:3, 3], expected[:3, 3], rtol=0, atol=1e-4 * k)
    assert mm.scale == pytest.approx(1 / k) and mm.num_inliers == result.num_inliers
    np.testing.assert_allclose(mm.src_corr_points, result.src_corr_points * k + c, rtol=0, atol=1e-4 * k)
    assert mm.inlier_radius == pytest.approx(result.inlier_radius * k)


def test_units_warning_names_the_fix(tiny, pair):
    src, ref = pair["src_points"][:300] * 1000.0, pair["ref_points"][:300] * 1000.0  # "millimetres"
    with pytest.warns(OAAFormerWarning, match=r"much sparser than the training data.*voxel_size=") as rec:
        oaaformer.register(src, ref, model=tiny, estimator="svd")
    msg = next(str(w.message) for w in rec if "sparser" in str(w.message))
    suggested = float(msg.split("pass voxel_size=")[1].split()[0])
    assert 20 < suggested < 120  # ~ extent / 40 voxels: 50 would be exact for this pair
    # and a cloud far smaller than the model's voxels
    with pytest.warns(OAAFormerWarning, match=r"only [0-9.]+ model voxels.*voxel_size="):
        oaaformer.register(pair["src_points"] * 0.05, pair["ref_points"] * 0.05, model=tiny, estimator="svd")


def test_large_inputs_are_downsampled_with_a_warning(tiny, rng):
    dense = rng.normal(size=(60000, 3))
    dense /= np.linalg.norm(dense, axis=1, keepdims=True)  # 60k points on the unit sphere
    other = dense[:40000] @ np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]).T
    with pytest.warns(OAAFormerWarning, match="more than max_points=1500; downsampled"):
        r = oaaformer.register(dense, other, model=tiny, estimator="svd", max_points=1500)
    pre = r.preprocessing["src"]
    assert pre["num_input"] == 60000 and pre["downsampled"] and pre["capped"] and pre["num_used"] == 1500
    assert len(r.src_points) == 1500
    # capped points are a subset of the grid barycentres of the input (grid at the model voxel)
    from oaaformer.ops import grid_subsample

    centre = np.asarray(r.preprocessing["centre"])
    grid = (
        np.asarray(
            grid_subsample(dense - centre, np.array([len(dense)]), tiny.cfg.backbone.init_voxel_size).points,
            dtype=np.float64,
        )
        + centre
    )
    from scipy.spatial import cKDTree

    assert cKDTree(grid).query(r.src_points)[0].max() < 1e-5


def test_bad_inputs_raise_clear_errors(tiny, pair):
    src, ref = pair["src_points"], pair["ref_points"]
    with pytest.raises(RegistrationInputError, match="src and ref are identical"):
        oaaformer.register(src, src.copy(), model=tiny)
    with pytest.raises(RegistrationInputError, match="estimator must be one of fsr, lgr, svd, ransac"):
        oaaformer.register(src, ref, model=tiny, estimator="icp")
    with pytest.raises(RegistrationInputError, match="voxel_size must be a positive number"):
        oaaformer.register(src, ref, model=tiny, voxel_size=-1.0)
    with pytest.raises(RegistrationInputError, match="has 2 point"):
        oaaformer.register(src[:2], ref, model=tiny)
    with pytest.raises(ValueError, match=r"register: ref .*NaN/Inf"):
        bad = ref.copy()
        bad[0, 0] = np.inf
        oaaformer.register(src, bad, model=tiny)
    with pytest.raises(ValueError, match=r"register: src must be an \(N, 3\) array"):
        oaaformer.register(src[:, 0], ref, model=tiny)
    with pytest.raises(TypeError, match="register: src must be an"):
        oaaformer.register(object(), ref, model=tiny)
    if not torch.cuda.is_available():
        with pytest.raises(RegistrationInputError, match="CUDA is not available"):
            oaaformer.register(src, ref, weights="untrained", device="cuda")


def test_eval_mode_is_enforced(tiny, pair, result):
    tiny.train()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", OAAFormerWarning)
            again = oaaformer.register(pair["src_points"], pair["ref_points"], model=tiny, estimator="svd")
    finally:
        tiny.eval()
    np.testing.assert_allclose(again.transform, result.transform, atol=1e-6)


def test_register_many_matches_register(tiny, pair, result):
    other = api.demo_pair(1)
    pairs = [(pair["src_points"], pair["ref_points"]), {"src": other["src_points"], "ref": other["ref_points"]}]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", OAAFormerWarning)
        many = oaaformer.register_many(pairs, batch_size=2, model=tiny, estimator="svd")
        single = oaaformer.register(other["src_points"], other["ref_points"], model=tiny, estimator="svd")
    assert len(many) == 2 and "network_batch" in many[0].timings
    for got, want in ((many[0], result), (many[1], single)):
        np.testing.assert_allclose(got.transform, want.transform, atol=1e-4)
        assert got.num_correspondences == want.num_correspondences
    assert oaaformer.register_many([], model=tiny) == []
    with pytest.raises(RegistrationInputError, match="batch_size must be an int >= 1"):
        oaaformer.register_many(pairs, batch_size=0, model=tiny)


# ----------------------------------------------------------------------------- model loading


def test_load_model_from_checkpoint(tmp_path, tiny):
    from oaaformer.config import load_config
    from oaaformer.io import CheckpointMismatchError, save_checkpoint

    cfg = load_config("tiny", "backbone.neighbor_limits=[30, 30, 30]")
    path = save_checkpoint(tmp_path / "t.pth", tiny, cfg, step=123)
    m = api.load_model(path, device="cpu")
    assert m.oaaformer_info.trained and m.oaaformer_info.step == 123 and m.oaaformer_info.config_name == "tiny"
    assert m.cfg.backbone.neighbor_limits == [30, 30, 30] and not m.training
    for (k, a), (_, b) in zip(tiny.state_dict().items(), m.state_dict().items()):
        assert torch.equal(a, b), k
    assert api.load_model(path, device="cpu") is m  # cached
    with pytest.raises(CheckpointMismatchError, match=r"checkpoint \(config 'tiny'.*model \(config 'synthetic'"):
        api.load_model(path, config="synthetic", device="cpu")


def test_bundled_weights_missing_message(tmp_path, monkeypatch):
    monkeypatch.setattr(pretrained, "WEIGHTS_DIR", tmp_path)  # an installation without bundled weights
    assert api.bundled_weights() == {}
    with pytest.raises(api.WeightsNotAvailableError, match="bundled weights 'indoor' are not available.*weights="):
        api.load_model(None)


# ------------------------------------------------------------------------------ real data


def _real_pair(shared_data):
    d = shared_data / "3dmatch" / "pairs" / "regtr_redkitchen_0_5"
    gt = json.loads((d / "gt.json").read_text())
    return d / gt["source"]["file"], d / gt["target"]["file"], np.array(gt["T_source_to_target_SO3_projected"])


def test_real_3dmatch_pair_runs(shared_data, tiny):
    """The real fragments through the whole pipeline (files in, GT only afterwards). The tiny
    model is object-scale (voxel 0.05 object units); voxel_size=0.1 maps its voxel to 10 cm, so
    the 1.2 cm-spaced fragments are grid-subsampled at 10 cm (a coarse, fast run)."""
    src_path, ref_path, T_gt = _real_pair(shared_data)
    with warnings.catch_warnings():
        warnings.simplefilter("error", OAAFormerWarning)  # metres + voxel_size: no units warning
        warnings.filterwarnings("ignore", "the model is UNTRAINED", OAAFormerWarning)
        r = oaaformer.register(src_path, ref_path, model=tiny, estimator="svd", voxel_size=0.1)
    assert np.isfinite(r.transform).all() and r.num_correspondences > 0
    pre = r.preprocessing["src"]
    assert pre["num_input"] == 19084 and pre["downsampled"] and 200 < pre["num_used"] < 19084 / 10
    assert 0.005 < pre["spacing"] < 0.02  # ~1.2 cm, in metres
    from scipy.spatial import cKDTree  # grid at 10 cm: no two used points closer than ~a voxel apart

    assert np.median(cKDTree(r.src_points).query(r.src_points, k=2)[0][:, 1]) > 0.05
    from oaaformer.metrics import transform_errors

    rre, rte = transform_errors(r.transform, T_gt)
    assert np.isfinite(rre) and np.isfinite(rte)  # accuracy: see test_real_3dmatch_pair_accuracy


def test_real_3dmatch_pair_accuracy(shared_data):
    _needs_bundled("scenes")
    src_path, ref_path, T_gt = _real_pair(shared_data)
    r = oaaformer.register(src_path, ref_path, weights="scenes", device="cpu")
    from oaaformer.metrics import transform_errors

    rre, rte = transform_errors(r.transform, T_gt)
    assert rre < 15.0 and rte < 0.3, (rre, rte)  # the generic RR thresholds (cfg.eval)
    assert r.success


def test_demo_pairs_accuracy():
    _needs_bundled("objects")
    registered = [api.run_demo(seed=s)["metrics"]["registered"] for s in range(5)]
    assert sum(registered) >= 4, registered

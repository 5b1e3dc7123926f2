"""oaaformer.viz: headless PNGs that really show the registration (colours checked pixel-wise)."""

from __future__ import annotations

import numpy as np
import pytest

mcolors = pytest.importorskip("matplotlib.colors", reason='needs matplotlib (pip install "oaaformer[viz]")')
mimage = pytest.importorskip("matplotlib.image", reason='needs matplotlib (pip install "oaaformer[viz]")')

from oaaformer.viz import INLIER_COLOR, OUTLIER_COLOR, REF_COLOR, SRC_COLOR, is_png, render_registration  # noqa: E402


def _rot(axis, deg):
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    i, j = [k for k in range(3) if k != axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


@pytest.fixture
def scene(rng):
    ref = rng.uniform(-1, 1, size=(1500, 3)) * np.array([1.0, 0.6, 0.3])
    T = np.eye(4)
    T[:3, :3] = _rot(2, 30) @ _rot(0, 10)
    T[:3, 3] = [0.3, -0.2, 0.1]
    src = (ref - T[:3, 3]) @ T[:3, :3]  # so that ref = src @ R.T + t
    return src, ref, T


def _pixels_near(img: np.ndarray, color: str, tol: float = 0.08) -> int:
    rgb = np.asarray(mcolors.to_rgb(color))
    return int((np.abs(img[..., :3] - rgb).max(axis=-1) < tol).sum())


def test_png_with_inliers_outliers_and_overlap(tmp_path, scene, rng):
    src, ref, T = scene
    k = 120
    idx = rng.choice(len(src), k, replace=False)
    src_c, ref_c = src[idx], ref[idx].copy()
    ref_c[:40] += rng.normal(scale=0.5, size=(40, 3))  # 40 outliers
    path = render_registration(
        tmp_path / "fig.png",
        src,
        ref,
        T,
        gt_transform=T,
        src_corr=src_c,
        ref_corr=ref_c,
        corr_scores=rng.random(k),
        src_overlap_points=src[::20],
        src_overlap=np.linspace(0, 1, len(src[::20])),
        ref_overlap_points=ref[::20],
        ref_overlap=np.linspace(1, 0, len(ref[::20])),
        inlier_radius=0.05,
        title="test",
        max_lines=k,
    )
    assert is_png(path)
    img = mimage.imread(path)
    assert img.shape[0] > 300 and img.shape[1] > 1000
    non_white = (img[..., :3] < 0.95).any(axis=-1).mean()
    assert non_white > 0.02  # non-trivial content
    for color in (SRC_COLOR, REF_COLOR, INLIER_COLOR, OUTLIER_COLOR):
        assert _pixels_near(img, color) > 50, color
    # the overlap colour map: plasma's ends (dark blue-purple and yellow)
    assert _pixels_near(img, mcolors.to_hex((0.050383, 0.029803, 0.527975))) > 5
    assert _pixels_near(img, mcolors.to_hex((0.940015, 0.975158, 0.131326))) > 5


def test_all_inliers_draw_no_red(tmp_path, scene, rng):
    src, ref, T = scene
    idx = rng.choice(len(src), 60, replace=False)
    path = render_registration(
        tmp_path / "ok.png",
        src,
        ref,
        T,
        gt_transform=T,
        src_corr=src[idx],
        corr_scores=np.ones(60),
        ref_corr=ref[idx],
        inlier_radius=0.05,
    )
    img = mimage.imread(path)
    panels = img[: int(0.88 * img.shape[0])]  # above the legend, which always names both colours
    assert _pixels_near(panels, INLIER_COLOR) > 50
    assert _pixels_near(panels, OUTLIER_COLOR, tol=0.05) == 0


def test_top_view_without_optional_inputs(tmp_path, scene):
    src, ref, T = scene
    path = render_registration(tmp_path / "top.png", src, ref, np.eye(4), view="top", max_points=500)
    img = mimage.imread(path)
    assert _pixels_near(img, SRC_COLOR) > 50 and _pixels_near(img, REF_COLOR) > 50


def test_rejects_bad_arguments(tmp_path, scene):
    src, ref, T = scene
    with pytest.raises(ValueError, match="must end in .png"):
        render_registration(tmp_path / "a.jpg", src, ref, T)
    with pytest.raises(ValueError, match=r"src must be a non-empty \(N, 3\) array"):
        render_registration(tmp_path / "a.png", src[:, :2], ref, T)
    with pytest.raises(ValueError, match=r"transform must be \(4, 4\)"):
        render_registration(tmp_path / "a.png", src, ref, np.eye(3))
    with pytest.raises(ValueError, match="src_corr .* and ref_corr .* differ"):
        render_registration(tmp_path / "a.png", src, ref, T, src_corr=src[:5], ref_corr=ref[:4])
    (tmp_path / "keep.png").write_bytes(b"x")
    with pytest.raises(FileExistsError, match="exists"):
        render_registration(tmp_path / "keep.png", src, ref, T, overwrite=False)
    assert (tmp_path / "keep.png").read_bytes() == b"x"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.png"]  # no temporary file left

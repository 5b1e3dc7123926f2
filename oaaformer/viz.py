"""Headless PNG figures of a registration, laid out like the paper's Figs. 3-4.

Panels, left to right: (a) the input clouds as given, (b) the predicted overlap of both clouds as a
colour map, (c) the correspondences (green/red = inlier/outlier when the ground truth is given,
else coloured by confidence) and (d) the registration result (source moved by the estimate).
Clouds are subsampled for speed. matplotlib (the ``viz`` extra) is used with the Agg backend and
never opens a window; no global matplotlib state is changed.

Every panel is drawn in the reference's principal-axes frame (largest spread left-right, smallest
into the screen), so scans and objects are seen face-on whatever their coordinate convention.
``view="3d"`` draws 3D scatter plots; ``view="top"`` draws 2D projections onto the two main axes
(a top-down view for scans of rooms and streets).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

PathLike = str | os.PathLike
SRC_COLOR = "#f2a900"  # source: amber (GeoTransformer figures use yellow/blue)
REF_COLOR = "#1f77b4"  # reference: blue
INLIER_COLOR = "#2ca02c"
OUTLIER_COLOR = "#d62728"


def _np(x) -> np.ndarray | None:
    if x is None:
        return None
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def _apply(transform: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return pts @ transform[:3, :3].T + transform[:3, 3]


def _subsample(n: int, cap: int, rng: np.random.Generator) -> np.ndarray:
    return np.arange(n) if n <= cap else np.sort(rng.choice(n, cap, replace=False))


class _Canvas:
    """One panel: 3D axes or a 2D top-down projection, with equal scales."""

    def __init__(self, fig, spec, view: str, title: str):
        self.view = view
        if view == "3d":
            self.ax = fig.add_subplot(spec, projection="3d")
            self.ax.view_init(elev=15, azim=-80)  # nearly along display +y
            self.ax.set_axis_off()
        else:
            self.ax = fig.add_subplot(spec)
            self.ax.set_aspect("equal")
            self.ax.set_xticks([])
            self.ax.set_yticks([])
        self.ax.set_title(title, fontsize=10)
        self._all = []

    def scatter(self, pts, color=None, values=None, cmap=None, size=1.0, alpha=0.8, vmin=0, vmax=1):
        self._all.append(pts)
        kw = dict(s=size, alpha=alpha, linewidths=0)
        if values is not None:
            kw.update(c=values, cmap=cmap, vmin=vmin, vmax=vmax)
        else:
            kw.update(color=color)
        if self.view == "3d":
            return self.ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], depthshade=False, **kw)
        return self.ax.scatter(pts[:, 0], pts[:, 2], **kw)

    def lines(self, a, b, colors, width=0.6, alpha=0.7):
        if len(a) == 0:
            return
        if self.view == "3d":
            from mpl_toolkits.mplot3d.art3d import Line3DCollection

            segs = np.stack([a, b], axis=1)
            self.ax.add_collection3d(Line3DCollection(segs, colors=colors, linewidths=width, alpha=alpha))
        else:
            from matplotlib.collections import LineCollection

            segs = np.stack([a[:, [0, 2]], b[:, [0, 2]]], axis=1)
            self.ax.add_collection(LineCollection(segs, colors=colors, linewidths=width, alpha=alpha))

    def finish(self):
        pts = np.concatenate(self._all, axis=0)
        lo, hi = pts.min(0), pts.max(0)
        centre, half = (lo + hi) / 2, max(float((hi - lo).max()) / 2, 1e-9) * 1.02
        if self.view == "3d":
            for setter, c in zip((self.ax.set_xlim, self.ax.set_ylim, self.ax.set_zlim), centre):
                setter(c - half, c + half)
            self.ax.set_box_aspect((1, 1, 1), zoom=1.3)
        else:
            self.ax.set_xlim(centre[0] - half, centre[0] + half)
            self.ax.set_ylim(centre[2] - half, centre[2] + half)


def _side_by_side_offset(ref: np.ndarray, src: np.ndarray) -> np.ndarray:
    """Translation that puts ``src`` next to ``ref`` along +x with a gap (for panels b and c)."""
    ref_c, src_c = (ref.max(0) + ref.min(0)) / 2, (src.max(0) + src.min(0)) / 2
    width = max(np.ptp(ref[:, 0]) / 2 + np.ptp(src[:, 0]) / 2, 1e-9)
    off = ref_c - src_c
    off[0] += 1.35 * width
    return off


class _Display:
    """The display frame: the reference's principal axes, so that a scan is seen face-on.

    Display x = largest-variance axis (right), z = second (up), y = smallest (depth, the 3D
    camera looks along it); ``view="top"`` draws (x, z). Right-handed; the same map for all panels.
    """

    def __init__(self, ref: np.ndarray):
        self.centre = ref.mean(0)
        cov = np.cov((ref - self.centre).T) if len(ref) > 3 else np.eye(3)
        _, vecs = np.linalg.eigh(cov)  # ascending variance
        e1, e2, e3 = vecs[:, 2], vecs[:, 1], vecs[:, 0]
        rot = np.stack([e1, e3, e2])  # rows: display x, y, z
        if np.linalg.det(rot) < 0:
            rot[1] *= -1
        self.rot = rot

    def __call__(self, pts: np.ndarray) -> np.ndarray:
        return (pts - self.centre) @ self.rot.T


def render_registration(
    path: PathLike,
    src,
    ref,
    transform,
    *,
    gt_transform=None,
    src_corr=None,
    ref_corr=None,
    corr_scores=None,
    src_overlap_points=None,
    src_overlap=None,
    ref_overlap_points=None,
    ref_overlap=None,
    inlier_radius: float | None = None,
    title: str | None = None,
    view: str = "3d",
    max_points: int = 3000,
    max_lines: int = 150,
    seed: int = 0,
    dpi: int = 110,
    overwrite: bool = True,
) -> Path:
    """Write a 4-panel PNG of one registration.

    Args:
        path: ``.png`` destination.
        src: ``(N, 3)`` source cloud, ref: ``(M, 3)`` reference cloud (array or tensor, any float).
        transform: ``(4, 4)`` estimate, source -> reference.
        gt_transform: ``(4, 4)`` ground truth, optional: correspondences are then coloured
            inlier/outlier and the title reports RRE/RTE.
        src_corr, ref_corr: ``(K, 3)`` corresponding points (source frame / reference frame).
        corr_scores: ``(K,)`` confidences, used to colour lines without GT and to pick the lines
            drawn (highest first).
        src_overlap_points, src_overlap: ``(b, 3)`` points (e.g. superpoints) and ``(b,)`` scores in
            [0, 1] of the predicted overlap of the source; same for the reference.
        inlier_radius: residual threshold for inliers (default: 2 % of the reference's extent).
        view: ``"3d"`` or ``"top"`` (x-y projection).
        max_points, max_lines: subsampling caps (speed and legibility).
        overwrite: replace an existing file (False raises ``FileExistsError``).

    Returns:
        The written path.
    Raises:
        MissingExtraError: matplotlib is not installed (``pip install "oaaformer[viz]"``).
    """
    from oaaformer.errors import require_extra

    matplotlib = require_extra("matplotlib", "render_registration (--viz figures)")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    path = Path(path)
    if path.suffix.lower() != ".png":
        raise ValueError(f"render_registration: path must end in .png, got {str(path)!r}")
    if path.exists() and not overwrite:
        raise FileExistsError(f"render_registration: {str(path)!r} exists; pass overwrite=True (CLI: --force)")
    if view not in ("3d", "top"):
        raise ValueError(f"render_registration: view must be '3d' or 'top', got {view!r}")
    src, ref, T = _np(src), _np(ref), _np(transform)
    for name, arr in (("src", src), ("ref", ref)):
        if arr is None or arr.ndim != 2 or arr.shape[1] != 3 or len(arr) == 0:
            raise ValueError(
                f"render_registration: {name} must be a non-empty (N, 3) array, "
                f"got {None if arr is None else arr.shape}"
            )
    if T is None or T.shape != (4, 4):
        raise ValueError(f"render_registration: transform must be (4, 4), got {None if T is None else T.shape}")
    T_gt = _np(gt_transform)
    rng = np.random.default_rng(seed)
    s_idx, r_idx = _subsample(len(src), max_points, rng), _subsample(len(ref), max_points, rng)
    src_s, ref_s = src[s_idx], ref[r_idx]
    extent = float(np.ptp(ref, axis=0).max()) or 1.0
    radius = inlier_radius if inlier_radius is not None else 0.02 * extent
    size = max(0.3, min(4.0, 6000.0 / max_points))

    disp = _Display(ref)
    # correspondences and overlap in world coordinates first (inlier test), then to display
    src_c, ref_c, scores = _np(src_corr), _np(ref_corr), _np(corr_scores)
    if src_c is not None and ref_c is not None and src_c.shape != ref_c.shape:
        raise ValueError(f"render_registration: src_corr {src_c.shape} and ref_corr {ref_c.shape} differ")
    overlaps = []
    for side, pts, val in (("ref", ref_overlap_points, ref_overlap), ("src", src_overlap_points, src_overlap)):
        pts, val = _np(pts), _np(val)
        if pts is None or val is None or len(pts) == 0:
            continue
        if len(pts) != len(val):
            raise ValueError(
                f"render_registration: {side}_overlap_points and {side}_overlap differ in "
                f"length ({len(pts)} vs {len(val)})"
            )
        overlaps.append((side, pts, np.clip(val, 0, 1)))

    # Source shown in its own frame but placed beside the reference: its display copy is
    # rotated with the reference's frame too, then shifted (panels b, c).
    ref_d, src_d = disp(ref_s), disp(src_s)
    off = _side_by_side_offset(ref_d, src_d)

    fig = Figure(figsize=(20, 5.2), dpi=dpi)
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(1, 4, width_ratios=[1, 1.5, 1.5, 1])
    # (a) input
    a = _Canvas(fig, grid[0, 0], view, "(a) input")
    a.scatter(ref_d, REF_COLOR, size=size)
    a.scatter(src_d, SRC_COLOR, size=size)
    a.finish()

    # (b) predicted overlap as a colour map over the (grey) clouds
    b = _Canvas(fig, grid[0, 1], view, "(b) predicted overlap" if overlaps else "(b) predicted overlap (not given)")
    b.scatter(ref_d, "#c8c8c8", size=size * 0.5, alpha=0.35)
    b.scatter(src_d + off, "#c8c8c8", size=size * 0.5, alpha=0.35)
    sm = None
    for side, pts, val in overlaps:
        shown = disp(pts) + (off if side == "src" else 0.0)
        sm = b.scatter(shown, values=val, cmap="plasma", size=max(5.0, 4 * size), alpha=1.0)
    if sm is not None:
        fig.colorbar(
            sm,
            ax=b.ax,
            orientation="horizontal",
            shrink=0.5,
            pad=0.0,
            aspect=30,
            label="predicted overlap score (left: reference, right: source)",
        )
    b.finish()

    # (c) correspondences
    c = _Canvas(fig, grid[0, 2], view, "(c) correspondences")
    c.scatter(ref_d, REF_COLOR, size=size * 0.8, alpha=0.5)
    c.scatter(src_d + off, SRC_COLOR, size=size * 0.8, alpha=0.5)
    caption = "(c) correspondences (not given)"
    if src_c is not None and ref_c is not None and len(src_c):
        k = len(src_c)
        inlier = None
        if T_gt is not None:
            inlier = np.linalg.norm(_apply(T_gt, src_c) - ref_c, axis=1) < radius
            caption = f"(c) {k} correspondences, inlier ratio {inlier.mean():.1%}"
        else:
            caption = f"(c) {k} correspondences (colour: confidence)"
        has_scores = scores is not None and len(scores) == k
        order = np.argsort(-scores, kind="stable") if has_scores else rng.permutation(k)
        pick = order[:max_lines]
        if inlier is not None:
            colors = np.where(
                inlier[pick, None],
                np.array([matplotlib.colors.to_rgba(INLIER_COLOR)]),
                np.array([matplotlib.colors.to_rgba(OUTLIER_COLOR)]),
            )
        elif has_scores:
            sc = scores[pick]
            colors = matplotlib.colormaps["viridis"]((sc - sc.min()) / max(np.ptp(sc), 1e-12))
        else:
            colors = np.tile(np.array([[0.3, 0.3, 0.3, 1.0]]), (len(pick), 1))
        a_pts, b_pts = disp(ref_c[pick]), disp(src_c[pick]) + off
        c.lines(a_pts, b_pts, colors)
        c.scatter(a_pts, "k", size=2.0)
        c.scatter(b_pts, "k", size=2.0)
    c.ax.set_title(caption, fontsize=10)
    c.finish()

    # (d) registration result
    d_title = "(d) registration"
    if T_gt is not None:
        R_err = T[:3, :3].T @ T_gt[:3, :3]
        rre = float(np.degrees(np.arccos(np.clip((np.trace(R_err) - 1) / 2, -1, 1))))
        rte = float(np.linalg.norm(T[:3, 3] - T_gt[:3, 3]))
        d_title += f": RRE {rre:.2f}°, RTE {rte:.3g}"
    d = _Canvas(fig, grid[0, 3], view, d_title)
    d.scatter(ref_d, REF_COLOR, size=size)
    d.scatter(disp(_apply(T, src_s)), SRC_COLOR, size=size)
    d.finish()

    handles = [
        matplotlib.lines.Line2D([], [], marker="o", ls="", color=REF_COLOR, label="reference"),
        matplotlib.lines.Line2D([], [], marker="o", ls="", color=SRC_COLOR, label="source"),
    ]
    if T_gt is not None and src_c is not None:
        handles += [
            matplotlib.lines.Line2D([], [], color=INLIER_COLOR, label="inlier"),
            matplotlib.lines.Line2D([], [], color=OUTLIER_COLOR, label="outlier"),
        ]
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=9, frameon=False)
    if title:
        fig.suptitle(title, fontsize=12)
    fig.subplots_adjust(left=0.01, right=0.99, bottom=0.08, top=0.86 if title else 0.92, wspace=0.05)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp.png")
    try:
        fig.savefig(tmp, format="png", dpi=dpi)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def render_result(path: PathLike, result, src=None, ref=None, *, gt_transform=None, title=None, **kwargs) -> Path:
    """:func:`render_registration` from an :func:`oaaformer.register` result.

    ``src``/``ref`` default to the (preprocessed) clouds the result keeps; correspondences and
    predicted overlap come from the result.
    """
    src = result.src_points if src is None else src
    ref = result.ref_points if ref is None else ref
    return render_registration(
        path,
        src,
        ref,
        result.transform,
        gt_transform=gt_transform,
        src_corr=result.src_corr_points,
        ref_corr=result.ref_corr_points,
        corr_scores=result.corr_scores,
        src_overlap_points=result.src_overlap_points,
        src_overlap=result.src_overlap,
        ref_overlap_points=result.ref_overlap_points,
        ref_overlap=result.ref_overlap,
        title=title,
        **kwargs,
    )


def is_png(path: PathLike) -> bool:
    """True if ``path`` starts with the PNG signature."""
    with open(path, "rb") as fh:
        return fh.read(8) == b"\x89PNG\r\n\x1a\n"


__all__: Sequence[str] = ("render_registration", "render_result", "is_png")

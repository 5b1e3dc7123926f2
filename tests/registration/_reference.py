"""Independent numpy float64 references for the pose estimators.

They follow the estimators' definitions (FSR: paper Section 3.4 with the choices of
docs/design.md, Design decisions; GeoTransformer's LGR and weighted SVD) line by line with plain
loops/broadcasting and share no code with the package. Where the C++ core computes in float32 on
purpose (the spatial compatibility M and the hypothesis residuals of FSR), the reference evaluates
the same float32 expression in the same operation order, which numpy does exactly (IEEE, no fused multiply-add).
"""

from __future__ import annotations

import math

import numpy as np


def weighted_svd_ref(src, ref, w=None, eps=1e-5):
    """Weighted Kabsch -> (T (4,4), ok)."""
    src = np.asarray(src, np.float64)
    ref = np.asarray(ref, np.float64)
    n = len(src)
    w = np.ones(n) if w is None else np.asarray(w, np.float64).copy()
    w[w < 0] = 0.0
    T = np.eye(4)
    if n < 3 or w.sum() < 1e-8 or (w > 0).sum() < 3:
        return T, False
    wn = w / (w.sum() + eps)
    p = (wn[:, None] * src).sum(0)
    q = (wn[:, None] * ref).sum(0)
    H = ((src - p) * wn[:, None]).T @ (ref - q)
    U, S, Vt = np.linalg.svd(H)
    if not S[1] > 1e-9 * S[0]:
        return T, False
    V = Vt.T
    d = np.linalg.det(V @ U.T)
    R = V @ np.diag([1.0, 1.0, -1.0 if d < 0 else 1.0]) @ U.T
    T[:3, :3] = R
    T[:3, 3] = q - R @ p
    return T, True


def power_iteration_ref(A, max_iters=10, tol=1e-6):
    """Power iteration from the uniform vector (the uniform vector when ``A v`` vanishes)."""
    n = A.shape[0]
    v = np.full(n, 1.0 / math.sqrt(n))
    for _ in range(max_iters):
        y = A @ v
        nrm = np.linalg.norm(y)
        if nrm < 1e-12:
            return v
        vn = y / (nrm + 1e-6)
        done = np.abs(vn - v).max() < tol
        v = vn
        if done:
            break
    return v


def compat_f32(P, Q, dc):
    """Spatial compatibility M (float32, the core's operation order), M_ii = 0."""
    P = P.astype(np.float32)
    Q = Q.astype(np.float32)
    inv = np.float32(1.0 / (dc * dc))

    def dist(X):
        d = X[:, None, :] - X[None, :, :]
        return np.sqrt((d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1]) + d[..., 2] * d[..., 2])

    e = dist(P) - dist(Q)
    M = np.float32(1.0) - (e * e) * inv
    M = np.maximum(M, np.float32(0.0))
    np.fill_diagonal(M, 0.0)
    return M


def inliers_f32(T, P, Q, tau):
    """The core's float32 hypothesis residual test."""
    R = T[:3, :3].astype(np.float32)
    t = T[:3, 3].astype(np.float32)
    P = P.astype(np.float32)
    Q = Q.astype(np.float32)
    r = [(((R[i, 0] * P[:, 0] + R[i, 1] * P[:, 1]) + R[i, 2] * P[:, 2]) + t[i]) - Q[:, i] for i in range(3)]
    return ((r[0] * r[0] + r[1] * r[1]) + r[2] * r[2]) < np.float32(tau * tau)


def fsr_ref(src, ref, z, fs=None, fr=None, tau=0.1, k=20, seed_ratio=0.3, sigma_s=10.0, refine_steps=5):
    """FSR with CM = feature term x length term, knn_space=compat,
    seed_score=eig_conf, N <= spectral_max (exact spectral step). Returns a dict."""
    src = np.asarray(src, np.float64)
    ref = np.asarray(ref, np.float64)
    z = np.asarray(z, np.float64) / np.max(z)
    N = len(src)
    dc = R_nms = tau
    M = compat_f32(src, ref, dc)
    v = power_iteration_ref(M.astype(np.float64))
    s = v * z
    # radius NMS on source points
    D2 = ((src[:, None, :] - src[None, :, :]) ** 2).sum(-1)
    maxima = [i for i in range(N) if not any(s[j] > s[i] for j in range(N) if j != i and D2[i, j] < R_nms**2)]
    maxima.sort(key=lambda i: (-s[i], i))
    seeds = maxima[: max(1, math.ceil(seed_ratio * N - 1e-9))]
    k = min(k, N)
    fd = None if fs is None else ((fs.astype(np.float64) - fr.astype(np.float64)) ** 2).sum(1)
    hyps, sets, weights = [], [], []
    for sd in seeds:
        row = M[sd].astype(np.float64)
        row[sd] = np.inf
        cs = sorted(range(N), key=lambda j: (-row[j], -z[j], j))[:k]
        if fd is not None:
            d = fd[cs]
            D = np.ones(k) if d.max() < 1e-12 else 1.0 - d / d.max()
            D = 1.0 / (1.0 + np.exp(-(D - D.mean()) * sigma_s))
            F = np.minimum(D[:, None], D[None, :])
        else:
            F = np.ones((k, k))
        dp = np.linalg.norm(src[cs][:, None] - src[cs][None], axis=-1)
        dq = np.linalg.norm(ref[cs][:, None] - ref[cs][None], axis=-1)
        L = np.maximum(0.0, 1.0 - (dp - dq) ** 2 / dc**2)
        np.fill_diagonal(L, 1.0)
        ev = np.abs(power_iteration_ref(F * L))
        w = ev / ev.max()
        T, ok = weighted_svd_ref(src[cs], ref[cs], w)
        hyps.append((T, ok))
        sets.append(cs)
        weights.append(w)
    counts = [int(inliers_f32(T, src, ref, tau).sum()) if ok else -1 for T, ok in hyps]
    best = None
    best_key = None
    for i, (T, ok) in enumerate(hyps):
        if not ok:
            continue
        key = (counts[i], z[inliers_f32(T, src, ref, tau)].sum())
        if best_key is None or key > best_key:
            best, best_key = i, key
    T = hyps[best][0]
    mask = np.linalg.norm(src @ T[:3, :3].T + T[:3, 3] - ref, axis=1) < tau
    for _ in range(refine_steps):
        Tn, ok = weighted_svd_ref(src, ref, z * mask)
        if not ok:
            break
        T = Tn
        new = np.linalg.norm(src @ T[:3, :3].T + T[:3, 3] - ref, axis=1) < tau
        if (new == mask).all():
            break
        mask = new
    return dict(transform=T, seeds=seeds, sets=sets, weights=weights, counts=counts, best=best, spectral=v)


def lgr_ref(ref, src, scores, patch, tau=0.1, refine_steps=5, min_local=3):
    """LGR with plain loops over the patches."""
    best_T, best_count = None, -1
    for pid in np.unique(patch):
        idx = np.flatnonzero(patch == pid)
        if len(idx) < min_local:
            continue
        T, ok = weighted_svd_ref(src[idx], ref[idx], scores[idx])
        if not ok:
            continue
        c = int((np.linalg.norm(src @ T[:3, :3].T + T[:3, 3] - ref, axis=1) < tau).sum())
        if c > best_count:
            best_T, best_count = T, c
    if best_T is None:
        best_T, _ = weighted_svd_ref(src, ref, scores)
    T = best_T
    for _ in range(refine_steps):
        mask = np.linalg.norm(src @ T[:3, :3].T + T[:3, 3] - ref, axis=1) < tau
        Tn, ok = weighted_svd_ref(src, ref, scores * mask)
        if not ok:
            break
        T = Tn
    return T

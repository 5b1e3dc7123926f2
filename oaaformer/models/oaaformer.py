"""The OAAFormer network (paper Section 3, stages S1-S5), with every module switchable.

``cfg.model`` switches (the paper's ablations; all off = the GeoTransformer baseline):

* ``soft_matching``: SMM (paper Section 3.2) for the coarse matches, else GeoTr's dual-normalised
  top-k;
* ``overlap_detection``: an overlap head after the coarse transformer (``overlap_head``:
  ``odm``, paper Eqs. 1-4, or ``mlp`` "MLP-directly"); off: ``H_o = H``, no overlap filter, no ``L_o``;
* ``linear_transformer``: the LTM (paper Section 3.3) on the fine points of the selected region, with
  ``position_embedding`` ``rope | absolute | none``; off: backbone fine features go to the hard matching.

Batches follow the batch contract of docs/design.md (stacked ``[ref_1..ref_B, src_1..src_B]``). The
backbone runs once on the whole stack (GroupNorm statistics per pair); everything after it runs
per pair. Ground truth is read only when ``compute_gt`` (default: training) and is never used by
the estimate; at training time the fine stage runs on sampled GT coarse matches.
"""

from __future__ import annotations

import contextlib
import time
from typing import Any

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from ..modules.coarse_matching import dual_topk_matching, soft_matching
from ..modules.geotransformer import GeometricTransformer
from ..modules.ground_truth import overlap_labels, sample_gt_matches, superpoint_overlaps
from ..modules.kpconv import KPConv, KPConvFPN
from ..modules.overlap import build_overlap_head
from ..modules.partition import gather_rows, point_to_node_partition
from ..modules.precision import float32_region  # geometry, GT, matching and poses stay float32

_BATCH_LISTS = ("points", "lengths", "neighbors", "subsampling", "upsampling")


class OAAFormer(nn.Module):
    """Args:
    cfg: a :class:`oaaformer.config.Config` (``model``, ``backbone``, ``coarse``, ``overlap``,
        ``coarse_matching``, ``fine``, ``point_matching``, ``pose``, ``data.matching_radius``).
    """

    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg
        sw, bb, co, fi = cfg.model, cfg.backbone, cfg.coarse, cfg.fine
        if sw.overlap_head not in ("odm", "mlp"):
            raise ValueError(f"OAAFormer: cfg.model.overlap_head must be 'odm' or 'mlp', got {sw.overlap_head!r}")
        if sw.position_embedding not in ("rope", "absolute", "none"):
            raise ValueError(
                f"OAAFormer: cfg.model.position_embedding must be rope|absolute|none, got {sw.position_embedding!r}"
            )
        if fi.region_source not in ("union", "gt", "pred"):
            raise ValueError(f"OAAFormer: cfg.fine.region_source must be union|gt|pred, got {fi.region_source!r}")
        self.backbone = KPConvFPN(
            bb.num_stages,
            bb.input_dim,
            bb.init_dim,
            bb.output_dim,
            bb.kernel_size,
            bb.init_radius,
            bb.init_sigma,
            bb.group_norm,
            fi.fine_level,
        )
        if bb.kernel_points not in ("fixed", "stored"):
            raise ValueError(
                f"OAAFormer: cfg.backbone.kernel_points must be 'fixed' or 'stored', got {bb.kernel_points!r}"
            )
        if bb.kernel_points == "stored":  # the weights carry their kernel points (imported GeoTransformer)
            for m in self.backbone.modules():
                if isinstance(m, KPConv):
                    m.store_kernel_points()
        if self.backbone.coarse_dim != co.input_dim:
            raise ValueError(
                f"OAAFormer: cfg.coarse.input_dim must equal the backbone's coarse width "
                f"init_dim * 2**num_stages = {self.backbone.coarse_dim}, got {co.input_dim}"
            )
        self.transformer = GeometricTransformer(
            co.input_dim,
            co.output_dim,
            co.hidden_dim,
            co.num_heads,
            co.blocks,
            co.sigma_d,
            co.sigma_a,
            co.angle_k,
            co.reduction_a,
            cache_elements=co.embedding_cache_elements,
            embedding_table=co.embedding_table,
            embedding_table_tol=co.embedding_table_tol,
            scratch_elements=co.embedding_scratch_elements,
        )
        self.overlap_head = (
            build_overlap_head(sw.overlap_head, co.output_dim, co.num_heads, cfg.overlap.logit_scale)
            if sw.overlap_detection
            else None
        )
        self.ltm = None
        if sw.linear_transformer:
            from ..modules.fine import LinearTransformer

            if fi.hidden_dim != bb.output_dim:
                raise ValueError(
                    f"OAAFormer: cfg.fine.hidden_dim must equal cfg.backbone.output_dim "
                    f"({bb.output_dim}) when the LTM is on, got {fi.hidden_dim}"
                )
            self.ltm = LinearTransformer.from_config(cfg)
        from ..modules.matching import LearnableLogOptimalTransport

        self.optimal_transport = LearnableLogOptimalTransport(cfg.point_matching.num_iterations)
        # Benchmarks set profile_stages = True: stage_stats then holds, per stage (backbone,
        # coarse, fine, estimator), the wall and process CPU time (s, summed over pairs), the (start, end)
        # perf_counter intervals and on CUDA the peak allocated bytes during that stage.
        self.profile_stages = False
        self.stage_stats: dict[str, dict[str, float]] = {}

    @contextlib.contextmanager
    def _stage(self, name: str):
        if not self.profile_stages:
            yield
            return
        dev = self._device()
        cuda = dev.type == "cuda"
        if cuda:
            torch.cuda.synchronize(dev)
            torch.cuda.reset_peak_memory_stats(dev)
        t0, c0 = time.perf_counter(), time.process_time()
        yield
        if cuda:
            torch.cuda.synchronize(dev)
        t1 = time.perf_counter()
        st = self.stage_stats.setdefault(name, {"time_s": 0.0, "cpu_s": 0.0, "peak_bytes": 0.0, "intervals": []})
        st["time_s"] += t1 - t0
        st["cpu_s"] += time.process_time() - c0
        st["intervals"].append((t0, t1))
        if cuda:
            st["peak_bytes"] = max(st["peak_bytes"], float(torch.cuda.max_memory_allocated(dev)))

    # ------------------------------------------------------------------ batch handling
    def _device(self) -> torch.device:
        return next(self.parameters()).device

    def _to_device(self, batch: dict[str, Any]) -> dict[str, Any]:
        dev = self._device()
        out = dict(batch)
        for key in _BATCH_LISTS:
            if key not in batch:
                raise ValueError(
                    f"OAAFormer.forward: batch is missing {key!r} (see the batch contract in docs/design.md)"
                )
            out[key] = [t.to(dev, non_blocking=True) for t in batch[key]]
        out["features"] = batch["features"].to(dev, non_blocking=True)
        if "transform" in batch and batch["transform"] is not None:
            out["transform"] = batch["transform"].to(dev, non_blocking=True)
        return out

    @staticmethod
    def _segments(lengths: torch.Tensor, num_pairs: int) -> torch.Tensor | None:
        if num_pairs == 1:
            return None
        ids = torch.arange(lengths.numel(), device=lengths.device) % num_pairs
        return torch.repeat_interleave(ids, lengths)

    def forward(
        self,
        batch: dict[str, Any],
        compute_gt: bool | None = None,
        estimate: bool | None = None,
        method: str | None = None,
    ) -> dict[str, Any]:
        """Run the network on a collated batch.

        Args:
            batch: the ``collate`` output (moved to the model's device here).
            compute_gt: compute GT targets (needs ``batch["transform"]``); default ``self.training``.
            estimate: run the pose estimator; default ``not self.training``.
            method: estimator ``lgr | fsr | svd | ransac``; default ``cfg.pose.method``.

        Returns:
            B == 1: one pair's dict (docs/design.md, "Model output contract");
            B > 1: ``{"pairs": [dict, ...], "transform": (B, 4, 4)`` (when estimated), ``"batch_size"``}.
        """
        compute_gt = self.training if compute_gt is None else bool(compute_gt)
        estimate = (not self.training) if estimate is None else bool(estimate)
        num_pairs = int(batch["batch_size"])
        if compute_gt and batch.get("transform") is None:
            raise ValueError(
                "OAAFormer.forward: batch['transform'] is required to compute GT "
                "targets (training mode or compute_gt=True)"
            )
        batch = self._to_device(batch)
        num_levels = self.cfg.backbone.num_stages
        for key in ("points", "lengths", "neighbors"):
            if len(batch[key]) < num_levels:
                raise ValueError(
                    f"OAAFormer.forward: batch[{key!r}] has {len(batch[key])} levels, the config "
                    f"needs {num_levels} (cfg.backbone.num_stages)"
                )
        for lv, ln in enumerate(batch["lengths"][:num_levels]):
            if ln.numel() != 2 * num_pairs:
                raise ValueError(
                    f"OAAFormer.forward: batch['lengths'][{lv}] must have 2B = {2 * num_pairs} "
                    f"entries, got {ln.numel()}"
                )
        segs = [self._segments(batch["lengths"][lv], num_pairs) for lv in range(num_levels)]
        with self._stage("backbone"):
            feats_c, feats_f = self.backbone(
                batch["features"],
                batch["points"],
                batch["neighbors"],
                batch["subsampling"],
                batch["upsampling"],
                segs,
                num_pairs,
            )
        lc, lf = num_levels - 1, self.cfg.fine.fine_level - 1
        pts_c, pts_f = batch["points"][lc], batch["points"][lf]
        off_c = torch.cumsum(batch["lengths"][lc], 0).tolist()
        off_f = torch.cumsum(batch["lengths"][lf], 0).tolist()

        def span(off, i):
            return (off[i - 1] if i > 0 else 0), off[i]

        ref_c = [span(off_c, b) for b in range(num_pairs)]
        src_c = [span(off_c, num_pairs + b) for b in range(num_pairs)]
        with self._stage("coarse"):  # coarse transformer and overlap head for all pairs at once
            coarse_feats = self.transformer.forward_pairs(
                [pts_c[r0:r1] for r0, r1 in ref_c],
                [pts_c[s0:s1] for s0, s1 in src_c],
                [feats_c[r0:r1] for r0, r1 in ref_c],
                [feats_c[s0:s1] for s0, s1 in src_c],
            )
            if self.overlap_head is not None:
                coarse_feats = self.overlap_head.forward_pairs(
                    [h[0] for h in coarse_feats], [h[1] for h in coarse_feats]
                )
        fronts = []
        for b in range(num_pairs):
            (rc0, rc1), (sc0, sc1) = ref_c[b], src_c[b]
            (rf0, rf1), (sf0, sf1) = span(off_f, b), span(off_f, num_pairs + b)
            transform = batch["transform"][b] if compute_gt else None
            fronts.append(
                self._pair_until_regions(
                    pts_c[rc0:rc1],
                    pts_c[sc0:sc1],
                    coarse_feats[b],
                    pts_f[rf0:rf1],
                    pts_f[sf0:sf1],
                    feats_f[rf0:rf1],
                    feats_f[sf0:sf1],
                    transform,
                )
            )
        with self._stage("fine"):
            self._batched_ltm(fronts)
            fronts = [(out, self._fine_patches(out, ctx)) for out, ctx in fronts]
            scores = self._batched_transport(fronts)
        pairs = [self._pair_after_transport(front, s, estimate, method) for front, s in zip(fronts, scores)]
        if num_pairs == 1:
            out = pairs[0]
        else:
            out = {"pairs": pairs}
            if estimate:
                out["transform"] = torch.stack([p["transform"] for p in pairs])
        out["batch_size"] = num_pairs
        return out

    # ------------------------------------------------------------------ one pair
    def _pair_until_regions(
        self,
        ref_points_c,
        src_points_c,
        coarse_feats,
        ref_points_f,
        src_points_f,
        ref_feats_f,
        src_feats_f,
        transform: torch.Tensor | None,
    ):
        """Partition to fine regions of one pair, given its coarse transformer output ``coarse_feats = (H^Q, H^P)``:
        ``(out, ctx)``; ``ctx`` carries what the fine level needs (partitions, GT, overlap scores,
        fine features, the fine matches and, with the LTM, the region point indices)."""
        out: dict[str, Any] = {
            "ref_points_c": ref_points_c,
            "src_points_c": src_points_c,
            "ref_points_f": ref_points_f,
            "src_points_f": src_points_f,
        }
        with self._stage("coarse"):
            ref_part, src_part, gt, ref_o, src_o = self._coarse_stage(
                out, None, None, transform, coarse_feats=coarse_feats
            )
        with self._stage("fine"):
            ctx = self._fine_regions(out, ref_part, src_part, gt, ref_o, src_o, ref_feats_f, src_feats_f)
        return out, ctx

    def _batched_ltm(self, fronts) -> None:
        """The LTM for every pair of the batch at once (one padded batch, see ``LinearTransformer.forward_pairs``)."""
        if self.ltm is None:
            return
        ctxs = [ctx for _, ctx in fronts]
        feats = self.ltm.forward_pairs(
            [c["ref_feats_f"][c["ref_region"]] for c in ctxs],
            [c["src_feats_f"][c["src_region"]] for c in ctxs],
            [out["ref_points_f"][c["ref_region"]] for out, c in fronts],
            [out["src_points_f"][c["src_region"]] for out, c in fronts],
        )
        for c, (ref_region_feats, src_region_feats) in zip(ctxs, feats):
            c.update(ref_region_feats=ref_region_feats, src_region_feats=src_region_feats)

    def _batched_transport(self, fronts) -> list[torch.Tensor]:
        """The Sinkhorn for every pair of the batch in one call: patch pairs are independent, so
        stacking them along the patch axis (padded to the batch's largest patch width, pads
        masked: they carry no mass) gives each pair's result unchanged while a batch of B pairs
        launches the 100 iterations once instead of B times (GPU training is bound by kernel
        launches). Returns each pair's ``(M_i, K_i+1, L_i+1)`` log-assignment."""
        from ..modules.matching import patch_similarity

        pbs = [pending["patches"] for _, pending in fronts]
        sims = [patch_similarity(pb.ref_feats, pb.src_feats) for pb in pbs]
        if len(pbs) == 1:
            return [self.optimal_transport(sims[0], pbs[0].ref_masks, pbs[0].src_masks)]
        K = max(s.shape[1] for s in sims)
        L = max(s.shape[2] for s in sims)
        scores = self.optimal_transport(
            torch.cat([F.pad(s, (0, L - s.shape[2], 0, K - s.shape[1])) for s in sims]),
            torch.cat([F.pad(pb.ref_masks, (0, K - pb.ref_masks.shape[1])) for pb in pbs]),
            torch.cat([F.pad(pb.src_masks, (0, L - pb.src_masks.shape[1])) for pb in pbs]),
        )
        return [
            _drop_padding(part, s.shape[1], s.shape[2])
            for part, s in zip(torch.split(scores, [s.shape[0] for s in sims]), sims)
        ]

    def _pair_after_transport(
        self, front, matching_scores: torch.Tensor, estimate: bool, method: str | None = None
    ) -> dict[str, Any]:
        out, pending = front
        with self._stage("fine"):
            self._hard_matching(out, pending, matching_scores)
        ref_points_c = out["ref_points_c"]
        if estimate:  # pose (never reads the GT)
            with self._stage("estimator"):
                result = self.estimate(out, method)
            out["transform"] = torch.tensor(np.array(result.transform), dtype=torch.float32, device=ref_points_c.device)
            out["registration"] = result
        return out

    def _coarse_stage(self, out, ref_feats_c, src_feats_c, transform, coarse_feats=None):
        """Partition, GT (when asked), coarse transformer and overlap head (unless their
        output is given: ``coarse_feats = (H^Q, H^P)``, with the overlap head
        ``(H_o^Q, H_o^P, O^Q, O^P)``), coarse matching."""
        cfg = self.cfg
        cm, ov = cfg.coarse_matching, cfg.overlap
        ref_points_c, src_points_c = out["ref_points_c"], out["src_points_c"]
        ref_points_f, src_points_f = out["ref_points_f"], out["src_points_f"]
        dev = ref_points_c.device
        # point-to-node partition
        ref_part = point_to_node_partition(ref_points_f, ref_points_c, cm.num_points_in_patch)
        src_part = point_to_node_partition(src_points_f, src_points_c, cm.num_points_in_patch)
        out.update(
            ref_node_masks=ref_part.node_masks,
            src_node_masks=src_part.node_masks,
            ref_patch_idx=ref_part.patch_idx,
            src_patch_idx=src_part.patch_idx,
            ref_patch_mask=ref_part.patch_mask,
            src_patch_mask=src_part.patch_mask,
        )
        # ground truth (only when asked; never used by the estimate)
        gt = None
        if transform is not None:
            with float32_region(dev):
                gt = superpoint_overlaps(
                    ref_points_c,
                    src_points_c,
                    gather_rows(ref_points_f, ref_part.patch_idx),
                    gather_rows(src_points_f, src_part.patch_idx),
                    ref_part.patch_mask,
                    src_part.patch_mask,
                    transform.float(),
                    cfg.data.matching_radius,
                )
            ref_lab, src_lab = overlap_labels(gt, ref_points_c.shape[0], src_points_c.shape[0], ov.label_overlap)
            out.update(
                gt_node_corr_indices=gt.indices,
                gt_node_corr_overlaps=gt.overlaps,
                ref_overlap_labels=ref_lab,
                src_overlap_labels=src_lab,
            )
        # coarse transformer, overlap head
        if coarse_feats is None:
            coarse_feats = self.transformer(ref_points_c, src_points_c, ref_feats_c, src_feats_c)
            if self.overlap_head is not None:
                coarse_feats = self.overlap_head(*coarse_feats)
        ref_h, src_h = coarse_feats[:2]
        ref_o = src_o = None
        if self.overlap_head is not None:
            ref_o, src_o = coarse_feats[2].float(), coarse_feats[3].float()
            ref_overlap, src_overlap = ref_o, src_o
        else:  # no prediction: every superpoint counts as overlapping
            ref_overlap, src_overlap = ref_h.new_ones(ref_h.shape[0]).float(), src_h.new_ones(src_h.shape[0]).float()
        ref_hn, src_hn = F.normalize(ref_h.float(), p=2, dim=1), F.normalize(src_h.float(), p=2, dim=1)
        out.update(ref_feats_c=ref_hn, src_feats_c=src_hn, ref_overlap=ref_overlap, src_overlap=src_overlap)
        # coarse matching (no gradient)
        with torch.no_grad(), float32_region(dev):
            o_q = None if ref_o is None else ref_o.detach()
            o_p = None if src_o is None else src_o.detach()
            if cfg.model.soft_matching:
                coarse = soft_matching(
                    ref_hn.detach(),
                    src_hn.detach(),
                    ref_points_c,
                    src_points_c,
                    ref_part.node_masks,
                    src_part.node_masks,
                    o_q,
                    o_p,
                    tau=cm.tau,
                    theta_m=cm.theta_m,
                    k_s=cm.k_s,
                    theta_o=ov.theta_o,
                    max_coarse=cm.max_coarse,
                    fallback_k=cm.num_correspondences,
                )
            else:
                coarse = dual_topk_matching(
                    ref_hn.detach(),
                    src_hn.detach(),
                    ref_part.node_masks,
                    src_part.node_masks,
                    cm.num_correspondences,
                    o_q,
                    o_p,
                    ov.theta_o,
                )
        out.update(
            coarse_matches=coarse.matches,
            coarse_scores=coarse.scores,
            coarse_fallback=coarse.fallback,
            num_coarse_raw=coarse.num_raw,
        )
        return ref_part, src_part, gt, ref_o, src_o

    def _fine_level(self, out, ref_part, src_part, gt, ref_o, src_o, ref_feats_f, src_feats_f) -> None:
        """Fine stage, optimal transport and hard matching of one pair (benchmarks use it)."""
        pending = self._fine_stage(out, ref_part, src_part, gt, ref_o, src_o, ref_feats_f, src_feats_f)
        self._hard_matching(out, pending, self._batched_transport([(out, pending)])[0])

    def _fine_stage(self, out, ref_part, src_part, gt, ref_o, src_o, ref_feats_f, src_feats_f):
        """Fine stage of one pair up to the transport: (training: sampled GT matches), region + LTM, patches."""
        ctx = self._fine_regions(out, ref_part, src_part, gt, ref_o, src_o, ref_feats_f, src_feats_f)
        self._batched_ltm([(out, ctx)])
        return self._fine_patches(out, ctx)

    def _fine_regions(self, out, ref_part, src_part, gt, ref_o, src_o, ref_feats_f, src_feats_f) -> dict[str, Any]:
        """The fine stage's node matches (training: sampled GT matches) and,
        with the LTM, the overlap-region point indices; returns the pair's fine-level context."""
        cfg = self.cfg
        cm, ov = cfg.coarse_matching, cfg.overlap
        if self.training:
            if gt is None:
                raise ValueError("OAAFormer.forward: training needs GT (compute_gt=True)")
            fine_matches = sample_gt_matches(gt, cm.num_targets, cm.overlap_threshold).indices
        else:
            fine_matches = out["coarse_matches"]
        out["fine_matches"] = fine_matches
        ctx: dict[str, Any] = {
            "ref_part": ref_part,
            "src_part": src_part,
            "fine_matches": fine_matches,
            "ref_feats_f": ref_feats_f,
            "src_feats_f": src_feats_f,
            "ref_region": None,
            "src_region": None,
            "ref_region_feats": None,
            "src_region_feats": None,
        }
        if self.ltm is not None:
            from ..modules.fine import select_region

            source = cfg.fine.region_source if self.training else "pred"
            gt_ref = fine_matches[:, 0] if self.training else None
            gt_src = fine_matches[:, 1] if self.training else None
            ref_sel = select_region(
                ref_part.patch_idx,
                ref_part.patch_mask,
                ref_o,
                ov.theta_o,
                gt_nodes=gt_ref,
                matched_nodes=fine_matches[:, 0],
                source=source,
                guard_ratio=cfg.fine.region_guard_ratio,
            )
            src_sel = select_region(
                src_part.patch_idx,
                src_part.patch_mask,
                src_o,
                ov.theta_o,
                gt_nodes=gt_src,
                matched_nodes=fine_matches[:, 1],
                source=source,
                guard_ratio=cfg.fine.region_guard_ratio,
            )
            ctx.update(ref_region=ref_sel.indices, src_region=src_sel.indices)
            out.update(
                ref_region=ref_sel.indices,
                src_region=src_sel.indices,
                region_guard=bool(ref_sel.guard_used or src_sel.guard_used),
            )
        return ctx

    def _fine_patches(self, out, ctx) -> dict[str, Any]:
        """The patches of one pair (the optimal transport runs batched over the pairs:
        _batched_transport); returns the context with its ``patches`` (what the hard matching needs)."""
        from ..modules.matching import gather_patches

        ref_part, src_part = ctx["ref_part"], ctx["src_part"]
        pb = gather_patches(
            ctx["fine_matches"],
            ref_part.patch_idx,
            ref_part.patch_mask,
            src_part.patch_idx,
            src_part.patch_mask,
            out["ref_points_f"],
            out["src_points_f"],
            ctx["ref_feats_f"],
            ctx["src_feats_f"],
            ctx["ref_region"],
            ctx["ref_region_feats"],
            ctx["src_region"],
            ctx["src_region_feats"],
        )
        out.update(
            ref_node_corr_knn_points=pb.ref_points,
            src_node_corr_knn_points=pb.src_points,
            ref_node_corr_knn_masks=pb.ref_masks,
            src_node_corr_knn_masks=pb.src_masks,
        )
        ctx["patches"] = pb
        return ctx

    def _hard_matching(self, out, pending, matching_scores):
        """Correspondences from one pair's Sinkhorn output, with their fine features."""
        from ..modules.matching import extract_correspondences, scatter_region_features

        pb = pending["patches"]
        ref_feats_f, src_feats_f = pending["ref_feats_f"], pending["src_feats_f"]
        ref_region, src_region = pending["ref_region"], pending["src_region"]
        ref_region_feats, src_region_feats = pending["ref_region_feats"], pending["src_region_feats"]
        out["matching_scores"] = matching_scores
        cfg = self.cfg
        pm = cfg.point_matching
        corr = extract_correspondences(
            matching_scores.detach(), pb, topk=pm.topk, threshold=pm.threshold, mutual=pm.mutual
        )
        with torch.no_grad():
            ref_table = scatter_region_features(ref_feats_f, ref_region, ref_region_feats)
            src_table = scatter_region_features(src_feats_f, src_region, src_region_feats)
            ref_corr_feats = F.normalize(ref_table[corr.ref_corr_indices].float(), p=2, dim=1)
            src_corr_feats = F.normalize(src_table[corr.src_corr_indices].float(), p=2, dim=1)
        out.update(
            ref_corr_points=corr.ref_corr_points,
            src_corr_points=corr.src_corr_points,
            corr_scores=corr.corr_scores,
            ref_corr_indices=corr.ref_corr_indices,
            src_corr_indices=corr.src_corr_indices,
            corr_patch=corr.corr_patch,
            ref_corr_feats=ref_corr_feats,
            src_corr_feats=src_corr_feats,
        )

    @torch.no_grad()
    def estimate(self, pair: dict[str, Any], method: str | None = None):
        """Pose of one pair's output dict with ``method`` (default ``cfg.pose.method``:
        lgr | fsr | svd | ransac). Returns the :class:`oaaformer.registration.RegistrationResult`
        (``.transform (4, 4) float64``, inliers, status, time)."""
        from ..registration import estimate_transform

        method = self.cfg.pose.method if method is None else method
        with float32_region(pair["src_corr_points"].device):  # the estimators' SVD/LU have no bf16 kernels
            return estimate_transform(
                method,
                pair["src_corr_points"],
                pair["ref_corr_points"],
                pair["corr_scores"],
                pair["src_corr_feats"],
                pair["ref_corr_feats"],
                pair["corr_patch"],
                self.cfg.pose,
            )


def _drop_padding(scores: torch.Tensor, K: int, L: int) -> torch.Tensor:
    """``(M, K'+1, L'+1)`` log-assignment of patches padded to ``K' >= K``, ``L' >= L`` ->
    ``(M, K+1, L+1)``: the first K rows / L columns and the dustbins (the last row / column)."""
    if scores.shape[1] == K + 1 and scores.shape[2] == L + 1:
        return scores
    rows = torch.cat([scores[:, :K], scores[:, -1:]], dim=1)
    return torch.cat([rows[:, :, :L], rows[:, :, -1:]], dim=2)

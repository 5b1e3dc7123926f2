"""Typed configuration schema. Defaults are the 3DMatch preset; the other
presets in ``oaaformer/presets/*.yaml`` are overlays on these defaults. Where the paper leaves a
value open, the default is the one of docs/design.md, Design decisions. Importing does nothing."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class DataConfig:
    dataset: str = "3dmatch"  # 3dmatch | kitti | modelnet | synthetic | synthetic-scenes
    root: str | None = None
    point_limit: int | None = 30000  # random subset per cloud at train time (None: no limit)
    matching_radius: float = 0.05  # r_m: superpoint-overlap / fine GT radius
    augment_noise: float = 0.005  # uniform noise amplitude (3DMatch: (U-0.5)*0.005)
    augment_rotation: str = "full"  # full | none | modelnet (protocol-specific)
    augment_scale: list[float] | None = None  # KITTI: [0.8, 1.2]
    augment_shift: float = 0.0  # KITTI: 2.0
    units: str = "m"
    # dataset selection (oaaformer.data.build_dataset)
    benchmark: str = "3DMatch"  # 3DMatch | 3DLoMatch (test split of 3dmatch)
    rotated: bool = False  # rotated 3DMatch/3DLoMatch (Haar-uniform rotation per fragment)
    overlap: str = "normal"  # ModelNet / synthetic: normal | lo (ModelLoNet)
    # synthetic training pairs: normal | lo | all (both ranges); None: objects normal (p_keep
    # 0.7: one model serves both settings), scenes all
    train_overlap: str | None = None
    data_dir: str | None = None  # fragments elsewhere than <root>/data (e.g. Predator layout)
    metadata_dir: str | None = None  # metadata elsewhere than <root>/metadata
    seed: int = 0  # base seed of the data augmentation / rotated benchmark
    # synthetic-scenes training only: a folder of real fragments (or a 3dmatch/pairs-style tree)
    # whose overlapping crops replace this fraction of the generated pairs (data.fragment_crops)
    fragment_crops: str | None = None
    fragment_crops_fraction: float = 0.25
    # 3dmatch train/val pairs from fragment poses (oaaformer.data.threedmatch_pairs) instead of the
    # pkl: every pair i < j of these scenes whose overlap exceeds min_overlap. split_file /
    # val_split_file: text files of scene names (one per line) in place of the lists.
    train_scenes: list[str] | None = None
    val_scenes: list[str] | None = None
    split_file: str | None = None
    val_split_file: str | None = None
    min_overlap: float = 0.1  # 3DLoMatch's lower edge (gt_overlap.log definition)
    pair_cache_dir: str | None = None  # per-scene pair overlaps (default ~/.cache/oaaformer/3dmatch_pairs)
    # 3dmatch training: this fraction of the training stream are generated synthetic-scenes pairs
    synthetic_fraction: float = 0.0


@dataclass
class BackboneConfig:
    num_stages: int = 4  # L
    init_voxel_size: float = 0.025  # v
    init_radius: float = 0.0625  # r = 2.5 v
    init_sigma: float = 0.05  # sigma = 2 v
    kernel_size: int = 15
    input_dim: int = 1
    init_dim: int = 64
    output_dim: int = 256
    group_norm: int = 32
    neighbor_limits: list[int] | None = None  # None: calibrate once per dataset
    subsample_first_level: bool = False  # level 1 uses the input points as they are
    # fixed: the fixed kernel table x radius (not saved with the weights); stored: each KPConv's own kernel
    # points are part of the state dict (imported GeoTransformer weights: oaaformer.io.geotransformer_weights)
    kernel_points: str = "fixed"


@dataclass
class CoarseConfig:
    """GeoTransformer coarse transformer (paper Section 3.2)."""

    input_dim: int = 1024  # C_c
    hidden_dim: int = 256  # d_h
    output_dim: int = 256
    num_heads: int = 4
    blocks: list[str] = field(default_factory=lambda: ["self", "cross"] * 3)
    sigma_d: float = 0.2
    sigma_a: float = 15.0
    angle_k: int = 3
    reduction_a: str = "max"
    # memory knob (not a paper value): a cloud's (n, n, d_h) structure embedding is cached when it
    # holds at most this many floats (2^28 = 1 GiB: n <= 1024 at d_h = 256), else recomputed per
    # block of rows in every self-attention layer (bounded memory, ~3x the GSE time)
    embedding_cache_elements: int = 1 << 28
    # speed knob (not a paper value): the structure embedding interpolated in per-forward tables of
    # W_D e(rho) and W_A e(alpha) (modules/geotransformer/embedding.py): inference (on the CPU when no
    # gradient is needed) | always | off; each term's interpolation error is at most embedding_table_tol
    embedding_table: str = "inference"
    embedding_table_tol: float = 1e-5
    # speed knob (not a paper value): in CPU inference each cloud's interpolated embedding is
    # written into a buffer kept for the next forward when it holds at most this many floats
    # (2^26 = 256 MiB: n <= 512 at d_h = 256); 0 allocates a fresh tensor every forward
    embedding_scratch_elements: int = 1 << 26


@dataclass
class OverlapConfig:
    """Overlap region detection module (paper Section 3.2, Eqs. 1-4)."""

    theta_o: float = 0.5  # theta_o: a superpoint overlaps when O > theta_o
    logit_scale: float | None = None  # s of the weight map: None means 1/sqrt(d); 1.0 is the paper's literal form
    label_overlap: float = 0.0  # o-bar = 1 for the nodes of pairs of A with overlap > this


@dataclass
class CoarseMatchingConfig:
    """Soft matching (paper Section 3.2, Eqs. 5-6) and the GeoTr dual-normalised top-k."""

    tau: float = 0.1  # softmax temperature of the soft matching
    theta_m: float = 0.05
    k_s: int = 3
    max_coarse: int = 1024  # cap on the coarse matches (the top ones by score)
    num_correspondences: int = 256  # dual_topk k (3DMatch/KITTI 256, ModelNet 128)
    num_targets: int = 128  # GT matches sampled for the fine stage at train time
    overlap_threshold: float = 0.1  # positive-pair overlap for training targets
    num_points_in_patch: int = 64  # K (3DMatch 64, KITTI/ModelNet 128)


@dataclass
class FineConfig:
    """Linear-attention fine level (paper Section 3.3)."""

    fine_level: int = 2  # 1-based level index of the fine features (ModelNet: 1)
    hidden_dim: int = 256
    num_heads: int = 4
    blocks: list[str] = field(default_factory=lambda: ["self", "cross"] * 3)
    pe_scale: float | None = None  # s_pe: None means the fine level's voxel size
    rope_in_cross: bool = False  # RoPE in cross layers too
    region_source: str = "union"  # union | gt | pred
    region_guard_ratio: float = 0.1  # guard: top fraction of superpoints by O if empty
    abs_pe_num_frequencies: int | None = None  # absolute-PE ablation; None: RoPE's d_h // 6
    attention_eps: float = 1e-6  # linear-attention denominator epsilon


@dataclass
class PointMatchingConfig:
    """Sinkhorn optimal transport + hard matching (paper Section 3.3)."""

    num_iterations: int = 100
    topk: int = 3  # k_f (KITTI 2)
    threshold: float = 0.05
    mutual: bool = True  # GeoTr's mutual top-k on every benchmark


@dataclass
class FSRConfig:
    """FSR options (paper Section 3.4); names match oaaformer.registration.fsr keyword arguments."""

    max_corr: int = 5000
    seed_ratio: float = 0.3  # N_s = 30% of |C|
    nms_radius: float | None = None  # R: None means acceptance_radius
    k: int = 20
    sigma_s: float = 10.0
    refine_steps: int = 5  # LGR-style steps on the winner's inliers (0: the paper's form)
    seed_score: str = "eig_conf"  # eig_conf (v * z) | eig | conf
    knn_space: str = "compat"  # compat | xyz | score
    compat_radius: float | None = None  # d_c of M: None means acceptance_radius
    spectral_max: int = 1000  # exact spectral step up to this N, anchors beyond (0: exact)
    cm_length: bool = True  # CM = feature term x length term (False: the feature term alone)
    cm_zero_diag: bool = False


@dataclass
class PoseConfig:
    method: str = "lgr"  # lgr | fsr | svd | ransac
    acceptance_radius: float = 0.1  # tau_a: FSR, SVD inliers; also tau_lgr unless set below
    lgr_acceptance_radius: float | None = None  # tau_lgr; None means acceptance_radius
    lgr_refine_steps: int = 5
    lgr_min_local_correspondences: int = 3
    svd_top_n: int = 250
    ransac_distance: float = 0.05
    ransac_n: int = 3
    ransac_iterations: int = 50000
    ransac_confidence: float = 1.0
    # Open3D's edge-length (0.9) and distance checkers: they drop inconsistent samples before
    # scoring (far faster on scene pairs; not the paper's protocol, so off by default)
    ransac_checkers: bool = False
    fsr: FSRConfig = field(default_factory=FSRConfig)


@dataclass
class LossConfig:
    positive_margin: float = 0.1  # Delta_p
    negative_margin: float = 1.4  # Delta_n
    positive_optimal: float = 0.1  # O_p
    negative_optimal: float = 1.4  # O_n
    log_scale: float = 24.0  # gamma (KITTI 40)
    positive_overlap: float = 0.1
    strict_mask: bool = False
    positive_radius: float = 0.05  # fine NLL r_pos
    weight_coarse: float = 1.0
    weight_fine: float = 1.0
    weight_overlap: float = 0.5
    overlap_pos_weight: float | None = None


@dataclass
class TrainConfig:
    epochs: int = 40
    max_iterations: int | None = None  # ModelNet: 400k iterations
    iterations_per_epoch: int | None = None
    batch_size: int = 1
    lr: float = 1e-4
    weight_decay: float = 1e-6
    scheduler: str = "step"  # step | cosine_warmup
    lr_decay: float = 0.95
    lr_decay_steps: int = 1  # epochs between decays (KITTI 4)
    warmup_steps: int = 0
    warmup_factor: float = 0.1
    min_lr_factor: float = 0.1
    grad_clip: float | None = None
    amp: bool = True  # bf16 autocast on CUDA only
    seed: int = 7351
    # bitwise-reproducible kernels (torch.use_deterministic_algorithms); None: on for CPU runs,
    # off on CUDA (speed); true forces it on CUDA too (warn-only for ops without such a kernel)
    deterministic: bool | None = None
    num_workers: int = 2
    val_max_pairs: int | None = None


@dataclass
class EvalConfig:
    inlier_radius: float = 0.1  # IR residual threshold
    fmr_threshold: float = 0.05
    rmse_threshold: float = 0.2
    rre_threshold: float = 15.0  # generic RR for benchmarks without an info matrix
    rte_threshold: float = 0.3


@dataclass
class ModelSwitches:
    """The paper's ablation switches (Tables 3, 4, 7). All off = the GeoTransformer baseline."""

    soft_matching: bool = True  # SMM (else GeoTr dual_topk)
    overlap_detection: bool = True  # ODM
    overlap_head: str = "odm"  # odm | mlp (Table 3 "MLP-directly")
    linear_transformer: bool = True  # LTM at the fine level
    position_embedding: str = "rope"  # rope | absolute | none (Table 7)


@dataclass
class Config:
    name: str = "3dmatch"
    model: ModelSwitches = field(default_factory=ModelSwitches)
    data: DataConfig = field(default_factory=DataConfig)
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    coarse: CoarseConfig = field(default_factory=CoarseConfig)
    overlap: OverlapConfig = field(default_factory=OverlapConfig)
    coarse_matching: CoarseMatchingConfig = field(default_factory=CoarseMatchingConfig)
    fine: FineConfig = field(default_factory=FineConfig)
    point_matching: PointMatchingConfig = field(default_factory=PointMatchingConfig)
    pose: PoseConfig = field(default_factory=PoseConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

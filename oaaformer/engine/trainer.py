"""Device-agnostic, seeded, resumable training loop (single process or torchrun DDP)."""

from __future__ import annotations

import contextlib
import copy
import hashlib
import json
import math
import os
import random
import re
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader

from ..config import Config, config_to_dict
from .diagnostics import coarse_feature_spread, collapse_message
from .distributed import DistInfo, all_reduce_mean, barrier
from .run_logger import RunLogger
from .sampler import ResumableSampler, steps_per_epoch

LOSS_KEYS = ("loss", "coarse", "fine", "overlap")
# 2: the step schedule applies train.warmup_steps (checkpoints record it in extra.lr_schedule)
LR_SCHEDULE_VERSION = 2
# temporary files of atomic_write (io/atomic.py: ".<name>.<8 random chars>.tmp") that a run
# writes in its folder; a SIGKILL during a write leaves one behind. Only these are cleaned up.
_STALE_TEMP = re.compile(r"^\.(last\.pth|best\.pth|neighbor_limits\.json)\.[a-z0-9_]{8}\.tmp$")
_STOP_SIGNALS = ("SIGINT", "SIGTERM")


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % (2**32))  # noqa: NPY002 (the process-global generator that other code draws from)
    torch.manual_seed(seed)


def move_to_device(obj: Any, device: torch.device) -> Any:
    """Recursively move the tensors of a collated batch (dicts, lists, tuples) to ``device``."""
    if torch.is_tensor(obj):
        return obj.to(device, non_blocking=True)
    if isinstance(obj, dict):
        return {k: move_to_device(v, device) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(move_to_device(v, device) for v in obj)
    return obj


def state_digest(model: torch.nn.Module) -> str:
    """SHA-256 of every state-dict entry's name and bytes (identical weights <=> equal digests)."""
    h = hashlib.sha256()
    for name, tensor in model.state_dict().items():
        h.update(name.encode())
        h.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def schedule_as_trained(ckpt, stored: Config):
    """``(config, legacy_warmup_steps)``: a checkpoint written before the ``step`` schedule honoured
    ``train.warmup_steps`` (no ``extra.lr_schedule``) trained without a warm-up whatever its config
    says (the ``synthetic`` preset inherited ``warmup_steps=10000`` from ``modelnet``'s cosine
    schedule); resuming it with one would cut the lr of a run past its early phase (to 0.29x at step
    2,135). Such a config comes back with ``warmup_steps=0`` and the old value; others unchanged, 0."""
    from ..config import apply_overrides

    version = int((ckpt.get("extra") or {}).get("lr_schedule", 1))
    if version >= LR_SCHEDULE_VERSION or stored.train.scheduler != "step" or stored.train.warmup_steps == 0:
        return stored, 0
    return apply_overrides(stored, ["train.warmup_steps=0"]), stored.train.warmup_steps


def build_scheduler(optimizer: torch.optim.Optimizer, cfg: Config, steps_per_epoch: int):
    """GeoTransformer's schedules (docs/design.md, Design decisions) as a per-iteration LambdaLR
    (so resuming restores it exactly).

    ``step``: lr * decay ** (epoch // lr_decay_steps), times a linear warm-up from warmup_factor
    over the first warmup_steps iterations when warmup_steps > 0 (GeoTransformer's 3DMatch/KITTI
    schedules have none; the synthetic presets use one, see their YAML). ``cosine_warmup``: linear
    warm-up from warmup_factor over warmup_steps, then cosine decay to min_lr_factor at the last
    iteration.
    """
    t = cfg.train
    total = t.max_iterations or t.epochs * steps_per_epoch
    if t.warmup_steps < 0 or not 0.0 < t.warmup_factor <= 1.0:
        raise ValueError(
            f"train.warmup_steps must be >= 0 and train.warmup_factor in (0, 1], got "
            f"{t.warmup_steps} and {t.warmup_factor}"
        )

    def warmup(it: int) -> float:
        if it >= t.warmup_steps:
            return 1.0
        return t.warmup_factor + (1.0 - t.warmup_factor) * it / t.warmup_steps

    if t.scheduler == "step":

        def factor(it: int) -> float:
            epoch = it // max(1, steps_per_epoch)
            return warmup(it) * t.lr_decay ** (epoch // max(1, t.lr_decay_steps))
    elif t.scheduler == "cosine_warmup":

        def factor(it: int) -> float:
            if it < t.warmup_steps:
                return warmup(it)
            progress = min(1.0, (it - t.warmup_steps) / max(1, total - t.warmup_steps))
            return t.min_lr_factor + (1 - t.min_lr_factor) * 0.5 * (1 + math.cos(math.pi * progress))
    else:
        raise ValueError(f"train.scheduler must be 'step' or 'cosine_warmup', got {t.scheduler!r}")
    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


@dataclass
class TrainState:
    epoch: int = 0
    step_in_epoch: int = 0
    global_step: int = 0
    best_metric: float = -math.inf
    history: list[dict[str, float]] = field(default_factory=list)


def remove_stale_temp_files(run_dir: Path) -> list[Path]:
    """Delete the temporary checkpoint files a killed run left in ``run_dir`` (only names of
    the form ``.last.pth.XXXXXXXX.tmp``; any other file is left alone). Returns those removed."""
    removed = []
    if not Path(run_dir).is_dir():
        return removed
    for path in Path(run_dir).iterdir():
        if _STALE_TEMP.match(path.name) and path.is_file() and not path.is_symlink():
            with contextlib.suppress(FileNotFoundError):
                path.unlink()
                removed.append(path)
    return removed


class Trainer:
    """Trains ``build_model(cfg)`` on the datasets named by ``cfg.data.dataset``.

    Checkpoints (``<run>/last.pth``, ``<run>/best.pth``) hold the model, optimiser, scheduler,
    RNG states and the position in the epoch, so ``resume=True`` continues the same loss curve.

    Stopping: within :meth:`fit`, SIGINT (Ctrl-C) and SIGTERM are held while a step runs and act
    when it completes; between steps (data loading, validation) they act at once. Either way the
    checkpoint holds the last completed step (weights, optimiser, RNG states and position taken
    together), so a resumed run continues bit for bit. A second signal during a step stops at
    once without saving that step (``last.pth`` then keeps the previous save).
    """

    def __init__(
        self,
        cfg: Config,
        run_dir: Path,
        device: str = "cpu",
        data_root: str | None = None,
        resume: bool = False,
        dist_info: DistInfo = DistInfo(),
        max_steps: int | None = None,
        checkpoint_every: int = 200,
        log_every: int = 10,
        progress: bool = True,
        train_dataset=None,
        val_dataset=None,
        time_limit: float | None = None,
        init_weights: str | None = None,
        resume_weights: str | None = None,
    ):
        from ..data import build_dataset
        from ..losses import compute_loss
        from ..models import build_model
        from .calibration import calibrated_config

        self.run_dir = Path(run_dir)
        self.dist = dist_info
        self.device = torch.device(device)
        self.max_steps = max_steps
        self.time_limit = time_limit  # seconds of fit(); stops cleanly with a checkpoint (chunked runs)
        self.checkpoint_every = checkpoint_every
        self.log_every = log_every
        self._warned_collapse = False
        self.progress = progress and dist_info.is_main
        self.compute_loss = compute_loss
        self.data_root = data_root

        seed_everything(cfg.train.seed + dist_info.rank)
        self._set_determinism(cfg)
        # checkpoints and configs are checked before anything is written to the run folder
        self._notes: list[str] = []
        resume_ckpt = None
        if resume:
            resume_ckpt = self._read_resume_checkpoint()
            cfg = self._config_of(resume_ckpt, cfg)
        elif resume_weights is not None:
            resume_ckpt = self._read_compact_checkpoint(resume_weights)
            cfg = self._config_of(resume_ckpt, cfg)
        init_source = None
        if resume_ckpt is None and init_weights is not None:
            init_source = self._read_weights(init_weights, "train --init-weights")
            from ..io.geotransformer_weights import init_config, is_geotransformer_import

            if is_geotransformer_import(init_source[1]):  # its trained weights keep their kernel points
                cfg = init_config(cfg)
        stale = remove_stale_temp_files(self.run_dir) if dist_info.is_main else []
        self.logger = RunLogger(self.run_dir) if dist_info.is_main else None
        if self.logger and stale:
            self._notes.append(
                "removed temporary files of an interrupted checkpoint write: " + ", ".join(p.name for p in stale)
            )
        for note in self._notes if self.logger else ():
            self.logger.info(note)
        self._committed = None  # (TrainState, raw RNG states) of the last completed step
        self._in_step = False  # a signal now is held until the step completes
        self._mutating = False  # weights/optimiser partly updated: the step cannot be saved
        self._pending_signal = None
        self.interrupt_checkpoint: Path | None = None  # what an interrupted fit() saved

        if cfg.backbone.neighbor_limits is None:
            cfg = calibrated_config(cfg, data_root, self.run_dir, dist_info)
        self.cfg = cfg

        self.train_dataset = (
            train_dataset
            if train_dataset is not None
            else build_dataset(cfg, "train", root=data_root, world_size=dist_info.world_size)
        )
        self.val_dataset = val_dataset if val_dataset is not None else build_dataset(cfg, "val", root=data_root)
        self.sampler = ResumableSampler(
            len(self.train_dataset), cfg.train.seed, dist_info.rank, dist_info.world_size, shuffle=True
        )
        self.steps_per_epoch = steps_per_epoch(len(self.train_dataset), cfg.train.batch_size, dist_info.world_size)
        if self.steps_per_epoch == 0:
            raise ValueError(
                f"train: the training set ({len(self.train_dataset)} pairs) is smaller than one "
                f"batch per rank (batch_size={cfg.train.batch_size}, world_size={dist_info.world_size})"
            )

        model = build_model(cfg).to(self.device)
        self.model = model
        self.ddp_model = model
        if dist_info.enabled:
            from torch.nn.parallel import DistributedDataParallel

            ids = [self.device.index] if self.device.type == "cuda" else None
            self.ddp_model = DistributedDataParallel(model, device_ids=ids, find_unused_parameters=True)
        self.optimizer = torch.optim.Adam(model.parameters(), lr=cfg.train.lr, weight_decay=cfg.train.weight_decay)
        self.scheduler = build_scheduler(self.optimizer, cfg, self.steps_per_epoch)
        self.state = TrainState()
        self.init_weights = None
        if resume_ckpt is not None:
            self._restore(resume_ckpt)
            if self.logger:
                dropped = self.logger.drop_history_after(self.state.global_step, self.state.epoch)
                if dropped:
                    self.logger.info(
                        f"resuming at step {self.state.global_step}: dropped {dropped} history "
                        f"record(s) of steps after it (they are run again)"
                    )
        elif init_source is not None:
            self.init_weights = self._load_init_weights(init_source)
        if self.logger:
            self.logger.info(f"config {cfg.name}: {json.dumps(config_to_dict(cfg))}")
            self.logger.info(
                f"parameters: {sum(p.numel() for p in model.parameters())}; device {self.device}; "
                f"world_size {dist_info.world_size}; steps/epoch {self.steps_per_epoch}"
            )
            if resume_weights is not None and not resume:
                self.logger.info(
                    f"continuing from compact weights {resume_weights} at step "
                    f"{self.state.global_step} (optimiser moments start afresh)"
                )

    def _set_determinism(self, cfg: Config) -> None:
        # CPU scatter/index_add backward is order-dependent with several threads; the
        # deterministic kernels make a resumed run continue the exact same loss curve.
        wanted = cfg.train.deterministic
        if wanted is None:
            wanted = self.device.type == "cpu"
        if wanted and self.device.type == "cuda":
            os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
        torch.use_deterministic_algorithms(bool(wanted), warn_only=self.device.type == "cuda")
        if self.device.type == "cuda" and not wanted:
            torch.backends.cuda.matmul.allow_tf32 = True  # TF32 matmuls: fast, ample for this model
            torch.backends.cudnn.allow_tf32 = True

    # ------------------------------------------------------------------ checkpoints
    def _read_resume_checkpoint(self):
        from ..io.checkpoint import load_checkpoint

        path = self.run_dir / "last.pth"
        if not path.is_file():
            raise FileNotFoundError(f"train --resume: no checkpoint at {path}; start without --resume")
        ckpt = load_checkpoint(path, map_location="cpu")
        extra = ckpt.get("extra") if isinstance(ckpt.get("extra"), dict) else {}
        if ckpt.get("config") is None or not isinstance(extra.get("train_state"), dict):
            raise ValueError(
                f"train --resume: {path} holds no training state (config and extra.train_state; "
                f"e.g. exported or bare weights); fine-tune from it with --init-weights in a new "
                f"--out folder instead"
            )
        if ckpt.get("optimizer") is not None and ckpt.get("scheduler") is None:
            raise ValueError(
                f"train --resume: {path} holds an optimiser state but no scheduler state (an incomplete checkpoint)"
            )
        return ckpt

    def _config_of(self, ckpt, cfg: Config) -> Config:
        """The resumed run's stored config. Two settings come from this invocation: the DataLoader
        workers, and the per-rank batch, which splits the stored pairs per step over this run's
        ranks (so the data order, the epoch length and the schedule carry on unchanged)."""
        from ..config import apply_overrides, config_from_dict

        try:
            stored = config_from_dict(ckpt["config"])
        except (ValueError, TypeError) as exc:
            raise ValueError(
                f"train --resume: the checkpoint stores an invalid config: {' '.join(str(exc).split())}"
            ) from None
        if stored.name != cfg.name:
            raise ValueError(f"train --resume: the run folder holds a '{stored.name}' run, not '{cfg.name}'")
        stored, legacy = schedule_as_trained(ckpt, stored)
        if legacy:  # logged once the run's logger exists
            getattr(self, "_notes", []).append(
                f"the checkpoint predates warm-ups in the step schedule: it trained without one, and "
                f"continues so (train.warmup_steps {legacy} -> 0)"
            )
        world = self.dist.world_size
        if "world_size" not in ckpt.get("extra", {}):
            # written before checkpoints recorded their rank count: keep the per-rank batch
            return apply_overrides(stored, [f"train.num_workers={cfg.train.num_workers}"])
        stored_world = int(ckpt["extra"]["world_size"])
        per_step = stored.train.batch_size * stored_world
        if per_step % world:
            raise ValueError(
                f"train --resume: the run was trained on {per_step} pairs per step ({stored_world} "
                f"rank(s) x batch {stored.train.batch_size}), which {world} ranks cannot split "
                f"evenly; resume with a number of ranks that divides {per_step}"
            )
        return apply_overrides(
            stored, [f"train.batch_size={per_step // world}", f"train.num_workers={cfg.train.num_workers}"]
        )

    @staticmethod
    def _read_weights(weights: str, caller: str):
        """``(path, checkpoint)`` of a checkpoint path or bundled weights name."""
        from ..io.checkpoint import load_checkpoint
        from ..pretrained import weights_path

        path = weights_path(str(weights), caller=caller)
        return path, load_checkpoint(path, map_location="cpu")

    @classmethod
    def _read_compact_checkpoint(cls, weights: str):
        """Weights that carry a run's position but no optimiser state (``oaaformer export-weights`` output):
        what survives a trip between machines when the full last.pth is too large to move."""
        path, ckpt = cls._read_weights(weights, "train --resume-weights")
        if not (ckpt.get("extra") or {}).get("train_state"):
            raise ValueError(
                f"train --resume-weights: {path} records no training position (extra.train_state); "
                f"use --init-weights to fine-tune from it instead"
            )
        if ckpt.get("config") is None:
            raise ValueError(f"train --resume-weights: {path} stores no config")
        return ckpt

    def _restore(self, ckpt) -> None:
        from ..io.checkpoint import load_state_checked

        load_state_checked(self.model, ckpt["model"], checkpoint_config=ckpt.get("config"))
        extra = ckpt.get("extra", {})
        if ckpt.get("optimizer") is not None:
            self.optimizer.load_state_dict(ckpt["optimizer"])
            self.scheduler.load_state_dict(ckpt["scheduler"])
        else:
            # compact weights: same position and learning rate, Adam's moments start afresh (its
            # bias correction re-estimates them within a few hundred steps)
            step = int(extra["train_state"]["global_step"])
            for group, base, factor in zip(
                self.optimizer.param_groups, self.scheduler.base_lrs, self.scheduler.lr_lambdas
            ):
                group["lr"] = base * factor(step)
            self.scheduler.last_epoch = step
            self.scheduler._last_lr = [group["lr"] for group in self.optimizer.param_groups]
        self.init_weights = extra.get("init_weights")  # provenance survives resuming
        st = extra.get("train_state", {})
        known = set(TrainState.__dataclass_fields__)
        if not isinstance(st, dict) or set(st) - known:
            raise ValueError(
                f"train --resume: the checkpoint's extra.train_state has unknown fields "
                f"{sorted(set(st) - known) if isinstance(st, dict) else type(st).__name__}"
            )
        self.state = TrainState(**st)
        rng = extra.get("rng")
        if rng is not None:
            from ..io.rng_state import restore_rng_state

            restore_rng_state(rng, self.device)

    def _load_init_weights(self, source) -> dict[str, Any]:
        """Fine-tuning: start from another run's model weights (checkpoint, exported fp16 weights or
        a bundled name) with a fresh optimiser, schedule and step count. The architecture must match
        (a readable key listing otherwise); loss, data and training settings may differ."""
        from ..io.checkpoint import load_state_checked

        path, ckpt = source  # from _read_weights
        from ..io.geotransformer_weights import is_geotransformer_import, load_shared_weights

        if is_geotransformer_import(ckpt):  # GeoTransformer's modules loaded, OAAFormer's start fresh
            fresh = load_shared_weights(self.model, ckpt)
            if self.logger:
                self.logger.info(f"GeoTransformer weights: {len(fresh)} OAAFormer parameter(s) start fresh")
        else:
            load_state_checked(self.model, ckpt, checkpoint_config=ckpt.get("config"))
        digest = hashlib.sha256(path.read_bytes()).hexdigest()
        source = {"path": str(path), "sha256": digest, "step": ckpt.get("step")}
        if self.logger:
            self.logger.info(f"initialised the model from {path} (step {ckpt.get('step')}, sha256 {digest[:16]})")
        return source

    def _raw_rng(self):
        return (
            random.getstate(),
            np.random.get_state(),  # noqa: NPY002 (the global generator's state is what a resume restores)
            torch.get_rng_state(),
            torch.cuda.get_rng_state(self.device) if self.device.type == "cuda" else None,
        )

    def _commit(self) -> None:
        """Record the position and RNG states after a completed step (or epoch end): what an
        interrupted run saves, whatever happened since (a half-run step, data loading, validation)."""
        self._committed = (copy.deepcopy(self.state), self._raw_rng())

    def save(self, name: str, committed: bool = False) -> Path | None:
        """Write ``<run>/<name>.pth``: the current state, or with ``committed`` the position and RNG
        states recorded by the last completed step (the weights and optimiser are those of that
        step whenever no step is half-applied)."""
        if not self.dist.is_main:
            return None
        from ..io.checkpoint import save_checkpoint
        from ..io.rng_state import plain_rng_state

        if committed and self._committed is not None:
            state, raw = self._committed
        else:
            state, raw = self.state, self._raw_rng()
        rng = plain_rng_state(dict(zip(("python", "numpy", "torch", "cuda"), raw)))
        path = self.run_dir / f"{name}.pth"
        save_checkpoint(
            path,
            self.model,
            self.cfg,
            step=state.global_step,
            optimizer=self.optimizer,
            scheduler=self.scheduler,
            extra={
                "train_state": copy.deepcopy(state.__dict__),
                "rng": rng,
                "init_weights": self.init_weights,
                "world_size": self.dist.world_size,
                "lr_schedule": LR_SCHEDULE_VERSION,
            },
        )
        return path

    # ------------------------------------------------------------------ loops
    def _loader(self, dataset, sampler, batch_size: int, workers: int) -> DataLoader:
        from ..data import collate, worker_init_fn

        g = torch.Generator()
        g.manual_seed(self.cfg.train.seed)  # keeps DataLoader seeding off the global RNG
        return DataLoader(
            dataset,
            batch_size=batch_size,
            sampler=sampler,
            num_workers=workers,
            collate_fn=partial(collate, cfg=self.cfg, full_upsampling=False),
            generator=g,
            worker_init_fn=worker_init_fn if workers > 0 else None,
            persistent_workers=False,
            drop_last=True,
        )

    def _autocast(self):
        enabled = self.cfg.train.amp and self.device.type == "cuda"
        return torch.autocast(device_type=self.device.type, dtype=torch.bfloat16, enabled=enabled)

    def train_step(self, batch, diagnostics: bool = False) -> dict[str, float]:
        """One optimiser step; the loss terms, plus ``coarse_spread`` (engine/diagnostics.py)
        with ``diagnostics``."""
        self.ddp_model.train()
        batch = move_to_device(batch, self.device)
        with self._autocast():
            out = self.ddp_model(batch)
        losses = self.compute_loss(out, batch, self.cfg)
        spread = coarse_feature_spread(out) if diagnostics else None
        self.optimizer.zero_grad(set_to_none=True)
        losses["loss"].backward()
        if self.cfg.train.grad_clip:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.train.grad_clip)
        self._mutating = True  # until fit() records the completed step
        self.optimizer.step()
        self.scheduler.step()
        values = {k: float(losses[k].detach()) for k in LOSS_KEYS if k in losses}
        if spread is not None:
            values["coarse_spread"] = float(spread)
        return values

    def fit(self, epochs: int | None = None) -> TrainState:
        """Train until ``epochs`` (default cfg.train.epochs), ``cfg.train.max_iterations``
        (ModelNet runs 400k iterations, where its cosine schedule ends) or ``max_steps``
        global steps, whichever comes first."""
        from tqdm import tqdm

        epochs = epochs if epochs is not None else self.cfg.train.epochs
        total_steps = epochs * self.steps_per_epoch
        if self.cfg.train.max_iterations:
            total_steps = min(total_steps, int(self.cfg.train.max_iterations))
        if self.max_steps is not None:
            total_steps = min(total_steps, self.max_steps)
        started = time.perf_counter()
        out_of_time = False
        self._mutating = False
        self._commit()
        self.interrupt_checkpoint = None
        held = contextlib.ExitStack()
        try:
            held.enter_context(self._held_signals())
            # an epoch whose last step completed before a stop still owes its validation
            while (
                (self.state.global_step < total_steps or self.state.step_in_epoch >= self.steps_per_epoch)
                and self.state.epoch < epochs
                and not out_of_time
            ):
                self.sampler.set_epoch(self.state.epoch, self.state.step_in_epoch * self.cfg.train.batch_size)
                if hasattr(self.train_dataset, "set_epoch"):  # fresh synthetic pairs / augmentation per epoch
                    self.train_dataset.set_epoch(self.state.epoch)
                loader = self._loader(
                    self.train_dataset, self.sampler, self.cfg.train.batch_size, self.cfg.train.num_workers
                )
                bar = tqdm(
                    total=self.steps_per_epoch,
                    initial=self.state.step_in_epoch,
                    desc=f"epoch {self.state.epoch}",
                    disable=not self.progress,
                    dynamic_ncols=True,
                )
                t0 = time.perf_counter()
                for batch in loader:
                    waited = time.perf_counter() - t0  # input-bound when this is a large part of the step
                    logged = (self.state.global_step + 1) % self.log_every == 0 or self.state.global_step == 0
                    self._in_step = True  # a stop signal from here on waits for the step's end
                    values = self.train_step(batch, diagnostics=logged)
                    self.state.global_step += 1
                    self.state.step_in_epoch += 1
                    self._commit()
                    self._mutating = False
                    step_s = max(1e-9, time.perf_counter() - t0)
                    pairs_per_s = self.cfg.train.batch_size * self.dist.world_size / step_s
                    t0 = time.perf_counter()
                    bar.update(1)
                    bar.set_postfix({k: f"{v:.3f}" for k, v in values.items()} | {"pairs/s": f"{pairs_per_s:.1f}"})
                    if self.logger and (self.state.global_step % self.log_every == 0 or self.state.global_step == 1):
                        lr = self.optimizer.param_groups[0]["lr"]
                        self.logger.scalars(
                            "train",
                            {**values, "lr": lr, "pairs_per_s": pairs_per_s, "data_wait_fraction": waited / step_s},
                            self.state.global_step,
                            {"epoch": self.state.epoch},
                        )
                        self.logger.info(
                            f"step {self.state.global_step} epoch {self.state.epoch} "
                            + " ".join(f"{k}={v:.4f}" for k, v in values.items())
                            + f" lr={lr:.2e}"
                        )
                        warning = (
                            collapse_message(values["coarse_spread"], lr, self.cfg.train.warmup_steps)
                            if "coarse_spread" in values
                            else None
                        )
                        if warning and not self._warned_collapse:  # once per process
                            self._warned_collapse = True
                            self.logger.info(f"WARNING step {self.state.global_step}: {warning}")
                            print(
                                f"oaaformer.train: WARNING at step {self.state.global_step}: {warning}",
                                file=sys.stderr,
                                flush=True,
                            )
                    if self.state.global_step % self.checkpoint_every == 0:
                        self.save("last")
                    self._end_step()
                    if self.state.global_step >= total_steps or self.state.step_in_epoch >= self.steps_per_epoch:
                        break
                    if self.time_limit is not None and self._all_ranks_agree(
                        time.perf_counter() - started > self.time_limit
                    ):
                        out_of_time = True
                        if self.logger:
                            self.logger.info(
                                f"time limit {self.time_limit:.0f} s reached at step {self.state.global_step}"
                            )
                        break
                bar.close()
                if self.state.step_in_epoch >= self.steps_per_epoch:
                    metrics = self.validate()
                    self._in_step = True  # the epoch's bookkeeping and saves complete together
                    self.state.epoch += 1
                    self.state.step_in_epoch = 0
                    self._end_of_epoch(metrics)
                    self._commit()
                    self._end_step()
            self.save("last")
            self._record_rank_digests()
        except KeyboardInterrupt:
            if self._mutating:
                # a second signal inside optimizer.step(): these weights belong to no step
                self._in_step = self._mutating = False
                if self.logger:
                    self.logger.info(
                        f"interrupted twice during step {self.state.global_step + 1}: not saved; "
                        f"last.pth keeps the previous save"
                    )
                if self.dist.is_main:
                    print(
                        "oaaformer.train: interrupted during an optimiser update; not saved (last.pth keeps "
                        "the previous save)",
                        file=sys.stderr,
                        flush=True,
                    )
                raise
            self._in_step = False
            path = self.save("last", committed=True)
            self.interrupt_checkpoint = path
            if self.logger:
                self.logger.info(f"interrupted: checkpoint of step {self._committed[0].global_step} saved to {path}")
            raise
        finally:
            held.close()
            barrier(self.dist)
        return self.state

    # ------------------------------------------------------------------ signals
    def _end_step(self) -> None:
        """Leave the held section of a step; a signal that arrived during it stops the run now."""
        self._in_step = False
        signum, self._pending_signal = self._pending_signal, None
        if signum is not None:
            raise KeyboardInterrupt(f"signal {signum}")

    def _on_stop_signal(self, signum, frame) -> None:
        if self._in_step and self._pending_signal is None:
            self._pending_signal = signum
            if self.dist.is_main:
                print(
                    f"oaaformer.train: {signal.Signals(signum).name}: stopping after step "
                    f"{self.state.global_step + 1} completes (send it again to stop at once)",
                    file=sys.stderr,
                    flush=True,
                )
            return
        raise KeyboardInterrupt(f"signal {signum}")

    @contextlib.contextmanager
    def _held_signals(self):
        """SIGINT and SIGTERM -> :meth:`_on_stop_signal` for the duration (main thread only;
        elsewhere signals keep their handlers). The previous handlers come back afterwards."""
        if threading.current_thread() is not threading.main_thread():
            yield
            return
        previous = {}
        for name in _STOP_SIGNALS:
            sig = getattr(signal, name)
            if signal.getsignal(sig) is signal.SIG_IGN:
                continue  # e.g. a background job started without SIGINT: keep ignoring it
            previous[sig] = signal.signal(sig, self._on_stop_signal)
        try:
            yield
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
            self._in_step = False
            self._pending_signal = None

    def _all_ranks_agree(self, flag: bool) -> bool:
        """True on every rank when any rank's ``flag`` is: ranks that stopped at different steps
        would wait forever in each other's gradient reduction."""
        if not self.dist.enabled:
            return flag
        import torch.distributed as dist

        t = torch.tensor(
            [1.0 if flag else 0.0], device=self.device if self.dist.backend == "nccl" else torch.device("cpu")
        )
        dist.all_reduce(t, op=dist.ReduceOp.MAX)
        return bool(t.item())

    def parameter_digest(self) -> str:
        return state_digest(self.model)

    def _record_rank_digests(self) -> None:
        """Write ``<run>/rank_digests.json``: each rank's parameter digest (DDP keeps them equal)."""
        digest = self.parameter_digest()
        digests = [digest]
        if self.dist.enabled:
            import torch.distributed as dist

            digests = [None] * self.dist.world_size
            dist.all_gather_object(digests, digest)
        if self.dist.is_main:
            (self.run_dir / "rank_digests.json").write_text(
                json.dumps(
                    {"world_size": self.dist.world_size, "global_step": self.state.global_step, "digests": digests}
                )
            )

    def _end_of_epoch(self, metrics: dict[str, float]) -> None:
        self.state.history.append({"epoch": self.state.epoch - 1, **metrics})
        key = metrics.get("RR", 0.0) - 1e-3 * metrics.get("loss", 0.0)
        # best.pth before last.pth: a run killed in between resumes before this epoch's end,
        # validates again and rewrites both (the other order would keep a stale best.pth)
        if key > self.state.best_metric:
            self.state.best_metric = key
            self.save("best")
        self.save("last")
        if self.logger:
            self.logger.scalars("val", metrics, self.state.global_step, {"epoch": self.state.epoch - 1})
            self.logger.info(
                f"validation epoch {self.state.epoch - 1}: " + " ".join(f"{k}={v:.4f}" for k, v in metrics.items())
            )

    @torch.no_grad()
    def validate(self) -> dict[str, float]:
        """Loss terms and registration metrics (IR, FMR, RR, RRE, RTE) on the validation split."""
        from .validation import pair_metrics, summarize

        self.model.eval()
        n = len(self.val_dataset)
        if self.cfg.train.val_max_pairs:
            n = min(n, self.cfg.train.val_max_pairs)
        sampler = ResumableSampler(n, self.cfg.train.seed, self.dist.rank, self.dist.world_size, shuffle=False)
        loader = self._loader(self.val_dataset, sampler, 1, self.cfg.train.num_workers)
        records = []
        for batch in loader:
            batch = move_to_device(batch, self.device)
            # float32 like `python -m oaaformer.eval` and the API, so validation numbers (and the choice
            # of best.pth) match them; bf16 inference loses pairs (tests/models/test_autocast.py).
            # GT targets only feed the validation losses; the estimate never reads them.
            out = self.model(batch, compute_gt=True)
            record = pair_metrics(out, batch, self.cfg)
            losses = self.compute_loss(out, batch, self.cfg)
            record.update({k: float(losses[k]) for k in LOSS_KEYS if k in losses})
            records.append(record)
        summary = summarize(records)
        return {k: all_reduce_mean(v, self.dist, self.device) for k, v in summary.items()}

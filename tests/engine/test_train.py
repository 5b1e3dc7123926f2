"""Training engine: loss goes down, exact resume, 2-process gloo DDP, refusal of foreign checkpoints."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import torch

from oaaformer.config import load_config
from oaaformer.data import SyntheticPairs
from oaaformer.engine.trainer import Trainer

TINY_LIMITS = "backbone.neighbor_limits=[13,23,32]"


class _Fixed(torch.utils.data.Dataset):
    """A few pre-generated pairs (cheap to index repeatedly)."""

    def __init__(self, n: int, seed: int = 3):
        src = SyntheticPairs("objects", "normal", num_pairs=n, seed=seed, split="train")
        self.items = [src[i] for i in range(n)]

    def __len__(self):
        return len(self.items)

    def __getitem__(self, i):
        return self.items[i]


def _cfg(*extra):
    return load_config("tiny", TINY_LIMITS, "train.num_workers=0", "train.lr=1e-3", *extra)


SINGLE_THREAD_ENV = dict(os.environ, OMP_NUM_THREADS="1", OAAFORMER_NUM_THREADS="1")
REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _run_ok(cmd, timeout=600, **kw):
    """Run a subprocess (one op thread) and insist on exit code 0."""
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=SINGLE_THREAD_ENV, **kw)
    assert proc.returncode == 0, (
        f"exit {proc.returncode}\nstdout:\n{proc.stdout[-1500:]}\nstderr:\n{proc.stderr[-3000:]}"
    )
    return proc


def _torchrun(nproc, port, *args):
    return [sys.executable, "-m", "torch.distributed.run", f"--nproc_per_node={nproc}", f"--master_port={port}", *args]


def _export_weights(src, dest):
    """tools/export_weights.py: the compact fp16 export that travels between machines."""
    _run_ok([sys.executable, "tools/export_weights.py", str(src), str(dest)], timeout=120, cwd=REPO)


def test_a_few_steps_lower_the_loss(tmp_path):
    data = _Fixed(1)
    trainer = Trainer(
        _cfg(), tmp_path / "run", train_dataset=data, val_dataset=data, progress=False, checkpoint_every=10**6
    )
    first = trainer.train_step(next(iter(trainer._loader(data, None, 1, 0))))["loss"]
    for _ in range(7):
        last = trainer.train_step(next(iter(trainer._loader(data, None, 1, 0))))["loss"]
    assert last < 0.7 * first, (first, last)


def test_resume_continues_the_same_loss_curve(tmp_path):
    data = _Fixed(4)

    def trainer(run, steps, resume=False):
        t = Trainer(
            _cfg(),
            tmp_path / run,
            train_dataset=data,
            val_dataset=data,
            progress=False,
            max_steps=steps,
            checkpoint_every=10**6,
            resume=resume,
        )
        t.log_every = 1
        return t

    def step_loss(run, step):
        hist = [json.loads(line) for line in (tmp_path / run / "history.jsonl").read_text().splitlines()]
        return [r["loss"] for r in hist if r["tag"] == "train" and r["step"] == step]

    ref = trainer("a", 3)  # uninterrupted: 3 steps
    ref.fit(epochs=1)
    trainer("b", 2).fit(epochs=1)  # interrupted after 2 steps ...
    resumed = trainer("b", 3, resume=True)
    assert resumed.state.global_step == 2
    resumed.fit(epochs=1)  # ... and resumed for the third
    assert resumed.parameter_digest() == ref.parameter_digest()
    assert step_loss("b", 3) == step_loss("a", 3) and len(step_loss("a", 3)) == 1


def test_max_iterations_ends_the_run(tmp_path):
    """ModelNet trains 400k iterations, however many epochs that is; the run stops at
    train.max_iterations mid-epoch, as its cosine schedule does."""
    data = _Fixed(4)
    t = Trainer(
        _cfg("train.max_iterations=3", "train.epochs=5"),
        tmp_path / "run",
        train_dataset=data,
        val_dataset=data,
        progress=False,
        checkpoint_every=10**6,
    )
    assert t.steps_per_epoch == 4
    state = t.fit()
    assert state.global_step == 3 and state.epoch == 0
    assert load_config("modelnet").train.max_iterations == 400_000


def test_checkpoint_of_another_config_is_refused(tmp_path):
    from oaaformer.io.checkpoint import load_checkpoint, load_state_checked
    from oaaformer.models import build_model

    data = _Fixed(1)
    trainer = Trainer(
        _cfg(),
        tmp_path / "run",
        train_dataset=data,
        val_dataset=data,
        progress=False,
        max_steps=1,
        checkpoint_every=10**6,
    )
    trainer.fit(epochs=1)
    ckpt = load_checkpoint(tmp_path / "run" / "last.pth")
    other = build_model(load_config("synthetic"))
    with pytest.raises(Exception) as info:
        load_state_checked(other, ckpt["model"], checkpoint_config=ckpt.get("config"))
    message = str(info.value)
    assert "tiny" in message and ("shape" in message or "missing" in message or "unexpected" in message)


@pytest.mark.slow
def test_two_process_gloo_ddp_keeps_ranks_identical(tmp_path):
    run = tmp_path / "ddp"
    _run_ok(
        _torchrun(
            2,
            29533,
            "-m",
            "oaaformer.train",
            "--config",
            "tiny",
            "--out",
            str(run),
            "--device",
            "cpu",
            "--max-steps",
            "2",
            "--epochs",
            "1",
            "--workers",
            "0",
            "--no-progress",
            TINY_LIMITS,
            "train.iterations_per_epoch=4",
            "train.val_max_pairs=2",
        )
    )
    digests = json.loads((run / "rank_digests.json").read_text())
    assert digests["world_size"] == 2 and digests["global_step"] == 2
    assert digests["digests"][0] == digests["digests"][1]
    # and the saved checkpoint holds those weights
    from oaaformer.config import config_from_dict
    from oaaformer.io.checkpoint import load_checkpoint
    from oaaformer.models import build_model

    ckpt = load_checkpoint(run / "last.pth")
    model = build_model(config_from_dict(ckpt["config"]))
    model.load_state_dict(ckpt["model"])
    from oaaformer.engine.trainer import state_digest

    assert state_digest(model) == digests["digests"][0]


@pytest.mark.slow
def test_a_single_process_run_resumes_on_two_ranks_with_the_batch_split(tmp_path):
    """batch 2 on one process -> 2 gloo ranks of batch 1: same step, same pairs per step, and the
    ranks agree on the weights afterwards."""
    run = tmp_path / "run"
    common = [
        "-m",
        "oaaformer.train",
        "--config",
        "tiny",
        "--out",
        str(run),
        "--device",
        "cpu",
        "--epochs",
        "1",
        "--workers",
        "0",
        "--no-progress",
        TINY_LIMITS,
        "train.iterations_per_epoch=4",
        "train.val_max_pairs=2",
    ]
    _run_ok([sys.executable, *common, "--max-steps", "2", "--batch-size", "2", "--log-every", "1"])
    rows = [json.loads(line) for line in (run / "history.jsonl").read_text().splitlines() if '"train"' in line]
    assert [r["step"] for r in rows] == [1, 2]  # --log-every 1 (the default logs step 1 and every 10th)
    assert all(0.001 < r["coarse_spread"] < 1.0 for r in rows)  # the collapse check, logged with the losses
    _run_ok(_torchrun(2, 29534, *common, "--max-steps", "3", "--resume"))
    digests = json.loads((run / "rank_digests.json").read_text())
    assert digests["world_size"] == 2 and digests["global_step"] == 3
    assert digests["digests"][0] == digests["digests"][1]
    from oaaformer.io.checkpoint import load_checkpoint

    ckpt = load_checkpoint(run / "last.pth")
    assert ckpt["config"]["train"]["batch_size"] == 1 and ckpt["extra"]["world_size"] == 2
    assert ckpt["extra"]["train_state"]["step_in_epoch"] == 3
    # the compact export that travels between machines keeps the rank count
    _export_weights(run / "last.pth", tmp_path / "w.pth")
    assert load_checkpoint(tmp_path / "w.pth")["extra"]["world_size"] == 2


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_interrupt_saves_a_resumable_checkpoint(tmp_path, sig, interruptible_popen):
    import signal
    import time

    run = tmp_path / "run"
    cmd = [
        sys.executable,
        "-m",
        "oaaformer.train",
        "--config",
        "tiny",
        "--out",
        str(run),
        "--device",
        "cpu",
        "--workers",
        "0",
        "--no-progress",
        "--checkpoint-every",
        "100000",
        TINY_LIMITS,
        "train.iterations_per_epoch=1000",
    ]
    proc = interruptible_popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=SINGLE_THREAD_ENV)
    log = run / "history.jsonl"
    deadline = time.time() + 240
    while not (log.is_file() and log.read_text().strip()) and time.time() < deadline and proc.poll() is None:
        time.sleep(0.5)  # wait until the first step is logged
    assert proc.poll() is None, proc.communicate()[1][-2000:]
    proc.send_signal(getattr(signal, sig))
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err[-2000:]
    assert "checkpoint saved" in err
    from oaaformer.io.checkpoint import load_checkpoint

    ckpt = load_checkpoint(run / "last.pth")
    assert ckpt["step"] >= 1 and ckpt["extra"]["train_state"]["global_step"] == ckpt["step"]


def _exported_fp16(trainer, path):
    """The trained model as bundled-style weights: fp16, no optimiser state (tools/export_weights.py)."""
    import copy

    from oaaformer.io.checkpoint import save_checkpoint

    save_checkpoint(path, copy.deepcopy(trainer.model).half(), trainer.cfg, step=trainer.state.global_step)
    return path


def test_init_weights_fine_tunes_from_exported_weights(tmp_path):
    from oaaformer.io.checkpoint import load_checkpoint

    data = _Fixed(2)
    source = Trainer(
        _cfg(),
        tmp_path / "src",
        train_dataset=data,
        val_dataset=data,
        progress=False,
        max_steps=2,
        checkpoint_every=10**6,
    )
    source.fit(epochs=1)
    weights = _exported_fp16(source, tmp_path / "w.pth")

    tuned = Trainer(
        _cfg("train.lr=1e-4"),
        tmp_path / "ft",
        train_dataset=data,
        val_dataset=data,
        progress=False,
        max_steps=1,
        checkpoint_every=10**6,
        init_weights=str(weights),
    )
    # the weights are the source's, to fp16 precision; the step count and optimiser start afresh
    src_state, own = source.model.state_dict(), tuned.model.state_dict()
    for key, value in src_state.items():
        if value.is_floating_point():
            torch.testing.assert_close(own[key], value.half().float(), rtol=0, atol=0)
    assert tuned.state.global_step == 0 and not tuned.optimizer.state
    warm = tuned.cfg.train  # a fresh schedule: it starts at its warm-up's first value
    assert warm.warmup_steps > 0 and tuned.optimizer.param_groups[0]["lr"] == pytest.approx(1e-4 * warm.warmup_factor)
    tuned.fit(epochs=1)
    provenance = load_checkpoint(tmp_path / "ft" / "last.pth")["extra"]["init_weights"]
    assert provenance["path"] == str(weights) and provenance["step"] == 2 and len(provenance["sha256"]) == 64
    # resuming keeps the provenance (and ignores the initial weights: the run's own state wins)
    resumed = Trainer(
        _cfg("train.lr=1e-4"), tmp_path / "ft", train_dataset=data, val_dataset=data, progress=False, resume=True
    )
    assert resumed.init_weights == provenance and resumed.state.global_step == 1


def test_init_weights_of_another_architecture_are_refused(tmp_path):
    from oaaformer.io.checkpoint import CheckpointMismatchError

    data = _Fixed(1)
    source = Trainer(_cfg(), tmp_path / "src", train_dataset=data, val_dataset=data, progress=False)
    weights = _exported_fp16(source, tmp_path / "w.pth")
    with pytest.raises(CheckpointMismatchError, match="shape mismatch"):
        Trainer(
            _cfg("coarse.hidden_dim=64"),
            tmp_path / "ft",
            train_dataset=data,
            val_dataset=data,
            progress=False,
            init_weights=str(weights),
        )


def test_train_cli_names_missing_init_weights(tmp_path, capsys):
    from oaaformer.train import main

    with pytest.raises(SystemExit) as info:
        main(
            [
                "--config",
                "tiny",
                "--out",
                str(tmp_path / "run"),
                "--device",
                "cpu",
                "--workers",
                "0",
                "--init-weights",
                str(tmp_path / "nope.pth"),
                TINY_LIMITS,
                "train.iterations_per_epoch=2",
            ]
        )
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert "--init-weights" in err and "nope.pth" in err and "does not exist" in err


def test_resume_weights_continues_a_run_from_compact_fp16_weights(tmp_path):
    """The cross-machine path: full last.pth stays behind, the fp16 export travels, the run goes on at
    the same step, learning rate and data order (only Adam's moments restart)."""
    data = _Fixed(4)
    schedule = ("train.scheduler=cosine_warmup", "train.warmup_steps=2", "train.max_iterations=8")

    def trainer(run, steps, **kw):
        t = Trainer(
            _cfg(*schedule),
            tmp_path / run,
            train_dataset=data,
            val_dataset=data,
            progress=False,
            max_steps=steps,
            checkpoint_every=10**6,
            **kw,
        )
        t.log_every = 1
        return t

    def step_record(run, step):
        hist = [json.loads(line) for line in (tmp_path / run / "history.jsonl").read_text().splitlines()]
        return next(r for r in hist if r["tag"] == "train" and r["step"] == step)

    trainer("ref", 3).fit(epochs=1)
    trainer("a", 2).fit(epochs=1)
    _export_weights(tmp_path / "a" / "last.pth", tmp_path / "w.pth")

    moved = trainer("b", 3, resume_weights=str(tmp_path / "w.pth"))
    assert (moved.state.global_step, moved.state.step_in_epoch) == (2, 2)
    assert not moved.optimizer.state  # fresh moments
    moved.fit(epochs=1)
    ref, got = step_record("ref", 3), step_record("b", 3)
    assert got["lr"] == pytest.approx(ref["lr"], rel=1e-12)
    # step 3's loss: the step-2 weights (fp16-rounded here), the same batch and the same sampled targets
    assert got["loss"] == pytest.approx(ref["loss"], rel=2e-3), (got, ref)  # a fresh RNG: ~5 % off


def test_resume_weights_without_a_training_position_are_refused(tmp_path):
    data = _Fixed(1)
    source = Trainer(_cfg(), tmp_path / "src", train_dataset=data, val_dataset=data, progress=False)
    weights = _exported_fp16(source, tmp_path / "w.pth")  # saved without extra.train_state
    with pytest.raises(ValueError, match="no training position"):
        Trainer(
            _cfg(), tmp_path / "b", train_dataset=data, val_dataset=data, progress=False, resume_weights=str(weights)
        )


@pytest.mark.parametrize("legacy", [True, False])
def test_resuming_keeps_the_schedule_the_checkpoint_trained_with(tmp_path, legacy):
    """Before the step schedule applied train.warmup_steps, runs stored warmup_steps they never used
    (the synthetic preset inherited modelnet's 10000): resuming such a checkpoint must not start a
    warm-up at its step. A checkpoint of the current schedule keeps its warm-up."""
    data = _Fixed(2)
    schedule = ("train.scheduler=step", "train.warmup_steps=50", "train.warmup_factor=0.1")
    Trainer(
        _cfg(*schedule),
        tmp_path / "a",
        train_dataset=data,
        val_dataset=data,
        progress=False,
        max_steps=2,
        checkpoint_every=10**6,
    ).fit(epochs=1)
    path = tmp_path / "a" / "last.pth"
    if legacy:
        ckpt = torch.load(path, weights_only=False)
        del ckpt["extra"]["lr_schedule"]
        torch.save(ckpt, path)
    resumed = Trainer(
        _cfg(*schedule), tmp_path / "a", train_dataset=data, val_dataset=data, progress=False, resume=True
    )
    # the lr of the next step, 3 (two pairs at batch 1: epoch 1, decay 0.95)
    lr = resumed.scheduler.base_lrs[0] * resumed.scheduler.lr_lambdas[0](3)
    if legacy:  # no warm-up factor
        assert resumed.cfg.train.warmup_steps == 0
        assert lr == pytest.approx(1e-3 * 0.95, rel=1e-12)
    else:  # warm-up at step 3 of 50: 0.1 + 0.9 * 3 / 50
        assert resumed.cfg.train.warmup_steps == 50
        assert lr == pytest.approx(1e-3 * 0.95 * (0.1 + 0.9 * 3 / 50), rel=1e-12)
    # the compact export that travels between machines keeps what the checkpoint says
    _export_weights(path, tmp_path / "w.pth")
    moved = Trainer(
        _cfg(*schedule),
        tmp_path / "b",
        train_dataset=data,
        val_dataset=data,
        progress=False,
        resume_weights=str(tmp_path / "w.pth"),
    )
    assert moved.cfg.train.warmup_steps == (0 if legacy else 50)

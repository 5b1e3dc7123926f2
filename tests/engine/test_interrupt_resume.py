"""A stop at any moment resumes bit for bit: SIGTERM mid-step, during data loading or during
validation saves the last completed step; stale temporary files and history records of steps
that are run again are cleaned up on resume."""

from __future__ import annotations

import json
import os
import shutil
import signal

import numpy as np
import pytest
import torch

from oaaformer.config import load_config
from oaaformer.data import SyntheticPairs
from oaaformer.engine.trainer import Trainer

STEPS = 5  # 4 steps per epoch: the run crosses an epoch end (validation, best.pth)


class _Pairs(torch.utils.data.Dataset):
    """Pre-generated pairs; reading one draws from the global RNGs (as augmentation does), and
    ``kill_at`` sends SIGTERM to this process while item ``kill_at`` is loaded (once)."""

    def __init__(self, n: int = 4):
        src = SyntheticPairs("objects", "normal", num_pairs=n, seed=3, split="train")
        self.items = [src[i] for i in range(n)]
        self.kill_at = None

    def __len__(self):
        return len(self.items)

    def __getitem__(self, i):
        np.random.random()  # noqa: NPY002 (moves the global generator, whose state a resume must restore)
        torch.rand(1)
        if self.kill_at == i:
            self.kill_at = None
            os.kill(os.getpid(), signal.SIGTERM)
        return self.items[i]


def _trainer(run, data, steps, resume=False):
    cfg = load_config(
        "tiny", "backbone.neighbor_limits=[13,23,32]", "train.num_workers=0", "train.lr=1e-3", "train.val_max_pairs=1"
    )
    t = Trainer(
        cfg,
        run,
        train_dataset=data,
        val_dataset=data,
        progress=False,
        max_steps=steps,
        checkpoint_every=10**6,
        resume=resume,
    )
    t.log_every = 1
    return t


def _train_losses(run):
    rows = [json.loads(line) for line in (run / "history.jsonl").read_text().splitlines()]
    return [(r["step"], r["loss"]) for r in rows if r["tag"] == "train"]


def _val_epochs(run):
    rows = [json.loads(line) for line in (run / "history.jsonl").read_text().splitlines()]
    return [r["epoch"] for r in rows if r["tag"] == "val"]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The uninterrupted run: its weights digest and the loss of every step."""
    run = tmp_path_factory.mktemp("ref") / "run"
    t = _trainer(run, _Pairs(), STEPS)
    t.fit(epochs=2)
    return t.parameter_digest(), _train_losses(run), _val_epochs(run)


def test_sigterm_mid_step_finishes_the_step_and_resumes_exactly(tmp_path, reference):
    """The signal arrives inside step 3 (after the forward pass, before the update): the step
    completes, is saved, and the resumed run matches the uninterrupted one bit for bit."""
    data = _Pairs()
    t = _trainer(tmp_path / "run", data, STEPS)
    calls = {"n": 0}
    loss_fn = t.compute_loss

    def loss_then_signal(*args, **kwargs):
        calls["n"] += 1
        out = loss_fn(*args, **kwargs)
        if calls["n"] == 3:
            os.kill(os.getpid(), signal.SIGTERM)
        return out

    t.compute_loss = loss_then_signal
    handler = signal.getsignal(signal.SIGTERM)
    with pytest.raises(KeyboardInterrupt):
        t.fit(epochs=2)
    assert t.state.global_step == 3 and t.interrupt_checkpoint == tmp_path / "run" / "last.pth"
    assert signal.getsignal(signal.SIGTERM) is handler  # fit() put the handler back
    from oaaformer.io.checkpoint import load_checkpoint

    ckpt = load_checkpoint(tmp_path / "run" / "last.pth")
    assert ckpt["step"] == 3 == ckpt["extra"]["train_state"]["global_step"]
    resumed = _trainer(tmp_path / "run", data, STEPS, resume=True)
    assert resumed.state.global_step == 3
    resumed.fit(epochs=2)
    digest, losses, val = reference
    assert resumed.parameter_digest() == digest
    assert _train_losses(tmp_path / "run") == losses  # every step once, each loss identical
    assert _val_epochs(tmp_path / "run") == val


def test_sigterm_while_loading_data_resumes_exactly(tmp_path, reference):
    """Between steps (here: while a batch is read) the stop is immediate and saves the last
    completed step with its RNG states, not those the interrupted loading had advanced."""
    data = _Pairs()
    data.kill_at = 2  # whenever the shuffled sampler reads pair 2
    run = tmp_path / "run"
    t = _trainer(run, data, STEPS)
    with pytest.raises(KeyboardInterrupt):
        t.fit(epochs=2)
    saved = t.state.global_step
    assert 0 <= saved < STEPS
    resumed = _trainer(run, data, STEPS, resume=True)
    assert resumed.state.global_step == saved
    resumed.fit(epochs=2)
    digest, losses, val = reference
    assert resumed.parameter_digest() == digest
    assert _train_losses(run) == losses and _val_epochs(run) == val


def test_sigterm_during_validation_resumes_exactly(tmp_path, reference):
    data = _Pairs()
    run = tmp_path / "run"
    t = _trainer(run, data, STEPS)
    validate = t.validate

    def validate_then_signal():
        os.kill(os.getpid(), signal.SIGTERM)
        return validate()

    t.validate = validate_then_signal
    with pytest.raises(KeyboardInterrupt):
        t.fit(epochs=2)
    from oaaformer.io.checkpoint import load_checkpoint

    st = load_checkpoint(run / "last.pth")["extra"]["train_state"]
    assert (st["global_step"], st["epoch"], st["step_in_epoch"]) == (4, 0, 4)  # validation still owed
    resumed = _trainer(run, data, STEPS, resume=True)
    resumed.fit(epochs=2)
    digest, losses, val = reference
    assert resumed.parameter_digest() == digest
    assert _train_losses(run) == losses and _val_epochs(run) == val == [0]


def test_resume_after_a_kill_cleans_temp_files_and_history(tmp_path, reference):
    """A SIGKILL leaves a 0-byte checkpoint temp file and history records of steps after the last
    save (plus, at worst, a torn line): resuming removes exactly those, and nothing else."""
    data = _Pairs()
    run = tmp_path / "run"
    _trainer(run, data, 2).fit(epochs=2)
    shutil.copy(run / "last.pth", tmp_path / "step2.pth")
    _trainer(run, data, 3, resume=True).fit(epochs=2)  # history now has steps 1-3 ...
    shutil.copy(tmp_path / "step2.pth", run / "last.pth")  # ... but the kill came before step 3's save
    with open(run / "history.jsonl", "a") as fh:
        fh.write('{"tag": "train", "st')  # torn by the kill
    (run / ".last.pth.k1ll3d_x.tmp").write_bytes(b"")  # atomic_write's temp name, 0 bytes
    keep = {".last.pth.notes.tmp": b"mine", "last.pth.k1ll3d_x.tmp": b"mine", ".best.pth.tmp": b"m", "notes.tmp": b"m"}
    for name, content in keep.items():
        (run / name).write_bytes(content)
    resumed = _trainer(run, data, STEPS, resume=True)
    assert not (run / ".last.pth.k1ll3d_x.tmp").exists()
    assert all((run / name).read_bytes() == content for name, content in keep.items())
    assert [s for s, _ in _train_losses(run)] == [1, 2]
    resumed.fit(epochs=2)
    digest, losses, val = reference
    assert resumed.parameter_digest() == digest
    assert _train_losses(run) == losses and _val_epochs(run) == val


def test_resume_of_a_checkpoint_without_train_state_is_refused(tmp_path):
    """--resume on exported or bare weights: a one-line ValueError, not a KeyError."""
    import copy

    from oaaformer.io.checkpoint import save_checkpoint

    data = _Pairs(1)
    t = _trainer(tmp_path / "a", data, 1)
    run = tmp_path / "b"
    run.mkdir()
    save_checkpoint(run / "last.pth", copy.deepcopy(t.model).half(), t.cfg, step=5)
    with pytest.raises(ValueError, match=r"^train --resume: .*last.pth holds no training state .*--init-weights"):
        _trainer(run, data, 2, resume=True)

"""Checkpoint integrity: the content hash catches damaged bytes, NaN/Inf parameters are named,
format-1 checkpoints (no hash, numpy RNG state) still load, and saving refuses what a safe load
could not read back."""

from __future__ import annotations

import hashlib
import random
import zipfile

import numpy as np
import pytest
import torch
from torch import nn

from oaaformer.config import load_config
from oaaformer.io import CheckpointError, load_checkpoint, save_checkpoint
from oaaformer.io.checkpoint import parameter_hash, write_checkpoint
from oaaformer.io.rng_state import capture_rng_state, restore_rng_state


class Small(nn.Module):
    def __init__(self):
        super().__init__()
        self.encoder = nn.Linear(3, 64)
        self.head = nn.Linear(64, 64)
        self.register_buffer("scale", torch.ones(64))


@pytest.fixture
def saved(tmp_path):
    torch.manual_seed(0)
    cfg = load_config("tiny")
    model = Small()
    return save_checkpoint(tmp_path / "ck.pth", model, cfg, step=5), model


def _reference_hash(state):
    """Independent re-statement of the documented hash: entries in name order as
    name NUL dtype shape NUL raw-bytes."""
    digest = hashlib.sha256()
    for name in sorted(state):
        t = state[name].detach().cpu().contiguous()
        digest.update(name.encode() + b"\0" + f"{t.dtype}{tuple(t.shape)}".encode() + b"\0")
        digest.update(t.numpy().tobytes())
    return digest.hexdigest()


def test_the_stored_hash_is_the_sha256_of_the_parameters(saved):
    path, model = saved
    raw = torch.load(path, weights_only=True)
    assert raw["content_sha256"] == _reference_hash(model.state_dict()) == parameter_hash(raw["model"])
    # the hash does not depend on the device or on views
    state = {k: v.clone() for k, v in model.state_dict().items()}
    state["head.weight"] = state["head.weight"].t().contiguous().t()  # a non-contiguous view
    assert parameter_hash(state) == raw["content_sha256"]


def test_bytes_flipped_in_a_tensor_give_a_hash_mismatch(saved, tmp_path):
    path, _ = saved
    with zipfile.ZipFile(path) as z:
        info = max((i for i in z.infolist() if "/data/" in i.filename), key=lambda i: i.file_size)
    data = bytearray(path.read_bytes())
    # the record's data start: after its local header (30 bytes + name + extra field)
    name_len = int.from_bytes(data[info.header_offset + 26 : info.header_offset + 28], "little")
    extra_len = int.from_bytes(data[info.header_offset + 28 : info.header_offset + 30], "little")
    start = info.header_offset + 30 + name_len + extra_len
    for k in range(start + 100, start + 140):
        data[k] ^= 0x5A
    bad = tmp_path / "flipped.pth"
    bad.write_bytes(bytes(data))
    # torch itself reads the damaged tensor without complaint: only the hash notices
    assert torch.load(bad, weights_only=True)["model"].keys()
    with pytest.raises(CheckpointError, match=r"checkpoint '.*flipped.pth' is corrupted: content hash mismatch"):
        load_checkpoint(bad)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_bytes_flipped_in_the_middle_give_a_clear_error(saved, tmp_path, seed):
    path, _ = saved
    data = bytearray(path.read_bytes())
    rng = np.random.default_rng(seed)
    n = len(data)
    for k in rng.choice(np.arange(n // 4, 3 * n // 4), size=min(2000, n // 2), replace=False):
        data[k] ^= int(rng.integers(1, 256))
    bad = tmp_path / "noisy.pth"
    bad.write_bytes(bytes(data))
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(bad)
    msg = str(info.value)
    assert "noisy.pth" in msg and len(msg.splitlines()) == 1
    assert any(w in msg for w in ("content hash mismatch", "corrupt or truncated", "refused")), msg


def test_non_finite_parameters_are_named(tmp_path):
    cfg = load_config("tiny")
    model = Small()
    with torch.no_grad():
        model.head.weight[3, 4] = float("nan")
        model.scale[0] = float("inf")
    path = save_checkpoint(tmp_path / "nan.pth", model, cfg)
    with pytest.raises(CheckpointError, match=r"checkpoint '.*nan.pth' has non-finite values in scale, head.weight$"):
        load_checkpoint(path)
    # a bare state dict from other code is checked too
    torch.save(model.state_dict(), tmp_path / "bare.pth")
    with pytest.raises(CheckpointError, match="non-finite values in scale, head.weight"):
        load_checkpoint(tmp_path / "bare.pth")


def _format1_checkpoint(path, model, cfg, rng):
    """A checkpoint as format 1 wrote it: no content hash, numpy's RNG state as a numpy array."""
    from oaaformer.config import config_to_dict

    torch.save(
        {
            "format": "oaaformer-checkpoint",
            "format_version": 1,
            "model": model.state_dict(),
            "config": config_to_dict(cfg),
            "config_name": cfg.name,
            "step": 9,
            "optimizer": None,
            "scheduler": None,
            "extra": {"rng": rng},
        },
        path,
    )
    return path


def test_format1_checkpoints_load_without_a_hash_and_restore_their_rng(tmp_path):
    cfg = load_config("tiny")
    model = Small()
    random.seed(1)
    np.random.seed(2)
    torch.manual_seed(3)
    np.random.standard_normal()  # a cached gaussian in numpy's state
    legacy_rng = {
        "python": random.getstate(),
        "numpy": np.random.get_state(),
        "torch": torch.get_rng_state(),
        "cuda": None,
    }
    expected = (random.random(), np.random.standard_normal(3).tolist(), torch.rand(2).tolist())
    path = _format1_checkpoint(tmp_path / "old.pth", model, cfg, legacy_rng)
    with pytest.raises(Exception, match="numpy"):  # it needs numpy's array pickle...
        torch.load(path, weights_only=True)
    ck = load_checkpoint(path)  # ...which the restricted loader admits, for numeric arrays only
    assert "content_sha256" not in ck and ck["step"] == 9
    assert all(torch.equal(ck["model"][k], v) for k, v in model.state_dict().items())
    assert isinstance(ck["extra"]["rng"]["numpy"][1], np.ndarray)
    restore_rng_state(ck["extra"]["rng"])
    assert (random.random(), np.random.standard_normal(3).tolist(), torch.rand(2).tolist()) == expected


def test_upgrading_a_format1_checkpoint_keeps_everything(tmp_path, load_tool):
    upgrade = load_tool("upgrade_checkpoint")
    cfg = load_config("tiny")
    model = Small()
    np.random.seed(5)
    old = _format1_checkpoint(
        tmp_path / "old.pth",
        model,
        cfg,
        {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state(), "cuda": None},
    )
    sizes = upgrade.upgrade(old, tmp_path / "new.pth")
    assert sizes["after"] <= sizes["before"]  # numpy's RNG array costs more as a pickle than as ints
    raw = torch.load(tmp_path / "new.pth", weights_only=True)  # no allow-listed global needed
    assert raw["format_version"] == 2 and raw["content_sha256"] == _reference_hash(model.state_dict())
    assert raw["extra"]["rng"]["numpy"]["state"]["key"] == np.random.get_state()[1].tolist()


def test_format2_without_its_hash_is_corrupted(saved, tmp_path):
    path, _ = saved
    raw = torch.load(path, weights_only=True)
    del raw["content_sha256"]
    torch.save(raw, tmp_path / "nohash.pth")
    with pytest.raises(CheckpointError, match="nohash.pth' is corrupted: its content hash"):
        load_checkpoint(tmp_path / "nohash.pth")


def test_edited_parameters_are_caught_and_a_rewrite_rehashes(saved, tmp_path):
    path, _ = saved
    ck = load_checkpoint(path)
    ck["model"]["scale"] = ck["model"]["scale"] * 2
    torch.save(ck, tmp_path / "edited.pth")
    with pytest.raises(CheckpointError, match="content hash mismatch"):
        load_checkpoint(tmp_path / "edited.pth")
    write_checkpoint(tmp_path / "rewritten.pth", ck)  # a deliberate edit goes through write_checkpoint
    assert torch.equal(load_checkpoint(tmp_path / "rewritten.pth")["model"]["scale"], torch.full((64,), 2.0))


def test_save_stores_plain_data_only(tmp_path):
    cfg = load_config("tiny")
    rng = capture_rng_state()
    path = save_checkpoint(
        tmp_path / "a.pth",
        Small(),
        cfg,
        extra={
            "rng": rng,
            "arr": np.arange(3, dtype=np.uint32),
            "f": np.float64(0.5),
            "nested": {"t": (np.int64(2), [np.zeros((2, 2), np.float32)])},
        },
    )
    raw = torch.load(path, weights_only=True)  # no allow-list at all
    assert torch.equal(raw["extra"]["arr"], torch.tensor([0, 1, 2], dtype=torch.uint32))
    assert type(raw["extra"]["f"]) is float and raw["extra"]["nested"]["t"][0] == 2
    assert torch.equal(raw["extra"]["nested"]["t"][1][0], torch.zeros(2, 2))

    class Opaque:
        pass

    with pytest.raises(
        TypeError,
        match=r"save_checkpoint: extra\['nested'\]\['x'\] is a .*Opaque; a checkpoint "
        r"stores only tensors",
    ):
        save_checkpoint(tmp_path / "b.pth", Small(), cfg, extra={"nested": {"x": Opaque()}})
    with pytest.raises(TypeError, match="numpy.ndarray"):
        save_checkpoint(tmp_path / "b.pth", Small(), cfg, extra={"o": np.array([Opaque()], dtype=object)})
    assert not (tmp_path / "b.pth").exists()


def test_bytes_flipped_in_bundled_weights_are_caught(tmp_path):
    """2,000 random bytes flipped in the middle of a real exported (fp16) weights file."""
    from oaaformer.api import bundled_weights

    path = min(bundled_weights().values(), key=lambda p: p.stat().st_size)
    data = bytearray(path.read_bytes())
    rng = np.random.default_rng(7)
    n = len(data)
    for k in rng.choice(np.arange(n // 4, 3 * n // 4), size=2000, replace=False):
        data[k] ^= int(rng.integers(1, 256))
    bad = tmp_path / "damaged.pth"
    bad.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=r"damaged.pth' is (corrupted: content hash mismatch|corrupt or trunc)"):
        load_checkpoint(bad)

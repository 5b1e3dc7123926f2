"""oaaformer.io.checkpoint: round trip, self-description, atomic writes, readable failures."""

from __future__ import annotations

import os
import re
import stat

import pytest
import torch
from torch import nn

from oaaformer.config import config_from_dict, load_config
from oaaformer.io import CheckpointError, CheckpointMismatchError, load_checkpoint, load_state_checked, save_checkpoint


class Toy(nn.Module):
    """A model whose parameter shapes and names depend on the config, like the real one."""

    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg
        d = cfg.backbone.init_dim
        self.encoder = nn.Sequential(nn.Linear(3, d), nn.GroupNorm(min(cfg.backbone.group_norm, d), d))
        self.heads = nn.ModuleList(nn.Linear(d, d) for _ in range(cfg.backbone.num_stages))


def _train_a_step(model):
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=1, gamma=0.5)
    loss = sum(p.square().sum() for p in model.parameters())
    loss.backward()
    opt.step()
    sched.step()
    return opt, sched


def test_roundtrip_is_self_describing(tmp_path):
    torch.manual_seed(0)
    cfg = load_config("tiny", "backbone.neighbor_limits=[20, 21, 22]")
    model = Toy(cfg)
    opt, sched = _train_a_step(model)
    path = save_checkpoint(
        tmp_path / "run" / "last.pth",
        model,
        cfg,
        step=17,
        optimizer=opt,
        scheduler=sched,
        extra={"epoch": 3, "best_rr": 0.5},
    )
    ck = load_checkpoint(path)
    assert ck["format"] == "oaaformer-checkpoint" and ck["format_version"] == 2
    assert re.fullmatch(r"[0-9a-f]{64}", ck["content_sha256"])
    assert ck["step"] == 17 and ck["extra"] == {"epoch": 3, "best_rr": 0.5}
    assert ck["config_name"] == "tiny" and ck["voxel_size"] == cfg.backbone.init_voxel_size
    assert ck["units"] == "object" and ck["neighbor_limits"] == [20, 21, 22]
    import oaaformer

    assert ck["package_version"] == oaaformer.__version__ and ck["torch_version"] == str(torch.__version__)
    assert ck["git_sha"] is None or re.fullmatch(r"[0-9a-f]{40}", ck["git_sha"])
    assert config_from_dict(ck["config"]) == cfg  # the full config comes back
    # weights, optimiser and scheduler state come back exactly
    fresh = Toy(config_from_dict(ck["config"]))
    load_state_checked(fresh, ck)
    for (k, a), (k2, b) in zip(model.state_dict().items(), fresh.state_dict().items()):
        assert k == k2 and torch.equal(a, b)
    opt2 = torch.optim.Adam(fresh.parameters(), lr=1e-3)
    opt2.load_state_dict(ck["optimizer"])
    s1, s2 = opt.state_dict()["state"], opt2.state_dict()["state"]
    assert s1.keys() == s2.keys() and all(torch.equal(s1[i]["exp_avg"], s2[i]["exp_avg"]) for i in s1)
    assert ck["scheduler"]["last_epoch"] == 1 and ck["scheduler"]["_last_lr"] == sched.get_last_lr()
    # the whole file loads with the safe unpickler
    torch.load(path, weights_only=True)


def test_ddp_prefix_and_bare_state_dicts(tmp_path):
    cfg = load_config("tiny")
    model = Toy(cfg)
    wrapped = nn.Module()
    wrapped.module = model  # what DistributedDataParallel looks like from outside
    ck = load_checkpoint(save_checkpoint(tmp_path / "a.pth", wrapped, cfg))
    assert set(ck["model"]) == set(model.state_dict())
    # a bare state dict saved by other code, with DDP prefixes
    torch.save({f"module.{k}": v for k, v in model.state_dict().items()}, tmp_path / "bare.pth")
    bare = load_checkpoint(tmp_path / "bare.pth")
    assert bare["config"] is None and set(bare["model"]) == set(model.state_dict())
    load_state_checked(Toy(cfg), bare)


def _half_written_save(obj, fh):
    """torch.save that fails half-way (after bytes were written), as a full disk does."""
    fh.write(b"PK\x03\x04" + b"\x00" * 4096)
    raise RuntimeError("disk full (simulated)")


def test_atomic_write_leaves_nothing_behind(tmp_path, monkeypatch):
    cfg = load_config("tiny")
    model = Toy(cfg)
    path = tmp_path / "ckpt.pth"
    real_save = torch.save
    monkeypatch.setattr(torch, "save", _half_written_save)
    with pytest.raises(RuntimeError, match="simulated"):
        save_checkpoint(path, model, cfg, extra={"x": torch.zeros(1000)})
    assert list(tmp_path.iterdir()) == []  # neither the target nor a temporary file
    monkeypatch.setattr(torch, "save", real_save)
    save_checkpoint(path, model, cfg, step=1)
    before = path.read_bytes()
    monkeypatch.setattr(torch, "save", _half_written_save)
    with pytest.raises(RuntimeError, match="simulated"):
        save_checkpoint(path, model, cfg, step=2)
    monkeypatch.setattr(torch, "save", real_save)
    assert path.read_bytes() == before and [p.name for p in tmp_path.iterdir()] == ["ckpt.pth"]
    assert load_checkpoint(path)["step"] == 1


def test_corrupt_truncated_and_foreign_files(tmp_path):
    cfg = load_config("tiny")
    good = save_checkpoint(tmp_path / "good.pth", Toy(cfg), cfg)
    data = good.read_bytes()
    (tmp_path / "trunc.pth").write_bytes(data[: len(data) // 2])
    (tmp_path / "noise.pth").write_bytes(b"\x00\x01garbage" * 100)
    (tmp_path / "empty.pth").write_bytes(b"")
    torch.save([1, 2, 3], tmp_path / "list.pth")
    for name in ("trunc.pth", "noise.pth"):
        with pytest.raises(CheckpointError, match="corrupt or truncated"):
            load_checkpoint(tmp_path / name)
    with pytest.raises(CheckpointError, match="empty"):
        load_checkpoint(tmp_path / "empty.pth")
    with pytest.raises(CheckpointError, match="not an oaaformer checkpoint.*list"):
        load_checkpoint(tmp_path / "list.pth")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.pth")


def test_mismatched_config_lists_keys(tmp_path):
    cfg_a = load_config("tiny")  # 3 stages, init_dim 16
    cfg_b = load_config("tiny", "backbone.init_dim=8", "backbone.num_stages=4", "name=tiny-b")
    path = save_checkpoint(tmp_path / "a.pth", Toy(cfg_a), cfg_a)
    target = Toy(cfg_b)
    before = {k: v.clone() for k, v in target.state_dict().items()}
    with pytest.raises(CheckpointMismatchError) as info:
        load_state_checked(target, load_checkpoint(path))
    err = info.value
    msg = str(err)
    assert "checkpoint (config 'tiny'" in msg and "model (config 'tiny-b'" in msg
    assert err.missing == ["heads.3.bias", "heads.3.weight"]
    assert err.unexpected == []
    assert "encoder.0.weight" in err.mismatched and "heads.0.weight" in err.mismatched
    assert "2 missing key(s) [heads.3.bias, heads.3.weight]" in msg
    assert "encoder.0.weight: checkpoint (16, 3) vs model (8, 3)" in msg
    # nothing was loaded partially
    assert all(torch.equal(before[k], v) for k, v in target.state_dict().items())
    # and the reverse direction reports unexpected keys
    path_b = save_checkpoint(tmp_path / "b.pth", target, cfg_b)
    with pytest.raises(CheckpointMismatchError, match=r"unexpected key\(s\) \[heads.3.bias, heads.3.weight\]"):
        load_state_checked(Toy(cfg_a), load_checkpoint(path_b))


def test_save_rejects_bad_arguments(tmp_path):
    cfg = load_config("tiny")
    with pytest.raises(TypeError, match="save_checkpoint: cfg must be an oaaformer Config"):
        save_checkpoint(tmp_path / "x.pth", Toy(cfg), {"name": "tiny"})
    with pytest.raises(TypeError, match="save_checkpoint: model must be"):
        save_checkpoint(tmp_path / "x.pth", 42, cfg)
    assert list(tmp_path.iterdir()) == []


def test_checkpoint_config_named_for_bare_state(tmp_path):
    # the trainer passes the state dict and the stored config separately
    cfg_a, cfg_b = load_config("tiny"), load_config("tiny", "backbone.init_dim=8", "name=small")
    ck = load_checkpoint(
        save_checkpoint(tmp_path / "a.pth", Toy(cfg_a), cfg_a, extra={"rng": __import__("numpy").random.get_state()})
    )
    with pytest.raises(CheckpointMismatchError, match="checkpoint \\(config 'tiny'.*model \\(config 'small'"):
        load_state_checked(Toy(cfg_b), ck["model"], checkpoint_config=ck["config"])
    with pytest.raises(CheckpointMismatchError, match="checkpoint \\(config unknown\\) does not fit"):
        load_state_checked(Toy(cfg_b), ck["model"])


@pytest.mark.parametrize("umask, expected", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_checkpoint_mode_follows_the_umask(tmp_path, umask, expected):
    """Checkpoints get the mode open() would give (not mkstemp's private 0600): a shared run
    folder stays readable by the group when the user's umask says so."""
    cfg = load_config("tiny")
    old = os.umask(umask)
    try:
        path = save_checkpoint(tmp_path / "ckpt.pth", Toy(cfg), cfg, step=1)
    finally:
        os.umask(old)
    assert stat.S_IMODE(path.stat().st_mode) == expected

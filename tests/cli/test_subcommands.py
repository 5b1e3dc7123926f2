"""The ``oaaformer`` subcommands beyond register/demo/info: ``eval`` and ``train`` hand their
arguments to ``oaaformer.eval`` / ``oaaformer.train`` unchanged, ``export-weights`` writes the
inference weights of a checkpoint, ``bench`` times the ops and the network; the shared options
(--device, --threads, --set) behave alike everywhere."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from oaaformer.cli import COMMANDS, main

REPO = Path(__file__).resolve().parents[2]


def run(capfd, *argv):
    code = main([str(a) for a in argv])
    out, err = capfd.readouterr()
    return code, out, err


def help_of(capfd, *argv):
    with pytest.raises(SystemExit) as info:
        main([*argv, "--help"])
    assert info.value.code == 0
    return capfd.readouterr()[0]


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    from oaaformer.config import load_config
    from oaaformer.io import save_checkpoint
    from oaaformer.models import build_model

    cfg = load_config("tiny")
    torch.manual_seed(0)
    return save_checkpoint(tmp_path_factory.mktemp("ckpt") / "run.pth", build_model(cfg), cfg, step=7)


def test_top_level_help_lists_every_command(capfd):
    out = help_of(capfd)
    for command in COMMANDS:
        assert command in out, command
    assert set(COMMANDS) == {"register", "demo", "info", "eval", "train", "import-weights", "export-weights", "bench"}


def test_eval_help_is_the_eval_parser_under_its_new_name(capfd):
    out = help_of(capfd, "eval")
    assert out.startswith("usage: oaaformer eval")
    for flag in (
        "--benchmark",
        "--rotated",
        "--weights",
        "--estimator",
        "--samples",
        "--device",
        "--threads",
        "--set",
        "--combine",
    ):
        assert flag in out, flag
    assert "SPEC" not in out
    # the python -m form is the same parser under its own name
    from oaaformer.eval import build_parser

    def options(parser):
        return [(a.option_strings, a.dest, a.default, a.help) for a in parser._actions]

    assert options(build_parser()) == options(build_parser("oaaformer eval"))


def test_eval_errors_name_the_command(capfd):
    code, out, err = run(capfd, "eval", "--benchmark", "nope")
    assert code == 2 and out == ""
    assert err.startswith("oaaformer eval: error:") and "nope" in err and len(err.strip().splitlines()) == 1
    code, _, err = run(capfd, "eval", "--benchmark", "synthetic", "--threads", "0")
    assert code == 2 and "--threads must be >= 1" in err


def test_eval_runs_through_the_command(capfd, tmp_path):
    out_json = tmp_path / "r.json"
    code, out, err = run(
        capfd,
        "eval",
        "--benchmark",
        "synthetic",
        "--config",
        "tiny",
        "--max-pairs",
        "2",
        "--device",
        "cpu",
        "--no-progress",
        "--out",
        out_json,
        "--no-cache",
        "--estimator",
        "svd",
    )
    assert code == 0, err
    result = json.loads(out_json.read_text())
    assert result["summary"]["num_pairs"] == len(result["pairs"]) == 2
    assert result["estimator"] == "svd" and result["device"] == "cpu" and "wrote" in out


def test_train_help_and_errors_name_the_command(capfd, tmp_path):
    out = help_of(capfd, "train")
    assert out.startswith("usage: oaaformer train")
    for flag in ("--config", "--out", "--resume", "--init-weights", "--device", "--threads", "--set", "KEY=VALUE"):
        assert flag in out, flag
    with pytest.raises(SystemExit) as info:
        main(["train", "--config", "tiny", "--out", str(tmp_path / "run"), "--device", "tpu"])
    assert info.value.code == 2
    err = capfd.readouterr()[1]
    assert err.startswith("oaaformer train: error: --device must be cpu, cuda or cuda:N")
    assert not (tmp_path / "run").exists()


def test_train_takes_overrides_as_set_and_as_positionals(capfd, tmp_path):
    # an override reaches the config (and a bad value is refused before anything is written),
    # whichever way it is given
    for argv in (["--set", "train.warmup_steps=-1"], ["train.warmup_steps=-1"], ["--set", "train.bogus=1"]):
        with pytest.raises(SystemExit) as info:
            main(["train", "--config", "tiny", "--out", str(tmp_path / "run"), "--device", "cpu", *argv])
        assert info.value.code == 2
        err = capfd.readouterr()[1]
        assert ("warmup_steps" in err or "'bogus'" in err) and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "run" / "last.pth").exists()


def test_export_weights_writes_fp16_weights(capfd, tiny_checkpoint, tmp_path):
    from oaaformer.io import load_checkpoint

    code, out, err = run(capfd, "export-weights", tiny_checkpoint, tmp_path / "w", "--set", "coarse_matching.tau=0.03")
    assert code == 0, err
    w = load_checkpoint(tmp_path / "w.pth")
    assert w["config"]["coarse_matching"]["tau"] == 0.03 and w["step"] == 7
    assert all(v.dtype == torch.float16 for v in w["model"].values() if v.is_floating_point())
    assert f"wrote {tmp_path / 'w.pth'}" in out
    # the exported weights load as a model
    import oaaformer

    model = oaaformer.load_model(tmp_path / "w.pth", device="cpu")
    assert model.cfg.coarse_matching.tau == 0.03 and model.oaaformer_info.step == 7


def test_export_weights_split_join_and_refusals(capfd, tiny_checkpoint, tmp_path):
    code, _, err = run(capfd, "export-weights", tiny_checkpoint, tmp_path / "p" / "w", "--split-mb", "0.25")
    assert code == 0, err
    code, _, err = run(capfd, "export-weights", "--join", tmp_path / "p" / "w", tmp_path / "joined.pth")
    assert code == 0, err
    assert (tmp_path / "joined.pth").is_file()
    for argv, needle in (
        (["--set", "backbone.init_dim=32"], "only inference settings"),
        (["--set", "pose.bogus=1"], "unknown key(s) ['bogus'] in pose"),
        (["--split-mb", "0"], "--split-mb must be a positive number"),
    ):
        code, _, err = run(capfd, "export-weights", tiny_checkpoint, tmp_path / "x.pth", *argv)
        assert code == 2 and len(err.strip().splitlines()) == 1 and needle in err, (argv, err)
        assert not (tmp_path / "x.pth").exists()
    code, _, err = run(capfd, "export-weights", tmp_path / "missing.pth", tmp_path / "x.pth")
    assert code == 2 and "missing.pth" in err


def test_export_weights_tool_is_the_command(tiny_checkpoint, tmp_path):
    proc = subprocess.run(
        [sys.executable, str(REPO / "tools" / "export_weights.py"), str(tiny_checkpoint), str(tmp_path / "t.pth")],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "t.pth").is_file() and "wrote" in proc.stdout


def test_bench_help_and_a_short_run(capfd):
    out = help_of(capfd, "bench")
    for flag in ("--sections", "--repeats", "--points", "--pair", "--weights", "--device", "--threads", "--json"):
        assert flag in out, flag
    from oaaformer.ops import get_num_threads

    before = (torch.get_num_threads(), get_num_threads())
    code, out, err = run(
        capfd, "bench", "--repeats", "1", "--points", "3000", "--weights", "untrained", "--threads", "1", "--json"
    )
    assert code == 0, err
    assert (torch.get_num_threads(), get_num_threads()) == before  # --threads holds for the command only
    doc = json.loads(out)
    ops = [name for name, ms in doc["ops"]["rows"]]
    assert [o.split()[0] for o in ops] == ["grid_subsample", "radius_neighbors", "knn"]
    assert all(ms >= 0 for _, ms in doc["ops"]["rows"]) and doc["ops"]["points"] == 3000
    stages = [name for name, _ in doc["model"]["rows"]]
    assert stages[:5] == ["input", "backbone", "coarse", "fine", "estimator"]
    assert doc["model"]["device"] == "cpu" and doc["model"]["trained"] is False
    assert doc["model"]["points"] == [717, 717]
    # the total covers the stages it times
    rows = dict(doc["model"]["rows"])
    assert rows["forward total (without input)"] >= 0.9 * sum(rows[s] for s in stages[1:5])


def test_bench_table_and_bad_arguments(capfd):
    code, out, err = run(capfd, "bench", "--sections", "ops", "--repeats", "1", "--points", "2000")
    assert code == 0, err
    assert "| op" in out and "grid_subsample" in out and "median (ms)" in out
    for argv, needle in (
        (["--repeats", "0"], "--repeats must be >= 1"),
        (["--device", "tpu"], "cpu, cuda or cuda:N"),
        (["--threads", "0"], "--threads must be >= 1"),
        (["--pair", "moon"], "invalid choice"),
    ):
        code, _, err = run(capfd, "bench", *argv)
        assert code == 2 and len(err.strip().splitlines()) == 1 and needle in err, (argv, err)


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the refusal on a machine without CUDA")
def test_every_command_refuses_cuda_alike(capfd, tmp_path):
    """One device resolver: register, bench, eval and train say the same thing."""
    np = pytest.importorskip("numpy")
    np.save(tmp_path / "a.npy", np.random.default_rng(0).normal(size=(50, 3)))
    np.save(tmp_path / "b.npy", np.random.default_rng(1).normal(size=(50, 3)))
    messages = []
    for argv in (
        ["register", tmp_path / "a.npy", tmp_path / "b.npy"],
        ["bench", "--sections", "ops"],
        ["eval", "--benchmark", "synthetic"],
    ):
        code, _, err = run(capfd, *argv, "--device", "cuda")
        assert code == 2, err
        messages.append(err)
    with pytest.raises(SystemExit):
        main(["train", "--config", "tiny", "--out", str(tmp_path / "run"), "--device", "cuda"])
    messages.append(capfd.readouterr()[1])
    for err in messages:
        assert "--device 'cuda' requested, but CUDA is not available" in err, err

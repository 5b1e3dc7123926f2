"""Bad input over every entry point: the register CLI, the Python API, the eval CLI, the train
CLI and the ops. Each case must give a clean one-line error (the CLIs: exit code 2 and one
``error`` line on stderr, no traceback) quickly, and write or overwrite nothing.

The CLIs are called in-process (``main([...])``); every case runs in well under a second or two
except the few that load a model or read a checkpoint.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import signal
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from oaaformer import api, ops
from oaaformer.api import RegistrationInputError

TIME_LIMIT_S = 30  # a case that takes longer is doing the work it should have refused


def _tree(folder: Path) -> dict:
    """Every file under ``folder`` with its content hash and mtime (what a case must not change)."""
    return {
        str(p.relative_to(folder)): (hashlib.sha256(p.read_bytes()).hexdigest(), p.stat().st_mtime_ns)
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """Input files shared by the cases: a small object pair (metres), the same pair in
    millimetres, a checkpoint whose config has a negative voxel, one without training state."""
    from oaaformer.config import load_config
    from oaaformer.io.checkpoint import save_checkpoint
    from oaaformer.models import build_model

    d = tmp_path_factory.mktemp("inputs")
    pair = api.demo_pair(0)
    np.save(d / "src.npy", pair["src_points"])
    np.save(d / "ref.npy", pair["ref_points"])
    rng = np.random.default_rng(0)
    mm = rng.uniform(0, 3000.0, (2500, 3))  # 3 m of sparse points, in millimetres
    np.save(d / "mm_src.npy", mm)
    np.save(d / "mm_ref.npy", mm + 5.0)
    cfg = load_config("tiny")
    model = build_model(cfg)
    bad = dataclasses.replace(cfg, backbone=dataclasses.replace(cfg.backbone, init_voxel_size=-0.05))
    save_checkpoint(d / "negative_voxel.pth", model, bad, step=10)
    save_checkpoint(
        d / "negative_voxel_run.pth",
        model,
        bad,
        step=1,
        extra={"train_state": {"epoch": 0, "step_in_epoch": 1, "global_step": 1}},
    )
    save_checkpoint(d / "weights_only.pth", model, cfg, step=10)
    (d / "existing.txt").write_text("the user's file\n")
    return d


@pytest.fixture
def out_dir(tmp_path):
    """An output folder holding one file of the user's; checked unchanged after every case."""
    (tmp_path / "keep.txt").write_text("mine\n")
    before = _tree(tmp_path)
    yield tmp_path
    assert _tree(tmp_path) == before, "a refused call wrote or changed files"


def _one_line_error(text: str, *fragments: str) -> str:
    lines = [ln for ln in text.strip().splitlines() if ln.strip()]
    errors = [ln for ln in lines if "error" in ln]
    assert len(errors) == 1, f"expected one error line, got:\n{text}"
    assert "Traceback" not in text
    for frag in fragments:
        assert frag in errors[0], f"{frag!r} not in {errors[0]!r}"
    return errors[0]


# --------------------------------------------------------------------------- register CLI


def _register_cases(inp: Path):
    src, ref, mm_s, mm_r = (str(inp / n) for n in ("src.npy", "ref.npy", "mm_src.npy", "mm_ref.npy"))
    untrained = ["--weights", "untrained", "--device", "cpu"]
    return {
        "out_in_proc": ([src, ref, *untrained, "--out", "/proc/T.txt"], ["--out", "cannot write in folder '/proc'"]),
        "out_in_sys": ([src, ref, *untrained, "--out", "/sys/T.txt"], ["--out", "cannot write"]),
        "out_missing_folder": ([src, ref, *untrained, "--out", "{out}/no/such/T.txt"], ["does not exist"]),
        "out_exists": ([src, ref, *untrained, "--out", str(inp / "existing.txt")], ["exists", "--force"]),
        "out_bad_extension": ([src, ref, *untrained, "--out", "{out}/T.csv"], ["must end in .txt or .npy"]),
        "same_output_twice": (
            [src, ref, *untrained, "--out", "{out}/T.npy", "--save-aligned", "{out}/T.npy"],
            ["name the same file"],
        ),
        "voxel_negative": ([src, ref, *untrained, "--voxel-size", "-1"], ["--voxel-size must be a positive"]),
        "voxel_nan": ([src, ref, *untrained, "--voxel-size", "nan"], ["--voxel-size must be a positive"]),
        "voxel_tiny": (
            [src, ref, *untrained, "--voxel-size", "1e-12", "--out", "{out}/T.txt"],
            ["voxels at voxel_size=1e-12", "pass a voxel_size"],
        ),
        "millimetres": (
            [mm_s, mm_r, *untrained, "--out", "{out}/T.txt"],
            ["superpoints without voxel_size", "Pass voxel_size="],
        ),
        "missing_input": ([str(inp / "nope.ply"), ref, *untrained], ["nope.ply"]),
        "estimator": ([src, ref, *untrained, "--estimator", "icp"], ["invalid choice: 'icp'"]),
        "weights_missing": ([src, ref, "--weights", str(inp / "nope.pth"), "--device", "cpu"], ["does not exist"]),
        "weights_bad_config": (
            [src, ref, "--weights", str(inp / "negative_voxel.pth"), "--device", "cpu", "--out", "{out}/T.txt"],
            ["invalid config", "backbone.init_voxel_size must be a positive number"],
        ),
    }


REGISTER_CASES = sorted(_register_cases(Path("/")))


@pytest.mark.parametrize("case", REGISTER_CASES)
def test_register_cli(case, inputs, out_dir, capsys):
    from oaaformer.cli import main

    argv, fragments = _register_cases(inputs)[case]
    argv = [a.replace("{out}", str(out_dir)) for a in argv]
    before = _tree(inputs)
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        code = main(["register", *argv])
    assert time.perf_counter() - t0 < TIME_LIMIT_S
    err = capsys.readouterr().err
    assert code == 2, err
    _one_line_error(err, *fragments)
    assert _tree(inputs) == before  # inputs (and the user's existing.txt) untouched


def test_register_cli_help_lists_the_exit_codes(capsys):
    from oaaformer import cli

    with pytest.raises(SystemExit) as info:
        cli.main(["--help"])
    assert info.value.code == 0
    out = capsys.readouterr().out
    for code in ("0", "1", "2", "130"):
        assert any(line.split()[:1] == [code] for line in out.splitlines()), out
    assert "130" in cli.__doc__ and "interrupted" in cli.__doc__


def test_register_cli_prints_warnings_before_the_work(inputs, out_dir, capsys, monkeypatch):
    """A units warning is on stderr before the network runs, not after it."""
    from oaaformer import cli
    from oaaformer.models.oaaformer import OAAFormer

    seen = {}
    forward = OAAFormer.forward

    def spy(self, *args, **kwargs):
        seen["stderr_at_forward"] = capsys.readouterr().err
        return forward(self, *args, **kwargs)

    monkeypatch.setattr(OAAFormer, "forward", spy)
    src = np.load(inputs / "src.npy")
    np.save(out_dir / "small_src.npy", src * 0.05)  # an object far smaller than the model's voxels
    np.save(out_dir / "small_ref.npy", np.load(inputs / "ref.npy") * 0.05)
    out_dir_files = _tree(out_dir)
    code = cli.main(
        [
            "register",
            str(out_dir / "small_src.npy"),
            str(out_dir / "small_ref.npy"),
            "--weights",
            "untrained",
            "--device",
            "cpu",
            "--estimator",
            "svd",
            "--json",
        ]
    )
    assert code == 0
    assert "warning: src: the cloud spans" in seen["stderr_at_forward"]
    assert _tree(out_dir) == out_dir_files
    for name in ("small_src.npy", "small_ref.npy"):
        (out_dir / name).unlink()


# ------------------------------------------------------------------------------ python API


@pytest.fixture(scope="module")
def tiny():
    return api.load_model("untrained", config="tiny", device="cpu")


def _api_cases(inp: Path):
    pair = api.demo_pair(0)
    s, r = pair["src_points"], pair["ref_points"]
    mm_s, mm_r = np.load(inp / "mm_src.npy"), np.load(inp / "mm_ref.npy")
    reg = api.register
    return {
        "max_points_0": (lambda m: reg(s, r, model=m, max_points=0), "max_points must be an int >= 3, got 0"),
        "max_points_neg": (lambda m: reg(s, r, model=m, max_points=-1), "max_points must be an int >= 3, got -1"),
        "max_points_float": (lambda m: reg(s, r, model=m, max_points=2.5), "max_points must be an int >= 3, got 2.5"),
        "max_points_bool": (lambda m: reg(s, r, model=m, max_points=True), "max_points must be an int"),
        "seed_str": (lambda m: reg(s, r, model=m, seed="x"), "seed must be an int >= 0, got 'x'"),
        "seed_negative": (lambda m: reg(s, r, model=m, seed=-3), "seed must be an int >= 0, got -3"),
        "max_superpoints_0": (lambda m: reg(s, r, model=m, max_superpoints=0), "max_superpoints must be an int >= 1"),
        "voxel_zero": (lambda m: reg(s, r, model=m, voxel_size=0), "voxel_size must be a positive number"),
        "voxel_inf": (lambda m: reg(s, r, model=m, voxel_size=math.inf), "voxel_size must be a positive number"),
        "voxel_str": (lambda m: reg(s, r, model=m, voxel_size="1"), "voxel_size must be a positive number"),
        "voxel_1e-12": (lambda m: reg(s, r, model=m, voxel_size=1e-12), "voxels at voxel_size=1e-12"),
        "voxel_1e-6_mm": (lambda m: reg(mm_s, mm_r, model=m, voxel_size=1e-6), "superpoints with voxel_size=1e-06"),
        "millimetres": (lambda m: reg(mm_s, mm_r, model=m), "superpoints without voxel_size"),
        "estimator": (lambda m: reg(s, r, model=m, estimator="icp"), "estimator must be one of"),
        "batch_size": (lambda m: api.register_many([(s, r)], model=m, batch_size=0), "batch_size must be an int >= 1"),
        "one_point": (lambda m: reg(s[:1], r, model=m), "src has 1 point(s), need at least 3"),
        "bad_config_checkpoint": (
            lambda m: api.load_model(inp / "negative_voxel.pth", device="cpu"),
            "stores an invalid config: config: backbone.init_voxel_size must be a positive",
        ),
    }


API_CASES = sorted(
    [
        "max_points_0",
        "max_points_neg",
        "max_points_float",
        "max_points_bool",
        "seed_str",
        "seed_negative",
        "max_superpoints_0",
        "voxel_zero",
        "voxel_inf",
        "voxel_str",
        "voxel_1e-12",
        "voxel_1e-6_mm",
        "millimetres",
        "estimator",
        "batch_size",
        "one_point",
        "bad_config_checkpoint",
    ]
)


@pytest.mark.parametrize("case", API_CASES)
def test_python_api(case, inputs, tiny):
    call, message = _api_cases(inputs)[case]
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(RegistrationInputError) as info:
            call(tiny)
    assert time.perf_counter() - t0 < TIME_LIMIT_S
    text = str(info.value)
    assert message in text and "\n" not in text, text


def test_api_cases_are_all_parametrized(inputs):
    assert sorted(_api_cases(inputs)) == API_CASES


def test_build_model_and_collate_refuse_bad_arguments():
    from oaaformer.config import load_config
    from oaaformer.data import collate
    from oaaformer.models import build_model

    with pytest.raises(TypeError, match=r"^build_model: cfg must be an oaaformer Config .*got NoneType$"):
        build_model(None)
    with pytest.raises(TypeError, match="got int"):
        build_model(3)
    cfg = load_config("tiny")
    one = dict(src_points=np.zeros((1, 3)), ref_points=np.random.default_rng(0).random((50, 3)))
    with pytest.raises(ValueError, match=r"^collate: items\[0\]\['src_points'\] expected at least 2 points, got 1$"):
        collate([one], cfg)
    two = dict(src_points=np.random.default_rng(1).random((2, 3)), ref_points=one["ref_points"])
    assert collate([two], cfg)["lengths"][0].tolist() == [50, 2]  # the smallest cloud the model takes


def test_units_failures_are_never_a_success(tiny):
    """Kilometre-scale input (the units check fires) and voxel_size=1e6 (the clouds shrink inside
    the inlier radius, so every pose has all inliers): success False, confidence 0."""
    pair = api.demo_pair(0)
    s, r = pair["src_points"], pair["ref_points"]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        km = api.register(s * 1000.0, r * 1000.0, model=tiny, estimator="svd")
    assert any("sparser than the training data" in str(w.message) for w in caught)
    assert not km.success and km.confidence == 0.0 and "units check" in km.status
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        shrunk = api.register(s, r, model=tiny, estimator="svd", voxel_size=1e3)
    assert not shrunk.success and shrunk.confidence == 0.0
    assert "within the inlier radius" in shrunk.status
    extent = float(np.ptp(s, axis=0).max()) * shrunk.scale
    assert extent <= tiny.cfg.pose.acceptance_radius  # the independent reason


# ------------------------------------------------------------------------------- eval CLI

EVAL_CASES = {
    "out_in_proc": (["--out", "/proc/x.json"], ["--out", "cannot write in folder '/proc'"]),
    "cache_in_proc": (["--out", "{out}/r.json", "--cache-dir", "/proc/cache"], ["--cache-dir", "cannot create"]),
    "out_is_a_folder": (["--out", "{out}"], ["is a folder"]),
    "samples": (["--out", "{out}/r.json", "--samples", "7"], ["--samples expected one of"]),
    "max_pairs": (["--out", "{out}/r.json", "--max-pairs", "0"], ["max-pairs"]),
    "estimator": (["--out", "{out}/r.json", "--estimator", "icp"], ["unknown estimator 'icp'"]),
    "weights_bad_config": (
        ["--out", "{out}/r.json", "--weights", "{inputs}/negative_voxel.pth"],
        ["backbone.init_voxel_size must be a positive number"],
    ),
}


@pytest.mark.parametrize("case", sorted(EVAL_CASES))
def test_eval_cli(case, inputs, out_dir, capsys):
    from oaaformer.eval import main

    extra, fragments = EVAL_CASES[case]
    extra = [a.replace("{out}", str(out_dir)).replace("{inputs}", str(inputs)) for a in extra]
    t0 = time.perf_counter()
    code = main(
        ["--benchmark", "synthetic", "--config", "tiny", "--device", "cpu", "--no-progress", "--max-pairs", "1", *extra]
    )
    assert time.perf_counter() - t0 < TIME_LIMIT_S
    err = capsys.readouterr().err
    assert code == 2, err
    _one_line_error(err, *fragments)


def test_eval_cli_bad_benchmark(capsys):
    from oaaformer.eval import main

    assert main(["--benchmark", "nope"]) == 2
    _one_line_error(capsys.readouterr().err, "unknown benchmark 'nope'")


# ------------------------------------------------------------------------------ train CLI


@pytest.fixture
def keep_signal_handlers():
    """train's main() installs a SIGTERM handler for its run: restore the test process's."""
    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    yield
    for s, handler in saved.items():
        signal.signal(s, handler)


def _train_cases():
    limits = "backbone.neighbor_limits=[13,23,32]"
    base = ["--config", "tiny", "--device", "cpu", "--workers", "0", "--no-progress", limits]
    return {
        "out_in_proc": ([*base, "--out", "/proc/run"], ["--out", "cannot create folder '/proc/run'"]),
        "out_is_a_file": ([*base, "--out", "{out}/keep.txt"], ["is a file"]),
        "log_every_0": ([*base, "--out", "{out}/run", "--log-every", "0"], ["--log-every must be >= 1"]),
        "checkpoint_every_0": (
            [*base, "--out", "{out}/run", "--checkpoint-every", "0"],
            ["--checkpoint-every must be >= 1"],
        ),
        "max_steps_0": ([*base, "--out", "{out}/run", "--max-steps", "0"], ["--max-steps must be >= 1"]),
        "time_limit": ([*base, "--out", "{out}/run", "--time-limit", "-5"], ["--time-limit must be a positive"]),
        "negative_voxel_override": (
            [*base, "--out", "{out}/run", "backbone.init_voxel_size=-0.1"],
            ["config: backbone.init_voxel_size must be a positive number, got -0.1"],
        ),
        "unknown_preset": (["--config", "nope", "--out", "{out}/run"], ["unknown preset 'nope'"]),
        "resume_nothing": ([*base, "--out", "{out}/run", "--resume"], ["no checkpoint at"]),
        "resume_weights_only": (
            [*base, "--out", "{out}/ckpt", "--resume"],
            ["holds no training state", "--init-weights"],
        ),
        "resume_bad_config": (
            [*base, "--out", "{out}/bad", "--resume"],
            ["invalid config", "backbone.init_voxel_size must be a positive number"],
        ),
        "init_weights_missing": ([*base, "--out", "{out}/run", "--init-weights", "{out}/none.pth"], ["does not exist"]),
    }


@pytest.mark.parametrize("case", sorted(_train_cases()))
def test_train_cli(case, inputs, tmp_path, capsys, keep_signal_handlers):
    import shutil

    from oaaformer.train import main

    (tmp_path / "keep.txt").write_text("mine\n")
    (tmp_path / "ckpt").mkdir()
    shutil.copy(inputs / "weights_only.pth", tmp_path / "ckpt" / "last.pth")
    (tmp_path / "bad").mkdir()
    shutil.copy(inputs / "negative_voxel_run.pth", tmp_path / "bad" / "last.pth")
    before = _tree(tmp_path)
    argv, fragments = _train_cases()[case]
    argv = [a.replace("{out}", str(tmp_path)) for a in argv]
    t0 = time.perf_counter()
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert time.perf_counter() - t0 < TIME_LIMIT_S
    assert info.value.code == 2
    _one_line_error(capsys.readouterr().err, *fragments)
    assert _tree(tmp_path) == before, "a refused run wrote or changed files"
    assert not (tmp_path / "run").exists()


# ------------------------------------------------------------------------------------ ops

OPS_CASES = {
    "set_threads_0": (lambda: ops.set_num_threads(0), ValueError, "^set_num_threads: n must be >= 1, got 0"),
    "set_threads_str": (lambda: ops.set_num_threads("x"), TypeError, "^set_num_threads: n must be an int"),
    "set_threads_float": (lambda: ops.set_num_threads(1.5), TypeError, "^set_num_threads: n must be an int"),
    "knn_k0": (lambda: ops.knn(np.zeros((4, 3), np.float32), np.zeros((4, 3), np.float32), 0), ValueError, "k"),
    "grid_voxel_neg": (
        lambda: ops.grid_subsample(np.zeros((4, 3), np.float32), np.array([4]), -1.0),
        ValueError,
        "voxel_size",
    ),
    "radius_nan": (
        lambda: ops.radius_neighbors(
            np.zeros((4, 3), np.float32), np.zeros((4, 3), np.float32), np.array([4]), np.array([4]), float("nan"), 4
        ),
        ValueError,
        "radius",
    ),
    "fsr_threads_0": (lambda: _fsr(num_threads=0), ValueError, "^fsr: num_threads must be >= 1, got 0"),
    "fsr_threads_str": (lambda: _fsr(num_threads="4"), TypeError, "^fsr: num_threads must be an int"),
}


def _fsr(**kw):
    from oaaformer.registration import fsr

    p = np.random.default_rng(0).random((20, 3))
    return fsr(p, p + 1.0, **kw)


@pytest.mark.parametrize("case", sorted(OPS_CASES))
def test_ops(case):
    call, exc, pattern = OPS_CASES[case]
    with pytest.raises(exc, match=pattern) as info:
        call()
    assert "\n" not in str(info.value)


def test_ops_thread_env_var(monkeypatch):
    monkeypatch.setenv("OAAFORMER_NUM_THREADS", "zero")
    with pytest.raises(ValueError, match="OAAFORMER_NUM_THREADS must be an int >= 1, got 'zero'"):
        ops.get_num_threads()
    monkeypatch.setenv("OAAFORMER_NUM_THREADS", "100000")
    monkeypatch.setattr(ops._threads, "_warned_env", None)  # the warning comes once per value and process
    from oaaformer import _ext

    with pytest.warns(ops.ThreadCountWarning, match="using"):
        assert ops.get_num_threads() == _ext.hardware_threads()
    pts = np.random.default_rng(0).random((3000, 3), dtype=np.float32)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ops.ThreadCountWarning)
        idx = ops.knn(pts, pts, 1).indices  # capped, so it runs (100000 threads crashed OpenMP)
    np.testing.assert_array_equal(np.asarray(idx)[:, 0], np.arange(3000))

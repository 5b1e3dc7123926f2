"""``python -m oaaformer.eval`` end to end on the built-in synthetic benchmark with an untrained
tiny model (smoke mode), the FPFH baseline, the output cache and the bad-input messages."""

import csv
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from oaaformer.eval import PROG, main
from oaaformer.evaluation.weights import build_eval_model

BASE = ["--benchmark", "synthetic", "--config", "tiny", "--max-pairs", "4", "--device", "cpu", "--no-progress"]
SUMMARY_METRICS = ("fmr", "ir", "rr", "rre_iso", "rte_iso", "cd", "pir", "pop", "rre_mean_all", "rte_mean_all")
PAIR_METRICS = ("ir", "fmr", "rr", "rre", "rte", "rre_iso", "rte_iso", "cd", "pir", "pop", "num_corr", "pose_s")


class CountingBuilder:
    """The real model builder, counting how often a model is built and run."""

    def __init__(self):
        self.builds = 0
        self.forwards = 0

    def __call__(self, choice, device):
        model = build_eval_model(choice, device)
        self.builds += 1
        forward = model.forward

        def counted(*args, **kwargs):
            self.forwards += 1
            return forward(*args, **kwargs)

        model.forward = counted  # nn.Module.__call__ dispatches to the instance attribute
        return model


def _run(argv, builder=None):
    rc = main(argv, model_builder=builder)
    return rc


@pytest.fixture(scope="module", autouse=True)
def _no_bundled_weights(tmp_path_factory):
    """Smoke mode: these runs use the untrained tiny model whatever weights the package ships
    (the interim ``objects-tiny`` weights are bundled for the ``tiny`` config)."""
    import oaaformer.evaluation.weights as evm

    empty = tmp_path_factory.mktemp("no_bundled_weights")
    mp = pytest.MonkeyPatch()
    mp.setattr(evm, "bundled_weights_path", lambda name: empty / f"{name}.pth")
    yield
    mp.undo()


@pytest.fixture(scope="module")
def first_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("eval") / "svd.json"
    builder = CountingBuilder()
    rc = _run(BASE + ["--estimator", "svd", "--samples", "5000", "--out", str(out)], builder)
    assert rc == 0
    return out, json.loads(out.read_text()), builder


def test_smoke_run_writes_every_metric(first_run, capsys):
    out, res, builder = first_run
    assert builder.builds == 1 and builder.forwards == 4
    assert res["untrained"] is True and res["weights"] == "UNTRAINED (smoke mode)"
    assert "UNTRAINED" in res["method_label"]
    assert res["config_name"] == "tiny" and res["config"]["backbone"]["init_dim"] == 16
    assert res["version"] and res["num_pairs_total"] == 1000 and res["partial"] is True
    assert res["summary"]["num_pairs"] == 4 and len(res["pairs"]) == 4
    for k in SUMMARY_METRICS:
        assert k in res["summary"], k
    for row in res["pairs"]:
        for k in PAIR_METRICS:
            assert k in row, k
    assert res["cache"]["writes"] == 4 and res["cache"]["model_runs"] == 4
    assert all(res["timing"][k] is not None for k in ("data_s", "model_s", "pose_s"))
    # CSVs: summary row with every summary metric, one row per pair
    summary_csv = out.with_suffix(".csv")
    row = list(csv.DictReader(summary_csv.open()))[0]
    for k in SUMMARY_METRICS + ("benchmark", "estimator", "samples", "config_name", "time_model_s"):
        assert k in row, k
    assert float(row["ir"]) == pytest.approx(res["summary"]["ir"])
    rows = list(csv.DictReader(out.with_name(out.stem + "_pairs.csv").open()))
    assert len(rows) == 4 and all(k in rows[0] for k in PAIR_METRICS)
    assert len(rows[0]["transform_est"].split()) == 16
    scenes = list(csv.DictReader(out.with_name(out.stem + "_scenes.csv").open()))
    assert [r["scene"] for r in scenes] == ["all"] and float(scenes[0]["ir"]) == pytest.approx(res["summary"]["ir"])


def test_printed_table_is_labelled_untrained(first_run, tmp_path, capsys):
    cache = first_run[0].parent / ".eval_cache"
    rc = _run(
        BASE + ["--estimator", "svd", "--max-pairs", "1", "--out", str(tmp_path / "r.json"), "--cache-dir", str(cache)]
    )
    assert rc == 0
    text = capsys.readouterr().out
    assert "UNTRAINED (smoke mode)" in text
    for col in ("RRE (deg)", "RTE", "CD", "FMR (%)", "IR (%)", "RR (%)", "data", "model", "pose"):
        assert col in text


def test_cached_records_match_an_independent_recomputation(first_run):
    from oaaformer.data.synthetic import benchmark_dataset

    out, res, _ = first_run
    pairs = sorted((out.parent / ".eval_cache").glob("*/pairs/*.npz"))
    assert len(pairs) == 4
    ds = benchmark_dataset("synthetic")
    for path, row in zip(pairs, res["pairs"]):
        z = np.load(path)
        item = ds[row["index"]]
        np.testing.assert_allclose(z["transform_gt"], item["transform"], atol=1e-12)
        np.testing.assert_array_equal(z["src_points"], item["src_points"])
        # brute-force IR on the top-5000 correspondences (all of them here)
        order = np.argsort(-z["corr_scores"], kind="stable")[:5000]
        T = item["transform"]
        p = z["src_corr_points"][order].astype(np.float64)
        q = z["ref_corr_points"][order].astype(np.float64)
        res_ = np.sqrt(((p @ T[:3, :3].T + T[:3, 3] - q) ** 2).sum(1))
        assert row["ir"] == pytest.approx(float(np.mean(res_ < 0.1)) if len(p) else 0.0)
        assert row["num_corr"] == len(p)


def test_rerun_with_another_estimator_reuses_the_cache(first_run):
    out, res, _ = first_run
    for estimator, samples in (("fsr", 5000), ("lgr", 250), ("svd", 5000)):
        builder = CountingBuilder()
        other = out.with_name(f"{estimator}_{samples}.json")
        rc = _run(BASE + ["--estimator", estimator, "--samples", str(samples), "--out", str(other)], builder)
        assert rc == 0
        r2 = json.loads(other.read_text())
        assert builder.builds == 0 and builder.forwards == 0, estimator  # the network never ran
        assert r2["cache"]["hits"] == 4 and r2["cache"]["model_runs"] == 0
        assert r2["cache"]["key"] == res["cache"]["key"]
        assert r2["estimator"] == estimator
        for a, b in zip(res["pairs"], r2["pairs"]):
            assert b["num_corr"] == min(a["num_corr"], samples)
            if samples == 5000:  # IR does not depend on the estimator
                assert b["ir"] == a["ir"]
    same = json.loads(out.with_name("svd_5000.json").read_text())
    assert [p["rre"] for p in same["pairs"]] == [p["rre"] for p in res["pairs"]]


def test_no_cache_reruns_the_model(tmp_path):
    builder = CountingBuilder()
    rc = _run(
        BASE + ["--max-pairs", "1", "--estimator", "svd", "--no-cache", "--out", str(tmp_path / "r.json")], builder
    )
    assert rc == 0 and builder.forwards == 1
    assert not (tmp_path / ".eval_cache").exists()


def test_trained_weights_are_loaded_and_keyed(tmp_path):
    from oaaformer.config import load_config
    from oaaformer.io.checkpoint import save_checkpoint
    from oaaformer.models import build_model

    cfg = load_config("tiny")
    torch.manual_seed(3)
    ckpt = save_checkpoint(tmp_path / "tiny.pth", build_model(cfg), cfg)
    builder = CountingBuilder()
    out = tmp_path / "w.json"
    rc = _run(BASE + ["--max-pairs", "1", "--estimator", "svd", "--weights", str(ckpt), "--out", str(out)], builder)
    assert rc == 0 and builder.forwards == 1
    res = json.loads(out.read_text())
    assert res["untrained"] is False and res["weights"] == str(ckpt) and len(res["weights_sha256"]) == 64


def test_protocol_sections_come_from_the_evaluation_config(tmp_path):
    """A checkpoint saved with other pose / eval settings is scored with the evaluation's (the
    preset's, plus --set), while its network sections stay the checkpoint's."""
    from oaaformer.config import apply_overrides, load_config
    from oaaformer.evaluation.weights import choose_weights
    from oaaformer.io.checkpoint import save_checkpoint
    from oaaformer.models import build_model

    trained = apply_overrides(
        load_config("tiny"),
        ["pose.acceptance_radius=0.1", "eval.rre_threshold=15.0", "point_matching.num_iterations=7"],
    )
    ckpt = save_checkpoint(tmp_path / "tiny.pth", build_model(trained), trained)
    for overrides, radius in (
        ((), load_config("tiny").pose.acceptance_radius),
        (("pose.acceptance_radius=0.02",), 0.02),
    ):
        eval_cfg = load_config("tiny", *overrides)
        choice = choose_weights(
            str(ckpt), eval_cfg, "synthetic", allow_untrained=False, config_explicit=True, overrides=overrides
        )
        assert choice.model_cfg.pose.acceptance_radius == radius != 0.1
        assert choice.model_cfg.eval.rre_threshold == eval_cfg.eval.rre_threshold == 5.0
        assert choice.model_cfg.point_matching.num_iterations == 7  # the network's, from the checkpoint


@pytest.mark.open3d
def test_fpfh_baseline_and_its_cache(tmp_path):
    out = tmp_path / "fpfh.json"
    rc = _run(BASE + ["--method", "fpfh", "--estimator", "fsr", "--out", str(out)])
    assert rc == 0
    res = json.loads(out.read_text())
    assert res["method"] == "fpfh" and res["method_label"] == "FPFH + FSR" and res["weights"] is None
    assert res["summary"]["num_pairs"] == 4 and res["cache"]["writes"] == 4
    assert all(r["num_corr"] > 0 for r in res["pairs"])
    out2 = tmp_path / "fpfh_ransac.json"
    rc = _run(
        BASE + ["--method", "fpfh", "--estimator", "ransac", "--set", "pose.ransac_iterations=2000", "--out", str(out2)]
    )
    assert rc == 0
    res2 = json.loads(out2.read_text())
    assert res2["cache"]["hits"] == 4 and res2["cache"]["model_runs"] == 0
    # the label names the cap it ran with; the FPFH baseline runs RANSAC with the checkers by default
    assert res2["method_label"] == "FPFH + RANSAC-2k + checkers"
    assert [r["ir"] for r in res2["pairs"]] == [r["ir"] for r in res["pairs"]]
    out3 = tmp_path / "fpfh_ransac_plain.json"
    rc = _run(
        BASE
        + [
            "--method",
            "fpfh",
            "--estimator",
            "ransac",
            "--set",
            "pose.ransac_checkers=false",
            "--set",
            "pose.ransac_iterations=2000",
            "--out",
            str(out3),
        ]
    )
    assert rc == 0
    res3 = json.loads(out3.read_text())
    assert res3["method_label"] == "FPFH + RANSAC-2k" and res3["config"]["pose"]["ransac_checkers"] is False


def _bad_cases(tmp_path):
    from oaaformer.config import load_config
    from oaaformer.io.checkpoint import save_checkpoint
    from oaaformer.models import build_model

    cfg = load_config("tiny")
    wrong = save_checkpoint(tmp_path / "tiny.pth", build_model(cfg), cfg)
    empty = tmp_path / "empty_root"
    empty.mkdir()
    cases = [
        (["--benchmark", "nope"], "unknown benchmark 'nope'"),
        (["--benchmark", "synthetic", "--estimator", "icp"], "unknown estimator 'icp'"),
        (["--benchmark", "3dmatch"], "needs --data-root"),
        (["--benchmark", "3dmatch", "--data-root", str(tmp_path / "missing")], "does not exist"),
        (["--benchmark", "kitti", "--data-root", str(empty)], "no bundled weights"),
        (["--benchmark", "synthetic-scenes", "--weights", str(wrong)], "trained with config 'tiny' (voxel 0.05"),
        (["--benchmark", "synthetic", "--weights", "no-such-bundle"], "neither a file nor a bundled name"),
        (["--benchmark", "synthetic", "--scenes", "x"], "--scenes applies to 3dmatch and 3dlomatch only"),
        (["--benchmark", "synthetic", "--weights", str(tmp_path / "nope.pth")], "does not exist"),
        (["--benchmark", "synthetic", "--samples", "123"], "--samples expected one of"),
        (["--benchmark", "synthetic", "--samples", "many"], "invalid int value"),
        (["--benchmark", "synthetic", "--rotated"], "--rotated applies to 3dmatch and 3dlomatch"),
        (["--benchmark", "synthetic", "--method", "fpfh", "--estimator", "lgr"], "--method fpfh runs with"),
        (["--benchmark", "synthetic", "--method", "icp"], "unknown method"),
        (["--benchmark", "synthetic", "--config", "nope"], "unknown preset 'nope'"),
        (
            ["--benchmark", "3dmatch", "--data-root", str(empty), "--weights", str(wrong), "--config", "tiny"],
            "cannot open benchmark 3dmatch",
        ),
    ]
    if not torch.cuda.is_available():
        cases.append((["--benchmark", "synthetic", "--device", "cuda"], "CUDA is not available"))
    return cases


def test_bad_inputs_give_one_line_and_nonzero_exit(tmp_path, capsys):
    for argv, expected in _bad_cases(tmp_path):
        rc = _run(argv + ["--no-progress", "--out", str(tmp_path / "x.json")])
        err = capsys.readouterr().err
        assert rc == 2, argv
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert len(lines) == 1, (argv, err)
        assert lines[0].startswith(f"{PROG}: error: ") and expected in lines[0], (argv, lines[0])
        assert not (tmp_path / "x.json").exists()


def test_bad_input_subprocess_exit_status_and_no_traceback():
    p = subprocess.run(
        [sys.executable, "-m", "oaaformer.eval", "--benchmark", "nope"], capture_output=True, text=True, timeout=120
    )
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert p.stderr.strip().count("\n") == 0 and "unknown benchmark" in p.stderr


def test_bundled_weights_are_used_without_weights_argument(tmp_path, monkeypatch):
    import oaaformer.evaluation.weights as evm
    from oaaformer.config import load_config
    from oaaformer.io.checkpoint import save_checkpoint
    from oaaformer.models import build_model

    cfg = load_config("tiny")
    bundled = save_checkpoint(tmp_path / "weights" / "tiny.pth", build_model(cfg), cfg)
    looked_up = []
    monkeypatch.setattr(
        evm, "bundled_weights_path", lambda name: looked_up.append(name) or tmp_path / "weights" / f"{name}.pth"
    )
    out = tmp_path / "b.json"
    builder = CountingBuilder()
    assert _run(BASE + ["--max-pairs", "1", "--estimator", "svd", "--out", str(out)], builder) == 0
    res = json.loads(out.read_text())
    assert looked_up == ["tiny"] and res["weights_source"] == "bundled" and res["weights"] == str(bundled)
    assert res["untrained"] is False and builder.forwards == 1


def test_combine_prints_one_table_over_runs(first_run, tmp_path, capsys):
    out, res, _ = first_run
    other = tmp_path / "lgr.json"
    assert _run(BASE + ["--estimator", "lgr", "--out", str(other), "--cache-dir", str(out.parent / ".eval_cache")]) == 0
    capsys.readouterr()
    assert main(["--combine", str(out), str(other)]) == 0
    text = capsys.readouterr().out
    lines = text.splitlines()
    assert any("weighted SVD" in ln for ln in lines) and any("LGR" in ln for ln in lines)
    svd_row = next(ln for ln in lines if "weighted SVD" in ln)
    assert f"{res['summary']['rre_iso']:.3f}" in svd_row and f"{100 * res['summary']['ir']:.1f}" in svd_row
    assert main(["--combine", str(tmp_path / "missing.json")]) == 2
    assert "cannot read results file" in capsys.readouterr().err


def test_a_failing_pair_is_reported_and_scored_as_failure(first_run, tmp_path, monkeypatch, capsys):
    import oaaformer.evaluation.runner as runner

    out, res, _ = first_run
    real = runner.estimate
    calls = []

    def flaky(method, sel, pose_cfg, use_scores=True):  # the real estimator, failing on the 2nd pair
        calls.append(method)
        if len(calls) == 2:
            raise ValueError("injected estimator failure")
        return real(method, sel, pose_cfg, use_scores=use_scores)

    monkeypatch.setattr(runner, "estimate", flaky)
    other = tmp_path / "flaky.json"
    assert _run(BASE + ["--estimator", "svd", "--out", str(other), "--cache-dir", str(out.parent / ".eval_cache")]) == 0
    captured = capsys.readouterr()
    assert "pair 1: svd: ValueError: injected estimator failure" in captured.err
    assert "1 pair(s) failed with an error" in captured.out
    r = json.loads(other.read_text())
    assert r["errors"] == [{"index": 1, "error": "svd: ValueError: injected estimator failure"}]
    assert r["pairs"][1]["rr"] == 0.0 and r["pairs"][1]["transform_est"] == np.eye(4).tolist()
    assert [p["rre"] for k, p in enumerate(r["pairs"]) if k != 1] == [
        p["rre"] for k, p in enumerate(res["pairs"]) if k != 1
    ]


@pytest.mark.open3d
def test_synthetic_scenes_use_the_3dmatch_rr_protocol(tmp_path):
    from oaaformer.data.synthetic import benchmark_dataset
    from oaaformer.metrics import info_rmse_squared, overlap_information_matrix

    out = tmp_path / "scenes.json"
    rc = _run(
        [
            "--benchmark",
            "synthetic-scenes",
            "--max-pairs",
            "1",
            "--method",
            "fpfh",
            "--estimator",
            "fsr",
            "--set",
            "backbone.init_voxel_size=0.05",
            "--device",
            "cpu",
            "--no-progress",
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    res = json.loads(out.read_text())
    (row,) = res["pairs"]
    item = benchmark_dataset("synthetic-scenes")[0]
    T_est, T_gt = np.array(row["transform_est"]), item["transform"]
    info = overlap_information_matrix(item["src_points"], item["ref_points"], T_gt, 0.05)
    assert info[0, 0] > 100  # a real overlap
    e2 = info_rmse_squared(T_est, T_gt, info)
    assert row["rmse"] == pytest.approx(np.sqrt(e2), rel=1e-9) and row["rr"] == float(e2 < 0.04)
    assert res["summary"]["rr"] == row["rr"] and "info-matrix" in res["summary"]["rr_protocol"]


@pytest.mark.gpu
def test_eval_on_cuda_agrees_with_cpu(tmp_path):
    # The network (not Open3D, absent on the GPU machine) on CUDA; the estimator and metrics run on
    # the host either way. Float differences may flip a few correspondences, hence the tolerances.
    runs = {}
    for dev in ("cpu", "cuda"):
        out = tmp_path / f"{dev}.json"
        rc = _run(
            [
                "--benchmark",
                "synthetic",
                "--config",
                "tiny",
                "--max-pairs",
                "2",
                "--estimator",
                "svd",
                "--device",
                dev,
                "--no-progress",
                "--no-cache",
                "--out",
                str(out),
            ]
        )
        assert rc == 0
        runs[dev] = json.loads(out.read_text())
    assert runs["cuda"]["device"] == "cuda"
    for a, b in zip(runs["cpu"]["pairs"], runs["cuda"]["pairs"]):
        assert abs(a["num_corr"] - b["num_corr"]) <= max(2, 0.1 * a["num_corr"])
        assert abs(a["ir"] - b["ir"]) <= 0.05

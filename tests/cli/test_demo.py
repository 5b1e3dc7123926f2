"""``oaaformer demo`` end to end: built-in pair, bundled weights (or the UNTRAINED-labelled model
until they exist), the estimate vs the ground truth, and a figure. One run, checked in place."""

from __future__ import annotations

import json

import numpy as np
import pytest

from oaaformer import api
from oaaformer.cli import main
from oaaformer.metrics import transform_errors


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    import io
    from contextlib import redirect_stderr, redirect_stdout

    stdout, stderr = io.StringIO(), io.StringIO()
    with redirect_stdout(stdout), redirect_stderr(stderr):
        code = main(["demo", "--viz", str(out / "demo.png"), "--json"])
    return code, stdout.getvalue(), stderr.getvalue(), out / "demo.png"


@pytest.mark.viz
def test_demo_end_to_end(demo_run):
    code, out, err, png = demo_run
    assert code == 0, err
    doc = json.loads(out)
    gt = api.demo_pair(0)["transform"]
    np.testing.assert_allclose(np.array(doc["demo"]["gt_transform"]), gt)  # the built-in pair
    T = np.array(doc["transform"])
    rre, rte = transform_errors(T, gt)  # recomputed from the printed numbers
    assert doc["demo"]["rre"] == pytest.approx(rre) and doc["demo"]["rte"] == pytest.approx(rte)
    assert doc["demo"]["registered"] == (rre < 5.0 and rte < 0.1)  # the synthetic config's RR thresholds
    used = api.demo_weights_name()
    assert doc["device"] == "cpu" and doc["config"] == api.BUNDLED.get(used, "synthetic")
    trained = used != api.UNTRAINED
    assert doc["trained"] is trained
    if not trained:
        assert doc["weights"] == "UNTRAINED" and "UNTRAINED" in err
    # the figure
    from matplotlib import image as mimage

    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = mimage.imread(png)
    assert img.shape[1] > 1000 and (img[..., :3] < 0.95).any(axis=-1).mean() > 0.02


@pytest.mark.viz
def test_demo_refuses_to_overwrite(demo_run, capfd):
    png = demo_run[3]
    before = png.read_bytes()
    assert main(["demo", "--viz", str(png)]) == 2
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "exists; pass --force" in err[0]
    assert png.read_bytes() == before


@pytest.mark.viz
def test_demo_accuracy_with_bundled_weights(demo_run):
    if "objects" not in api.bundled_weights():
        pytest.skip(
            "needs bundled weights oaaformer/weights/objects.pth (absent from this checkout): "
            "the demo's accuracy check runs once they exist"
        )
    doc = json.loads(demo_run[1])
    assert doc["demo"]["registered"] and doc["success"], doc["demo"]


def test_interim_objects_tiny_weights_register_most_demo_pairs():
    """The interim CPU-trained weights (docs/model_card.md: RR 77% on 100 `synthetic` pairs) are a
    real model: they register most of the first demo pairs, which random weights never do."""
    if "objects-tiny" not in api.bundled_weights():
        pytest.skip("needs oaaformer/weights/objects-tiny.pth (the interim CPU-trained demo weights)")
    registered = [api.run_demo(seed=s, weights="objects-tiny")["metrics"]["registered"] for s in range(8)]
    with pytest.warns(api.OAAFormerWarning, match="UNTRAINED"):
        untrained = [api.run_demo(seed=s, weights="untrained")["metrics"]["registered"] for s in range(8)]
    assert sum(registered) >= 4 and sum(registered) > sum(untrained), (registered, untrained)

"""No code from a user's file runs: every place that unpickles a file refuses a payload whose
``__reduce__`` would write a marker file, with one clear error naming the file; real files (bundled
weights, 3DMatch fragments, GeoTransformer/Predator metadata) still load to the same values as an
unrestricted load of the same trusted file."""

from __future__ import annotations

import glob
import pickle

import numpy as np
import pytest
import torch

from oaaformer.io import load_checkpoint, read_points
from oaaformer.io.safe_pickle import UnsafeFileError

TINY_LIMITS = "backbone.neighbor_limits=[13,23,32]"


class WritesMarker:
    """Unpickling this runs ``exec``, which writes ``marker``: what a crafted file does."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (exec, (f"open({self.marker!r}, 'w').write('code ran')",))


@pytest.fixture
def marker(tmp_path):
    path = tmp_path / "MARKER"
    # the payload is live: an unrestricted unpickle does run it
    live = tmp_path / "live"
    pickle.loads(pickle.dumps(WritesMarker(live)))
    assert live.read_text() == "code ran"
    return path


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    from oaaformer.config import load_config
    from oaaformer.io import save_checkpoint
    from oaaformer.models import build_model

    cfg = load_config("tiny", TINY_LIMITS)
    torch.manual_seed(0)
    return save_checkpoint(
        tmp_path_factory.mktemp("w") / "tiny.pth",
        build_model(cfg),
        cfg,
        step=3,
        extra={"train_state": {"epoch": 0, "step_in_epoch": 3, "global_step": 3, "best_metric": None, "history": []}},
    )


def _tampered_checkpoint(good, dest, marker):
    """A real checkpoint with the payload slipped into its extra entries."""
    ckpt = torch.load(good, weights_only=True)
    ckpt["extra"]["note"] = WritesMarker(marker)
    torch.save(ckpt, dest)
    return dest


def _payload_points(dest, marker, layout):
    if layout == "object":  # the payload inside a numpy object array, 3DMatch's legacy torch layout
        arr = np.empty(1, dtype=object)
        arr[0] = WritesMarker(marker)
        torch.save(arr, dest, _use_new_zipfile_serialization=False)
    else:
        torch.save({"points": WritesMarker(marker)} if layout == "dict" else WritesMarker(marker), dest)
    return dest


def _assert_refused(text: str, name: str):
    assert name in text and "refused" in text and "run code" in text, text


# ---------------------------------------------------------------------------- 1. the points loader


@pytest.mark.parametrize("layout", ["bare", "dict", "object"])
def test_register_refuses_a_crafted_point_file(tmp_path, marker, capfd, layout):
    from oaaformer.cli import main

    evil = _payload_points(tmp_path / "e.pth", marker, layout)
    np.save(tmp_path / "ref.npy", np.random.default_rng(0).normal(size=(100, 3)))
    code = main(["register", str(evil), str(tmp_path / "ref.npy"), "--weights", "untrained"])
    err = capfd.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "Traceback" not in err, err
    _assert_refused(err, "e.pth")
    assert not marker.exists()
    with pytest.raises(UnsafeFileError, match="e.pth"):
        read_points(evil)
    assert not marker.exists()


# ----------------------------------------------- 2.-5. checkpoints: --weights, load_model, train


def test_weights_option_refuses_a_crafted_checkpoint(tmp_path, marker, capfd, tiny_checkpoint):
    from oaaformer.cli import main

    evil = _tampered_checkpoint(tiny_checkpoint, tmp_path / "evil.pth", marker)
    pts = np.random.default_rng(0).normal(size=(100, 3))
    np.save(tmp_path / "a.npy", pts)
    np.save(tmp_path / "b.npy", pts + 0.1)
    code = main(["register", str(tmp_path / "a.npy"), str(tmp_path / "b.npy"), "--weights", str(evil)])
    err = capfd.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1, err
    _assert_refused(err, "evil.pth")
    assert "builtins.exec" in err or "exec" in err
    assert not marker.exists()


def test_load_model_refuses_a_crafted_checkpoint(tmp_path, marker, tiny_checkpoint):
    import oaaformer
    from oaaformer.io import CheckpointError

    evil = _tampered_checkpoint(tiny_checkpoint, tmp_path / "evil.pth", marker)
    with pytest.raises(CheckpointError, match="refused to load .*evil.pth.*run code") as info:
        oaaformer.load_model(weights=str(evil), device="cpu")
    assert isinstance(info.value, UnsafeFileError)
    assert not marker.exists()


def _train(tmp_path, *args):
    from oaaformer.train import main

    return main(
        [
            "--config",
            "tiny",
            "--device",
            "cpu",
            "--workers",
            "0",
            "--no-progress",
            *args,
            TINY_LIMITS,
            "train.iterations_per_epoch=1",
        ]
    )


def test_train_resume_refuses_a_crafted_last_checkpoint(tmp_path, marker, capsys, tiny_checkpoint):
    run = tmp_path / "run"
    run.mkdir()
    _tampered_checkpoint(tiny_checkpoint, run / "last.pth", marker)
    with pytest.raises(SystemExit) as info:
        _train(tmp_path, "--out", str(run), "--resume")
    assert info.value.code == 2
    _assert_refused(capsys.readouterr().err, "last.pth")
    assert not marker.exists()


@pytest.mark.parametrize("option", ["--init-weights", "--resume-weights"])
def test_train_weights_options_refuse_a_crafted_checkpoint(tmp_path, marker, capsys, tiny_checkpoint, option):
    evil = _tampered_checkpoint(tiny_checkpoint, tmp_path / "evil.pth", marker)
    with pytest.raises(SystemExit) as info:
        _train(tmp_path, "--out", str(tmp_path / "run"), option, str(evil))
    assert info.value.code == 2
    _assert_refused(capsys.readouterr().err, "evil.pth")
    assert not marker.exists()


def test_a_bare_payload_as_weights_is_refused(tmp_path, marker):
    torch.save(WritesMarker(marker), tmp_path / "bare.pth")
    with pytest.raises(UnsafeFileError, match="bare.pth"):
        load_checkpoint(tmp_path / "bare.pth")
    assert not marker.exists()


# ---------------------------------------------------- 6. metadata pkl, 7. fragments under a root


@pytest.mark.parametrize(
    "reader", ["read_3dmatch_metadata", "read_geotr_3dmatch_pkl", "read_predator_3dmatch_pkl", "read_geotr_kitti_pkl"]
)
@pytest.mark.parametrize("protocol", [2, pickle.HIGHEST_PROTOCOL])
def test_metadata_pickles_refuse_a_payload(tmp_path, marker, reader, protocol):
    from oaaformer.data import formats

    evil = tmp_path / "train.pkl"
    evil.write_bytes(
        pickle.dumps([{"scene_name": "s", "frag_id0": 0, "frag_id1": WritesMarker(marker)}], protocol=protocol)
    )
    with pytest.raises(UnsafeFileError, match=r"train.pkl.*pickled reference to builtins.exec.*run code"):
        getattr(formats, reader)(evil)
    assert not marker.exists()


@pytest.mark.parametrize("layout", ["bare", "object"])
def test_fragments_refuse_a_payload(tmp_path, marker, layout):
    """A fragment under a Predator-layout data root, as the 3DMatch datasets read it."""
    from oaaformer.data.formats import load_fragment

    scene = tmp_path / "test" / "7-scenes-redkitchen"
    scene.mkdir(parents=True)
    frag = _payload_points(scene / "cloud_bin_0.pth", marker, layout)
    with pytest.raises(UnsafeFileError, match=r"load_fragment: refused to load .*cloud_bin_0.pth"):
        load_fragment(frag)
    assert not marker.exists()


# ---------------------------------------------------------------- real files load as they did


def test_bundled_weights_load_to_the_same_tensors():
    from oaaformer.api import bundled_weights

    weights = bundled_weights()
    assert set(weights) >= {"scenes", "objects"}
    for name, path in weights.items():
        safe = load_checkpoint(path)
        trusted = torch.load(path, map_location="cpu", weights_only=False)  # a file we ship
        assert safe["format_version"] == 2 and safe["config"] == trusted["config"], name
        assert safe["model"].keys() == trusted["model"].keys()
        for key, value in trusted["model"].items():
            assert value.dtype == torch.float16  # the exported weights stay fp16
            assert torch.equal(safe["model"][key], value), (name, key)
        # the file needs no allow-listed global at all
        torch.load(path, map_location="cpu", weights_only=True)


def test_shared_fragments_load_to_the_same_arrays(shared_data):
    from oaaformer.data.formats import load_fragment

    files = sorted(glob.glob(str(shared_data / "3dmatch" / "**" / "*.pth"), recursive=True))
    assert len(files) > 100
    for path in files[::9]:
        trusted = torch.load(path, weights_only=False)  # a numpy pickle inside torch's legacy layout
        assert isinstance(trusted, np.ndarray) and trusted.dtype == np.float64
        np.testing.assert_array_equal(read_points(path), trusted)
        np.testing.assert_array_equal(load_fragment(path), trusted.astype(np.float32))


def _assert_same_data(a, b, where="root"):
    assert type(a) is type(b), where
    if isinstance(a, dict):
        assert list(a) == list(b), where
        for k in a:
            _assert_same_data(a[k], b[k], f"{where}[{k!r}]")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            _assert_same_data(x, y, f"{where}[{i}]")
    elif isinstance(a, (np.ndarray, np.generic)):
        assert a.dtype == b.dtype and np.shape(a) == np.shape(b), where
        np.testing.assert_array_equal(a, b)
    else:
        assert a == b or (a != a and b != b), where


def test_shared_metadata_pickles_load_to_the_same_data(shared_data):
    from oaaformer.io.safe_pickle import load_pickle

    files = sorted(glob.glob(str(shared_data / "*" / "metadata" / "**" / "*.pkl"), recursive=True))
    assert len(files) >= 9
    for path in files:
        with open(path, "rb") as fh:
            trusted = pickle.load(fh)
        _assert_same_data(load_pickle(path, caller="test", what="metadata"), trusted)


def test_shared_metadata_records_are_unchanged(shared_data):
    from oaaformer.data import formats

    meta = shared_data / "3dmatch" / "metadata"
    geo = formats.read_3dmatch_metadata(meta / "geotransformer" / "3DMatch.pkl")
    pred = formats.read_3dmatch_metadata(meta / "predator" / "3DMatch.pkl")
    with open(meta / "geotransformer" / "3DMatch.pkl", "rb") as fh:
        trusted = pickle.load(fh)
    assert len(geo) == len(trusted) == 1623 and len(pred) == 1623
    for rec, raw in zip(geo[::50], trusted[::50]):
        np.testing.assert_array_equal(rec["transform"][:3, :3], raw["rotation"])
        np.testing.assert_array_equal(rec["transform"][:3, 3], raw["translation"])
        assert rec["ref_frame"] == raw["frag_id0"] and rec["overlap"] == raw["overlap"]

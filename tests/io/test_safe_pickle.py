"""oaaformer.io.safe_pickle: numeric numpy data round-trips through every pickle protocol and
both torch layouts; everything else (other globals, object/structured dtypes, numpy subclasses,
dtype states that smuggle in fields) is refused before numpy sees it."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch

from oaaformer.io.safe_pickle import UnreadableFileError, UnsafeFileError, load_pickle, torch_load


def _load(path):
    return load_pickle(path, caller="reader", what="test data")


def _plain_data():
    return {
        "c": np.arange(12.0).reshape(3, 4),
        "fortran": np.asfortranarray(np.arange(12, dtype=np.int16).reshape(3, 4)),
        "big_endian": np.arange(5, dtype=">u4"),
        "empty": np.zeros((0, 3), np.float32),
        "bools": np.array([True, False]),
        "complex": np.array([1 + 2j], np.complex64),
        "scalars": [np.float64(0.25), np.int64(-3), np.bool_(True), np.float32(1.5)],
        "plain": (1, 2.5, None, "text", b"\x00\xffbytes", b""),
        7: [[], {}],
    }


def _assert_same(a, b):
    assert type(a) is type(b)
    if isinstance(a, dict):
        assert list(a) == list(b)
        for k in a:
            _assert_same(a[k], b[k])
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            _assert_same(x, y)
    elif isinstance(a, (np.ndarray, np.generic)):
        assert a.dtype == b.dtype and np.shape(a) == np.shape(b)
        np.testing.assert_array_equal(a, b)
        if isinstance(a, np.ndarray):
            assert a.flags.f_contiguous == b.flags.f_contiguous and b.flags.writeable
    else:
        assert a == b


@pytest.mark.parametrize("protocol", range(pickle.HIGHEST_PROTOCOL + 1))
def test_numeric_data_round_trips_in_every_protocol(tmp_path, protocol):
    data = _plain_data()
    (tmp_path / "d.pkl").write_bytes(pickle.dumps(data, protocol=protocol))
    _assert_same(data, _load(tmp_path / "d.pkl"))


@pytest.mark.parametrize("zipfile", [True, False])
def test_torch_files_of_numpy_arrays_and_tensors(tmp_path, zipfile):
    data = {"points": np.arange(9.0).reshape(3, 3), "t": torch.arange(4), "n": [np.float32(2.0)]}
    torch.save(data, tmp_path / "d.pth", _use_new_zipfile_serialization=zipfile)
    out = torch_load(tmp_path / "d.pth", caller="reader", what="test data")
    np.testing.assert_array_equal(out["points"], data["points"])
    assert type(out["points"]) is np.ndarray and torch.equal(out["t"], data["t"])
    assert out["n"][0] == np.float32(2.0) and out["n"][0].dtype == np.float32


def test_shared_references_and_cycles_survive(tmp_path):
    arr = np.ones(3)
    inner = [arr]
    data = {"a": inner, "b": inner}
    data["self"] = data
    (tmp_path / "d.pkl").write_bytes(pickle.dumps(data, protocol=2))
    out = _load(tmp_path / "d.pkl")
    assert out["a"] is out["b"] and out["self"] is out and type(out["a"][0]) is np.ndarray


@pytest.mark.parametrize(
    "value, what",
    [
        (np.array([1, "x"], dtype=object), "dtype object"),
        (np.zeros(2, dtype=[("a", "f4"), ("b", "i4")]), "dtype"),
        (np.array(["ab"]), "dtype <U2"),
        (np.ma.masked_array([1.0, 2.0]), "numpy"),
        (np.recarray((2,), dtype=[("a", "f8")]), "numpy"),
        ({1, 2}, "pickled reference to builtins.set"),
        (pickle.PickleBuffer, "pickled reference to pickle.PickleBuffer"),
    ],
)
def test_other_numpy_and_python_objects_are_refused(tmp_path, value, what):
    (tmp_path / "d.pkl").write_bytes(pickle.dumps({"x": value}, protocol=2))
    with pytest.raises(UnsafeFileError, match=r"reader: refused to load .*d.pkl.*\(test data\)") as info:
        _load(tmp_path / "d.pkl")
    assert what in str(info.value)


class _CraftedDtype:
    """Pickles as numpy's dtype pickle with a chosen ``__setstate__`` state."""

    def __init__(self, state, code="f8"):
        self.state, self.code = state, code

    def __reduce__(self):
        return (np.dtype, (self.code, False, True), self.state)


class _CraftedArray:
    """Pickles as numpy's array pickle (``_reconstruct`` + ``__setstate__``) with chosen parts."""

    def __init__(self, shape, dtype, raw):
        self.shape, self.dtype, self.raw = shape, dtype, raw

    def __reduce__(self):
        reconstruct = np.arange(1).__reduce__()[0]  # numpy's own _reconstruct, whatever its module
        return (reconstruct, (np.ndarray, (0,), b"b"), (1, self.shape, self.dtype, False, self.raw))


PLAIN_F8_STATE = (3, "<", None, None, None, -1, -1, 0)


def test_the_crafted_pickles_match_numpys_own(tmp_path):
    """The crafting helpers write what numpy writes, so the refusals below test the real format."""
    arr = np.arange(3.0)
    crafted = pickle.dumps(_CraftedArray((3,), _CraftedDtype(PLAIN_F8_STATE), arr.tobytes()), protocol=2)
    assert crafted == pickle.dumps(arr, protocol=2)
    (tmp_path / "d.pkl").write_bytes(crafted)
    np.testing.assert_array_equal(_load(tmp_path / "d.pkl"), arr)


def test_a_dtype_state_with_object_fields_is_refused(tmp_path):
    """numpy's own dtype.__setstate__ accepts fields holding objects on a float dtype, flags saying
    otherwise: building an array from raw bytes with it would forge object pointers."""
    evil = _CraftedDtype((3, "|", None, ("a",), {"a": (np.dtype("f8"), 0)}, 8, 1, 0))
    (tmp_path / "d.pkl").write_bytes(pickle.dumps(_CraftedArray((1,), evil, b"\x01" * 8), protocol=2))
    with pytest.raises(UnsafeFileError, match="more than a plain numeric dtype"):
        _load(tmp_path / "d.pkl")
    torch.save(_CraftedArray((1,), evil, b"\x01" * 8), tmp_path / "d.pth")
    with pytest.raises(UnsafeFileError, match="more than a plain numeric dtype"):
        torch_load(tmp_path / "d.pth", caller="reader", what="test data")


@pytest.mark.parametrize("code", ["O", "V8", "U2", "M8[s]"])
def test_non_numeric_dtype_codes_are_refused(tmp_path, code):
    (tmp_path / "d.pkl").write_bytes(
        pickle.dumps(_CraftedArray((1,), _CraftedDtype(PLAIN_F8_STATE, code), b"\x00" * 8), protocol=2)
    )
    with pytest.raises(UnsafeFileError, match="not a plain numeric dtype"):
        _load(tmp_path / "d.pkl")


def test_array_data_of_the_wrong_length_is_refused(tmp_path):
    crafted = _CraftedArray((4,), _CraftedDtype(PLAIN_F8_STATE), np.arange(3.0).tobytes())
    (tmp_path / "d.pkl").write_bytes(pickle.dumps(crafted, protocol=2))
    with pytest.raises(UnsafeFileError, match="needs 32 bytes, got 24"):
        _load(tmp_path / "d.pkl")


def test_truncated_and_foreign_files_are_unreadable(tmp_path):
    (tmp_path / "cut.pkl").write_bytes(pickle.dumps(_plain_data())[:-30])
    (tmp_path / "text.pkl").write_text("not a pickle")
    for name in ("cut.pkl", "text.pkl"):
        with pytest.raises(UnreadableFileError, match=rf"reader: .*{name}' is corrupt or truncated") as info:
            _load(tmp_path / name)
        assert not isinstance(info.value, UnsafeFileError)
    # b"c..." is the GLOBAL opcode followed by a broken name: damaged bytes, not a refused global
    for name, data in (("word.pkl", b"corrupt\n"), ("word.pth", b"corrupt")):
        (tmp_path / name).write_bytes(data)
        reader = torch_load if name.endswith(".pth") else load_pickle
        with pytest.raises(UnreadableFileError, match=rf"{name}' is corrupt or truncated") as info:
            reader(tmp_path / name, caller="reader", what="test data")
        assert not isinstance(info.value, UnsafeFileError)
    (tmp_path / "cut.pth").write_bytes(b"\x80\x02\x8a\ngarbage")
    with pytest.raises(UnreadableFileError, match="cut.pth' is corrupt or truncated"):
        torch_load(tmp_path / "cut.pth", caller="reader", what="test data")


def test_persistent_ids_are_refused(tmp_path):
    class WithPid(pickle.Pickler):
        def persistent_id(self, obj):
            return "external" if isinstance(obj, str) and obj == "x" else None

    import io

    buf = io.BytesIO()
    WithPid(buf, protocol=2).dump(["x"])
    (tmp_path / "d.pkl").write_bytes(buf.getvalue())
    with pytest.raises(UnsafeFileError, match="persistent ids"):
        _load(tmp_path / "d.pkl")

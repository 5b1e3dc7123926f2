"""Restricted unpickling: plain data and numeric numpy arrays come out, code never runs.

A pickle may name any importable callable and have the unpickler call it, so a crafted ``.pkl``,
``.pth`` or ``.pt`` file can run code when it is loaded. The readers here admit only:

- what ``torch.load(weights_only=True)`` admits (tensors, numbers, strings, lists, tuples, dicts);
- numpy's own array pickle (``_reconstruct`` + ``ndarray`` + ``dtype``), its scalar pickle
  (``scalar``) and its protocol-5 buffer pickle (``_frombuffer``), for numeric dtypes only
  (bool, integers, floats, complex; no object, structured or sub-array dtypes).

The numpy names resolve to stand-ins that check their arguments and build the array from its raw
bytes with ``np.frombuffer``; numpy's own ``__setstate__`` is never called on file content.

Refusals raise :class:`UnsafeFileError` (a ``ValueError``) naming the file and the global it
wanted; unreadable files raise ``ValueError`` naming the file.
"""

from __future__ import annotations

import io
import os
import pickle
import re
from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np

PathLike = str | os.PathLike

__all__ = [
    "UnsafeFileError",
    "UnreadableFileError",
    "load_pickle",
    "torch_load",
    "torch_safe_globals",
    "resolve_arrays",
    "check_plain_data",
    "refusal_reason",
    "NUMERIC_KINDS",
]

NUMERIC_KINDS = "biufc"  # numpy dtype kinds admitted: bool, int, uint, float, complex
ALLOWED_DATA = "numbers, strings, lists, tuples, dicts and numeric arrays"


class UnsafeFileError(ValueError):
    """A file holds pickled objects beyond plain data (loading it could run code); it was not loaded."""


class UnreadableFileError(ValueError):
    """A file is not a readable pickle / torch file (truncated, corrupt, another format).
    ``.detail`` holds the underlying error as ``"<type>: <first line>"``."""

    def __init__(self, message: str, detail: str):
        super().__init__(message)
        self.detail = detail


class _Rejected(pickle.UnpicklingError):
    """Raised inside the unpickler; ``.reason`` says what was refused."""

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


def _fail(message: str):
    raise _Rejected(message)


def _numeric(dt: np.dtype) -> np.dtype:
    if dt.kind not in NUMERIC_KINDS or dt.hasobject or dt.fields is not None or dt.subdtype is not None:
        _fail(f"numpy dtype {dt} is not a plain numeric dtype")
    return dt


class _NdarrayClass:
    """Stands in for ``numpy.ndarray``: only ever the first argument of ``_reconstruct``."""

    def __new__(cls, *args, **kwargs):
        _fail("numpy.ndarray may only be rebuilt through numpy's array pickle")


class _DtypeSpec:
    """``numpy.dtype(code, align, copy)`` as numpy pickles it; ``__setstate__`` takes only the byte order."""

    __slots__ = ("dtype",)

    def __init__(self, code=None, align=False, copy=False):
        if not isinstance(code, str) or len(code) > 8:
            _fail(f"numpy dtype code must be a short string such as 'f8', got {type(code).__name__}")
        try:
            dt = np.dtype(code)
        except TypeError:
            _fail(f"numpy dtype code {code!r} is not understood")
        self.dtype = _numeric(dt)

    def __setstate__(self, state):
        # (version, byteorder, subarray, names, fields, elsize, alignment, flags)
        if (
            not isinstance(state, tuple)
            or len(state) < 5
            or state[1] not in ("<", ">", "=", "|")
            or any(x is not None for x in state[2:5])
        ):
            _fail("numpy dtype state describes more than a plain numeric dtype")
        if state[1] in ("<", ">") and self.dtype.itemsize > 1:
            self.dtype = self.dtype.newbyteorder(state[1])


def _dtype_of(spec) -> np.dtype:
    if not isinstance(spec, _DtypeSpec):
        _fail(f"expected a numpy dtype, got {type(spec).__name__}")
    return spec.dtype


def _array_from(raw, dt: np.dtype, shape, order: str) -> np.ndarray:
    if not isinstance(shape, tuple) or not all(type(n) is int and n >= 0 for n in shape):
        _fail(f"numpy array shape must be a tuple of non-negative ints, got {shape!r}")
    if not isinstance(raw, (bytes, bytearray)):
        _fail(f"numpy array data must be bytes, got {type(raw).__name__}")
    count = int(np.prod(shape, dtype=np.int64)) if shape else 1
    if len(raw) != count * dt.itemsize:
        _fail(f"numpy array of shape {shape} and dtype {dt} needs {count * dt.itemsize} bytes, got {len(raw)}")
    return np.frombuffer(bytes(raw), dtype=dt).reshape(shape, order=order).copy(order="K")


class _Value:
    """A finished value built by a stand-in; :func:`resolve_arrays` swaps it for ``.value``."""

    __slots__ = ("value",)

    def __setstate__(self, state):
        _fail("numpy values take no further state")


class _ArraySpec(_Value):
    """``_reconstruct(ndarray, (0,), b'b')`` followed by ``__setstate__((version, shape, dtype,
    is_fortran, rawdata))``: numpy's array pickle for protocols 0-4."""

    __slots__ = ()

    def __setstate__(self, state):
        if not isinstance(state, tuple) or len(state) not in (4, 5):
            _fail("numpy array state must be (version, shape, dtype, is_fortran, data)")
        shape, spec, fortran, raw = state[-4:]
        if not isinstance(fortran, bool):
            _fail("numpy array state: is_fortran must be a bool")
        self.value = _array_from(raw, _dtype_of(spec), shape, "F" if fortran else "C")


def _reconstruct(subtype=None, shape=None, code=None):
    if subtype is not _NdarrayClass:
        _fail("numpy _reconstruct may only build a plain numpy.ndarray")
    return _ArraySpec()


def _scalar(spec=None, raw=None):
    dt = _dtype_of(spec)
    out = _Value()
    out.value = _array_from(raw, dt, (), "C")[()]
    return out


def _frombuffer(buf=None, spec=None, shape=None, order="C"):
    if order not in ("C", "F"):
        _fail(f"numpy array order must be 'C' or 'F', got {order!r}")
    out = _Value()
    out.value = _array_from(buf, _dtype_of(spec), shape, order)
    return out


def _latin1_bytes(text=None, encoding=None):
    if not isinstance(text, str) or encoding not in ("latin1", "latin-1"):
        _fail("_codecs.encode may only turn a latin1 string into bytes")
    return text.encode("latin1")


def _empty_bytes(*args):
    if args:
        _fail("bytes() may only build empty bytes")
    return b""


_NUMPY_GLOBALS = {}
for _mod in ("numpy.core", "numpy._core"):
    _NUMPY_GLOBALS[f"{_mod}.multiarray._reconstruct"] = _reconstruct
    _NUMPY_GLOBALS[f"{_mod}.multiarray.scalar"] = _scalar
    _NUMPY_GLOBALS[f"{_mod}.numeric._frombuffer"] = _frombuffer
_NUMPY_GLOBALS["numpy.ndarray"] = _NdarrayClass
# how protocols 0-2 store bytes: _codecs.encode(latin1 text), and bytes() for empty ones
_NUMPY_GLOBALS["_codecs.encode"] = _latin1_bytes
_NUMPY_GLOBALS["builtins.bytes"] = _empty_bytes
_NUMPY_GLOBALS["numpy.dtype"] = _DtypeSpec


def torch_safe_globals() -> list:
    """``(stand-in, dotted name)`` pairs for ``torch.serialization.safe_globals``: exactly numpy's
    numeric array, dtype and scalar pickles. Values load as stand-ins; pass the result of
    ``torch.load`` through :func:`resolve_arrays`."""
    pairs = [(obj, name) for name, obj in _NUMPY_GLOBALS.items() if not name.startswith(("_codecs.", "builtins."))]
    # torch applies BUILD only to allow-listed types; list the array stand-in under its own name
    pairs.append((_ArraySpec, f"{__name__}._ArraySpec"))
    return pairs


class _Unpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str):
        if module == "__builtin__":  # protocols 0-2 name builtins as Python 2 did
            module = "builtins"
        full = f"{module}.{name}"
        if full in _NUMPY_GLOBALS:
            return _NUMPY_GLOBALS[full]
        if not (_DOTTED_NAME.fullmatch(module) and _DOTTED_NAME.fullmatch(name)):
            raise pickle.UnpicklingError(f"malformed global name {full[:60]!r}")  # damaged bytes, not a name
        raise _Rejected(f"it holds a pickled reference to {full}")

    def persistent_load(self, pid):
        _fail("persistent ids (external objects) are not allowed")


def resolve_arrays(obj: Any) -> Any:
    """Replace the numpy stand-ins in a freshly unpickled object by real arrays and scalars.

    Lists and dicts are updated in place (shared and self-referencing containers stay so); tuples
    are rebuilt when they held a stand-in.

    Raises:
        pickle.UnpicklingError: an array was named but never given its data.
    """
    seen = {}

    def walk(x):
        if isinstance(x, _Value):
            if not hasattr(x, "value"):
                _fail("a numpy array was named but its data is missing")
            return x.value
        if isinstance(x, _DtypeSpec):
            return x.dtype
        key = id(x)
        if key in seen:
            return seen[key]
        if isinstance(x, list):
            seen[key] = x
            for i, v in enumerate(x):
                nv = walk(v)
                if nv is not v:
                    x[i] = nv
        elif isinstance(x, dict):
            seen[key] = x
            changed = {}
            for k, v in x.items():
                nk, nv = walk(k), walk(v)
                if nk is not k:
                    changed[k] = (nk, nv)
                elif nv is not v:
                    x[k] = nv
            for k, (nk, nv) in changed.items():
                del x[k]
                x[nk] = nv
        elif type(x) is tuple:
            seen[key] = x  # a cycle back into this tuple (through a list) sees it as it is
            items = [walk(v) for v in x]
            if any(a is not b for a, b in zip(items, x)):
                x = tuple(items)
            seen[key] = x
        elif isinstance(x, (set, frozenset)):
            if any(isinstance(v, (_Value, _DtypeSpec)) for v in x):
                x = type(x)(walk(v) for v in x)
            seen[key] = x
        return x

    return walk(obj)


_PLAIN_LEAVES = (str, bytes, int, float, complex, bool, type(None))


def check_plain_data(obj: Any) -> str | None:
    """None when ``obj`` is plain data: lists, tuples and dicts of strings, numbers, numeric numpy
    arrays and scalars and tensors. Otherwise a short description of the first other thing found,
    e.g. ``"a numpy array of dtype object"`` or ``"a Counter"``."""
    import torch

    stack, seen = [obj], set()
    while stack:
        x = stack.pop()
        if isinstance(x, _PLAIN_LEAVES) or isinstance(x, torch.Tensor):
            continue
        if isinstance(x, (np.ndarray, np.generic)):
            if x.dtype.kind not in NUMERIC_KINDS or x.dtype.hasobject or x.dtype.fields is not None:
                return f"a numpy array of dtype {x.dtype}"
            continue
        if id(x) in seen:
            continue
        seen.add(id(x))
        if type(x) in (list, tuple):
            stack.extend(x)
        elif type(x) in (dict, OrderedDict):
            stack.extend(x.keys())
            stack.extend(x.values())
        else:
            return f"a {type(x).__name__}"
    return None


# a refused global as torch reports it (a damaged file's stray "c" opcode yields names like "orrup.")
_GLOBAL_RE = re.compile(r"GLOBAL ([A-Za-z_]\w*(?:\.[A-Za-z_]\w*)*)(?=\s)")
_DOTTED_NAME = re.compile(r"[A-Za-z_]\w*(?:\.[A-Za-z_]\w*)*")
# torch's weights-only unpickler refusing an object (rather than tripping over damaged bytes)
_TORCH_REFUSALS = ("Can only", "Trying to")


def refusal_reason(exc: BaseException) -> str | None:
    """What a restricted load refused, from its exception (``"it holds a pickled reference to
    builtins.exec"``);
    None when ``exc`` reports an unreadable file rather than a refusal."""
    cause = exc
    while cause is not None:  # torch re-raises a stand-in's refusal with it as the context
        if isinstance(cause, _Rejected):
            return cause.reason
        cause = cause.__context__
    text = str(exc)
    if "Weights only load failed" not in text:
        return None
    match = _GLOBAL_RE.search(text)
    if match:
        name = match.group(1)  # torch drops the "builtins." of builtins
        return f"it holds a pickled reference to {name if '.' in name else 'builtins.' + name}"
    detail = text.split("WeightsUnpickler error:", 1)[1] if "WeightsUnpickler error:" in text else ""
    detail = next((ln.strip() for ln in detail.splitlines() if ln.strip()), "")
    if detail.startswith(_TORCH_REFUSALS):  # other opcodes a damaged file trips over read as corrupt
        return f"it holds an object the safe unpickler refuses ({detail[:160]})"
    return None


def _refused(caller: str, path: Path, what: str, reason: str) -> UnsafeFileError:
    return UnsafeFileError(
        f"{caller}: refused to load {str(path)!r} ({what}): {reason}; only {ALLOWED_DATA} are "
        f"allowed, because unpickling anything else can run code from the file"
    )


def _unreadable(caller: str, path: Path, what: str, exc: BaseException) -> UnreadableFileError:
    text = str(exc)
    if "WeightsUnpickler error:" in text:  # torch's own advice lines come first; its finding after
        text = text.split("WeightsUnpickler error:", 1)[1]
    first = next((ln.strip() for ln in text.splitlines() if ln.strip()), "")
    detail = f"{type(exc).__name__}: {first[:160]}"
    return UnreadableFileError(
        f"{caller}: {str(path)!r} is corrupt or truncated and cannot be read as {what} ({detail})", detail
    )


def load_pickle(path: PathLike, *, caller: str, what: str) -> Any:
    """Unpickle a file admitting only plain data (see the module docstring).

    Args:
        path: a pickle file (any protocol).
        caller: function name for messages.
        what: what the file should hold, for messages (``"3DMatch pair metadata"``).

    Returns:
        The object: lists, tuples and dicts of strings, numbers and numeric numpy arrays/scalars.

    Raises:
        UnsafeFileError: the file names another global or holds other objects (nothing is run).
        UnreadableFileError: the file is not a readable pickle.
    """
    path = Path(path)
    data = path.read_bytes()
    try:
        obj = resolve_arrays(_Unpickler(io.BytesIO(data)).load())
    except RecursionError:
        raise _refused(caller, path, what, "its containers are nested too deeply") from None
    except Exception as exc:  # refused globals, truncated or corrupt pickles
        reason = refusal_reason(exc)
        if reason is not None:
            raise _refused(caller, path, what, reason) from None
        raise _unreadable(caller, path, what, exc) from None
    other = check_plain_data(obj)
    if other is not None:
        raise _refused(caller, path, what, f"it holds {other}")
    return obj


def torch_load(path: PathLike, *, caller: str, what: str, map_location="cpu", plain: bool = True) -> Any:
    """``torch.load(weights_only=True)`` that also admits numpy's numeric arrays (as numpy arrays).

    Reads both torch file layouts (zip and the legacy one the 3DMatch fragments use).

    Args:
        path: a ``torch.save`` file.
        caller, what: for messages, as in :func:`load_pickle`.
        map_location: passed to ``torch.load``.
        plain: also refuse anything :func:`check_plain_data` does not call plain data (torch's own
            safe types such as ``torch.Size`` or ``OrderedDict`` subclasses).

    Raises:
        UnsafeFileError: the file holds other objects (nothing is run).
        UnreadableFileError: the file is not a readable torch file.
    """
    import torch

    path = Path(path)
    try:
        with torch.serialization.safe_globals(torch_safe_globals()):
            obj = torch.load(path, map_location=map_location, weights_only=True)
        obj = resolve_arrays(obj)
    except RecursionError:
        raise _refused(caller, path, what, "its containers are nested too deeply") from None
    except Exception as exc:  # torch raises many types for refused or corrupt content
        reason = refusal_reason(exc)
        if reason is not None:
            raise _refused(caller, path, what, reason) from None
        raise _unreadable(caller, path, what, exc) from None
    if plain:
        other = check_plain_data(obj)
        if other is not None:
            raise _refused(caller, path, what, f"it holds {other}")
    return obj

"""Read the pickles of the field (SMPL model, DIP-IMU, TotalCapture) without running pickled code.

The official SMPL ``.pkl`` is a Python-2 pickle whose arrays are partly *chumpy* objects and whose
joint regressor is a *scipy.sparse* matrix (conventions §9). A normal ``pickle.load`` needs both
libraries installed and would execute whatever callables the file names. ``SafeUnpickler`` instead
allows only a short list of globals: numpy's array/dtype/scalar reconstructors, a few builtins, and
stand-ins for chumpy ``Ch`` and scipy sparse matrices that merely record their state. Anything else
(``os.system``, ``builtins.eval``, ``subprocess.Popen``, …) is refused with a one-line error, and the
stand-ins are converted to plain numpy arrays after loading.
"""

from __future__ import annotations

import codecs
import pickle
from pathlib import Path
from typing import Any

import numpy as np

from prosip.errors import InputFileError

_NDARRAY_RECONSTRUCT = np.ndarray.__reduce__(np.zeros(1))[0]
_SCALAR_RECONSTRUCT = np.float64(0.0).__reduce__()[0]


class _RecordedState:
    """Stand-in for a foreign class: accepts construction and ``__setstate__`` and keeps the state."""

    kind = "object"
    args: tuple = ()  # class defaults: NEWOBJ creates instances without calling __init__
    state: Any = None

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.args = args
        self.state: Any = None

    def __setstate__(self, state: Any) -> None:
        self.state = state


class _ChumpyArray(_RecordedState):
    """A chumpy ``Ch`` (its pickled ``__dict__`` carries the value in ``x``)."""

    kind = "chumpy"


class _SparseMatrix(_RecordedState):
    """A scipy.sparse matrix; rebuilt densely from its ``data/indices/indptr`` (CSC/CSR) or COO state."""

    kind = "sparse"
    fmt = "csc"


class UnsafePickleError(pickle.UnpicklingError):
    """The pickle names a global outside the allow-list (it would run or import foreign code)."""


def _sparse_class(fmt: str) -> type[_SparseMatrix]:
    return type(f"_Sparse_{fmt}", (_SparseMatrix,), {"fmt": fmt})


def _safe_reconstructor(cls: type, base: type, state: Any) -> Any:
    """copyreg._reconstructor restricted to the allowed stand-in classes and ndarray."""
    if not (isinstance(cls, type) and issubclass(cls, _RecordedState)):
        raise UnsafePickleError(f"refusing to reconstruct {cls!r}")
    obj = cls.__new__(cls)
    obj.args, obj.state = (), None
    return obj


def _safe_newobj(cls: type, *args: Any) -> Any:
    if not (isinstance(cls, type) and issubclass(cls, _RecordedState)):
        raise UnsafePickleError(f"refusing to construct {cls!r}")
    return cls(*args)


def _safe_encode(text: str, encoding: str = "utf-8") -> bytes:
    """_codecs.encode as Python-3 pickles use it for bytes; only the byte-preserving codecs."""
    if codecs.lookup(encoding).name not in ("latin-1", "iso8859-1", "utf-8", "ascii"):
        raise UnsafePickleError(f"refusing codec {encoding!r}")
    return codecs.encode(text, encoding)


_SPARSE_NAMES = {f"{fmt}_{kind}": fmt for fmt in ("csc", "csr", "coo") for kind in ("matrix", "array")}
_SPARSE_MODULES = ("scipy.sparse", "scipy.sparse.csc", "scipy.sparse.csr", "scipy.sparse.coo",
                   "scipy.sparse._csc", "scipy.sparse._csr", "scipy.sparse._coo", "scipy.sparse.compressed")

_ALLOWED: dict[tuple[str, str], Any] = {
    ("numpy.core.multiarray", "_reconstruct"): _NDARRAY_RECONSTRUCT,
    ("numpy._core.multiarray", "_reconstruct"): _NDARRAY_RECONSTRUCT,
    ("numpy.core.multiarray", "scalar"): _SCALAR_RECONSTRUCT,
    ("numpy._core.multiarray", "scalar"): _SCALAR_RECONSTRUCT,
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): np.dtype,
    ("copyreg", "_reconstructor"): _safe_reconstructor,
    ("copy_reg", "_reconstructor"): _safe_reconstructor,
    ("copyreg", "__newobj__"): _safe_newobj,
    ("_codecs", "encode"): _safe_encode,
    ("builtins", "object"): object,
    ("__builtin__", "object"): object,
    ("builtins", "set"): set,
    ("__builtin__", "set"): set,
    ("builtins", "frozenset"): frozenset,
    ("__builtin__", "frozenset"): frozenset,
    ("builtins", "slice"): slice,
    ("__builtin__", "slice"): slice,
    ("collections", "OrderedDict"): dict,
    ("chumpy.ch", "Ch"): _ChumpyArray,
    ("chumpy", "Ch"): _ChumpyArray,
}
for _module in _SPARSE_MODULES:
    for _name, _fmt in _SPARSE_NAMES.items():
        _ALLOWED[(_module, _name)] = _sparse_class(_fmt)


class SafeUnpickler(pickle.Unpickler):
    """An Unpickler that resolves only the globals in ``_ALLOWED`` and refuses everything else."""

    def find_class(self, module: str, name: str) -> Any:
        try:
            return _ALLOWED[(module, name)]
        except KeyError:
            raise UnsafePickleError(f"refused to load global {module}.{name} (not an array type)") from None


def _to_numpy(obj: Any) -> Any:
    """Replace chumpy and sparse stand-ins (recursively) by numpy arrays."""
    if isinstance(obj, _ChumpyArray):
        state = obj.state if isinstance(obj.state, dict) else {}
        if "x" in state:
            return np.asarray(_to_numpy(state["x"]), dtype=np.float64)
        if obj.args:
            return np.asarray(_to_numpy(obj.args[0]), dtype=np.float64)
        raise pickle.UnpicklingError("a chumpy object without a stored value (a computed expression)")
    if isinstance(obj, _SparseMatrix):
        return _sparse_to_dense(obj)
    if isinstance(obj, _RecordedState):
        raise pickle.UnpicklingError(f"unsupported object {type(obj).__name__}")
    if isinstance(obj, dict):
        return {(k.decode("latin1") if isinstance(k, bytes) else k): _to_numpy(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_to_numpy(v) for v in obj]
    if isinstance(obj, tuple):
        return tuple(_to_numpy(v) for v in obj)
    return obj


def _sparse_to_dense(obj: _SparseMatrix) -> np.ndarray:
    state = obj.state if isinstance(obj.state, dict) else {}
    shape = state.get("_shape", state.get("shape"))
    if shape is None:
        raise pickle.UnpicklingError("sparse matrix without a shape")
    rows, cols = (int(s) for s in shape)
    dense = np.zeros((rows, cols), dtype=np.float64)
    if obj.fmt == "coo":
        r = np.asarray(state.get("row", state.get("coords", [[], []])[0]), dtype=np.int64)
        c = np.asarray(state.get("col", state.get("coords", [[], []])[1]), dtype=np.int64)
        np.add.at(dense, (r, c), np.asarray(state["data"], dtype=np.float64))
        return dense
    data = np.asarray(state["data"], dtype=np.float64)
    indices = np.asarray(state["indices"], dtype=np.int64)
    indptr = np.asarray(state["indptr"], dtype=np.int64)
    outer = np.repeat(np.arange(len(indptr) - 1), np.diff(indptr))
    if obj.fmt == "csc":  # indptr runs over columns, indices are rows
        np.add.at(dense, (indices, outer), data)
    else:
        np.add.at(dense, (outer, indices), data)
    return dense


def safe_load_pickle(path: str | Path) -> Any:
    """Load a (Python-2 or -3) pickle of arrays; chumpy/sparse become numpy. One-line InputFileError on failure."""
    path = Path(path)
    try:
        with path.open("rb") as f:
            obj = SafeUnpickler(f, encoding="latin1").load()
        return _to_numpy(obj)
    except FileNotFoundError:
        raise InputFileError(path, "file not found") from None
    except IsADirectoryError:
        raise InputFileError(path, "is a directory, expected a pickle file") from None
    except UnsafePickleError as exc:
        raise InputFileError(path, f"unsafe pickle: {exc}") from None
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError, IndexError, KeyError, MemoryError,
            UnicodeDecodeError) as exc:
        raise InputFileError(path, f"truncated or corrupt pickle ({type(exc).__name__}: {exc})") from None

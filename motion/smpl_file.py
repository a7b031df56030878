"""Read the pickles of the field (SMPL model, DIP-IMU, TotalCapture) without running pickled code.

The official SMPL ``.pkl`` is a Python-2 pickle whose arrays are partly *chumpy* objects and whose
joint regressor is a *scipy.sparse* matrix (conventions §9). A normal ``pickle.load`` needs both
libraries installed and would execute whatever callables the file names. ``SafeUnpickler`` instead
allows only a short list of globals, and none of them is a real numpy constructor:

* ``numpy.dtype``, ``numpy.core.multiarray._reconstruct``/``scalar`` and ``numpy.ndarray`` resolve to
  stand-ins that only *record* what the file asks for. A real dtype is then built by prosip from an
  allow-listed descriptor (bool, signed/unsigned int, float, complex, fixed-length bytes/text) and the
  file's dtype state must equal the state numpy itself gives that dtype; object, structured and
  subarray dtypes are refused. numpy's own ``dtype.__setstate__`` is never called with the file's
  state (it can set an object flag on a plain dtype, after which the array's bytes are read as object
  pointers: a segfault). Arrays are rebuilt with ``np.frombuffer`` from bytes whose length must equal
  shape × itemsize.
* stand-ins for chumpy ``Ch`` and scipy sparse matrices merely record their state; they are turned
  into plain numpy arrays after loading.

Anything else (``os.system``, ``builtins.eval``, ``subprocess.Popen``, …) is refused with a one-line
error. Memory bombs are refused *before* anything is allocated: the file is scanned opcode by opcode
(with ``pickletools``' opcode table; nothing is executed or decoded) and every declared length must fit
in the file, every memo index must be one a real pickler could have written; a sparse matrix may not expand beyond
``MAX_DENSE_ELEMENTS``, nested lists may not expand (through shared references) beyond
``MAX_LOGICAL_ITEMS`` or nest deeper than ``MAX_DEPTH``, and the file may not exceed ``MAX_PICKLE_BYTES``.
"""

from __future__ import annotations

import codecs
import io
import math
import os
import pickle
import pickletools
import re
import struct
from pathlib import Path
from typing import Any

import numpy as np

from prosip.errors import InputFileError

#: Largest pickle read (the official SMPL files are ~40 MB, a DIP-IMU sequence at most ~60 MB).
MAX_PICKLE_BYTES = 1 << 30
#: Largest dense matrix a pickled scipy.sparse matrix may expand to (SMPL-X's regressor: 0.6 M).
MAX_DENSE_ELEMENTS = 1 << 24
#: Most elements nested lists/tuples may hold in total, counting every shared reference again (they
#: become arrays: a list referenced twice per level doubles per level).
MAX_LOGICAL_ITEMS = 1 << 24
#: Deepest nesting of containers (the field's files nest 3–4 levels).
MAX_DEPTH = 64
#: Longest fixed-length string dtype accepted (characters or bytes per element).
MAX_STRING_ITEMSIZE = 1 << 16


class UnsafePickleError(pickle.UnpicklingError):
    """The pickle names a global outside the allow-list (it would run or import foreign code)."""


class PickleLimitError(pickle.UnpicklingError):
    """The pickle declares more data than it holds or than the documented limits allow (a memory bomb)."""


# --- numpy stand-ins -----------------------------------------------------------------------------------
_NUMERIC_DESCR = re.compile(r"^[<>|=]?(b1|[iu][1248]|f[248]|c(?:8|16))$")
_STRING_DESCR = re.compile(r"^[<>|=]?([SU])(\d{1,6})$")


def _checked_descr(descr: Any) -> np.dtype:
    """An allow-listed dtype descriptor ('f8', '<i4', 'U5', …) -> the numpy dtype prosip builds itself."""
    if isinstance(descr, bytes):
        descr = descr.decode("latin1")
    if not isinstance(descr, str):
        raise UnsafePickleError(f"refusing dtype descriptor {type(descr).__name__} (only plain numeric dtypes)")
    if _NUMERIC_DESCR.match(descr):
        return np.dtype(descr)
    m = _STRING_DESCR.match(descr)
    if m and 0 < int(m.group(2)) <= MAX_STRING_ITEMSIZE:
        return np.dtype(descr)
    raise UnsafePickleError(f"refusing dtype {descr[:40]!r} (object, structured or unknown dtypes are not allowed)")


class _DTypeSpec:
    """What a pickled ``numpy.dtype(descr, align, copy)`` + BUILD(state) asks for; validated, never trusted."""

    def __init__(self, descr: Any = None, align: Any = False, copy: Any = True) -> None:
        if align not in (False, 0, None):
            raise UnsafePickleError("refusing an aligned (structured) dtype")
        self.dtype = _checked_descr(descr)

    def __setstate__(self, state: Any) -> None:
        expected = self.dtype.__reduce__()[2]  # (3, byteorder, subarray, names, fields, elsize, alignment, flags)
        if not isinstance(state, tuple) or len(state) not in (8, 9) or state[0] not in (3, 4):
            raise UnsafePickleError("refusing a dtype state of unknown layout")
        if state[1] not in ("<", ">", "|", "="):
            raise UnsafePickleError(f"refusing dtype byte order {state[1]!r}")
        if tuple(state[2:8]) != tuple(expected[2:8]) or (len(state) == 9 and state[8] is not None):
            raise UnsafePickleError(f"refusing a dtype state that changes {self.dtype.str} (fields, flags or size)")
        if state[1] in ("<", ">") and self.dtype.itemsize > 1 and self.dtype.kind != "S":
            self.dtype = self.dtype.newbyteorder(state[1])


class _ArraySpec:
    """What ``_reconstruct(ndarray, (0,), b'b')`` + BUILD((version, shape, dtype, fortran, raw)) asks for."""

    def __init__(self) -> None:
        self.array: np.ndarray | None = None

    def __setstate__(self, state: Any) -> None:
        if not isinstance(state, tuple) or len(state) not in (4, 5):
            raise pickle.UnpicklingError("ndarray state of unknown layout")
        shape, dtype, fortran, raw = state[-4:]
        self.array = _array_from_bytes(raw, dtype, shape, "F" if fortran else "C")


class _NdarrayMarker:
    """``numpy.ndarray`` as a pickle names it: only a tag for ``_reconstruct``; calling it is refused."""

    def __new__(cls, *args: Any, **kwargs: Any) -> Any:
        raise UnsafePickleError("refusing to call numpy.ndarray (only _reconstruct builds arrays)")


def _shape(shape: Any) -> tuple[int, ...]:
    if isinstance(shape, int) and not isinstance(shape, bool):
        shape = (shape,)
    if not isinstance(shape, tuple) or len(shape) > 32 or not all(
            isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape):
        raise pickle.UnpicklingError(f"array shape {str(shape)[:60]} is not a tuple of sizes")
    return shape


def _array_from_bytes(raw: Any, dtype: Any, shape: Any, order: str) -> np.ndarray:
    """The only way an array comes out of a pickle: validated dtype, bytes of exactly the declared size."""
    if not isinstance(dtype, _DTypeSpec):
        raise UnsafePickleError("refusing an array whose dtype is not a plain pickled numpy dtype")
    shape = _shape(shape)
    if isinstance(raw, str):  # a Python-2 str, decoded with latin1 by the unpickler
        raw = raw.encode("latin1")
    elif isinstance(raw, pickle.PickleBuffer):
        raw = bytes(raw.raw())
    if not isinstance(raw, (bytes, bytearray)):
        raise UnsafePickleError(f"refusing array data of type {type(raw).__name__} (object arrays are not allowed)")
    count = math.prod(shape)
    if count * dtype.dtype.itemsize != len(raw):
        raise PickleLimitError(f"array of shape {shape} {dtype.dtype.str} needs {count * dtype.dtype.itemsize} "
                               f"bytes but the file holds {len(raw)}")
    arr = np.frombuffer(raw, dtype=dtype.dtype, count=count).reshape(shape, order=order)
    return arr.astype(arr.dtype.newbyteorder("="), copy=True)


def _safe_ndarray_reconstruct(cls: Any, shape: Any = (0,), typecode: Any = b"b") -> _ArraySpec:
    if cls is not _NdarrayMarker:
        raise UnsafePickleError(f"refusing to reconstruct {cls!r} (only numpy.ndarray)")
    return _ArraySpec()


def _safe_scalar(dtype: Any, raw: Any = None) -> Any:
    """numpy's ``scalar(dtype, bytes)``: one element of an allow-listed dtype."""
    return _array_from_bytes(raw, dtype, (), "C")[()]


def _safe_frombuffer(buf: Any, dtype: Any, shape: Any, order: str = "C") -> np.ndarray:
    """numpy's protocol-5 ``_frombuffer(buffer, dtype, shape, order)`` with in-band data only."""
    return _array_from_bytes(buf, dtype, shape, "F" if order == "F" else "C")


# --- foreign-class stand-ins ---------------------------------------------------------------------------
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


def _sparse_class(fmt: str) -> type[_SparseMatrix]:
    return type(f"_Sparse_{fmt}", (_SparseMatrix,), {"fmt": fmt})


def _safe_reconstructor(cls: type, base: type, state: Any) -> Any:
    """copyreg._reconstructor restricted to the allowed stand-in classes."""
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
    if not isinstance(text, str) or not isinstance(encoding, str):
        raise UnsafePickleError("refusing _codecs.encode of a non-string")
    if codecs.lookup(encoding).name not in ("latin-1", "iso8859-1", "utf-8", "ascii"):
        raise UnsafePickleError(f"refusing codec {encoding!r}")
    return codecs.encode(text, encoding)


def _safe_set(items: Any = ()) -> set:
    if not isinstance(items, (list, tuple)):
        raise UnsafePickleError("refusing a set built from a non-list")
    return set(items)


def _safe_frozenset(items: Any = ()) -> frozenset:
    return frozenset(_safe_set(items))


_SPARSE_NAMES = {f"{fmt}_{kind}": fmt for fmt in ("csc", "csr", "coo") for kind in ("matrix", "array")}
_SPARSE_MODULES = ("scipy.sparse", "scipy.sparse.csc", "scipy.sparse.csr", "scipy.sparse.coo",
                   "scipy.sparse._csc", "scipy.sparse._csr", "scipy.sparse._coo", "scipy.sparse.compressed")

_ALLOWED: dict[tuple[str, str], Any] = {
    ("numpy.core.multiarray", "_reconstruct"): _safe_ndarray_reconstruct,
    ("numpy._core.multiarray", "_reconstruct"): _safe_ndarray_reconstruct,
    ("numpy.core.multiarray", "scalar"): _safe_scalar,
    ("numpy._core.multiarray", "scalar"): _safe_scalar,
    ("numpy.core.numeric", "_frombuffer"): _safe_frombuffer,
    ("numpy._core.numeric", "_frombuffer"): _safe_frombuffer,
    ("numpy", "ndarray"): _NdarrayMarker,
    ("numpy", "dtype"): _DTypeSpec,
    ("copyreg", "_reconstructor"): _safe_reconstructor,
    ("copy_reg", "_reconstructor"): _safe_reconstructor,
    ("copyreg", "__newobj__"): _safe_newobj,
    ("_codecs", "encode"): _safe_encode,
    ("builtins", "object"): object,
    ("__builtin__", "object"): object,
    ("builtins", "set"): _safe_set,
    ("__builtin__", "set"): _safe_set,
    ("builtins", "frozenset"): _safe_frozenset,
    ("__builtin__", "frozenset"): _safe_frozenset,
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
            raise UnsafePickleError(f"refused to load global {module[:60]}.{name[:60]} (not an array type)") from None

    def persistent_load(self, pid: Any) -> Any:
        raise UnsafePickleError("refusing a persistent id")


# --- the pre-scan: refuse bombs before the unpickler allocates anything --------------------------------
_PUT_OPS = frozenset(("PUT", "BINPUT", "LONG_BINPUT"))
_OPS: list[Any] = [None] * 256
for _op in pickletools.opcodes:
    _OPS[ord(_op.code)] = _op
_COUNTS = {pickletools.TAKEN_FROM_ARGUMENT1: struct.Struct("<B"),
           pickletools.TAKEN_FROM_ARGUMENT4: struct.Struct("<i"),
           pickletools.TAKEN_FROM_ARGUMENT4U: struct.Struct("<I"),
           pickletools.TAKEN_FROM_ARGUMENT8U: struct.Struct("<Q")}


def prescan(data: bytes) -> None:
    """Walk the opcodes without executing or decoding them (pickletools' opcode table, lengths only);
    raise PickleLimitError for a declared length beyond the file or a memo index a real pickler could not
    have written (the C unpickler allocates the memo up to the index: 9 bytes can ask for 1 GB)."""
    pos, size, puts = 0, len(data), 0
    while pos < size:
        op = _OPS[data[pos]]
        if op is None:
            raise pickle.UnpicklingError(f"unknown opcode {data[pos]:#04x} at byte {pos}")
        pos += 1
        arg, raw = op.arg, b""
        if arg is not None:
            if arg.n >= 0:
                if pos + arg.n > size:
                    raise pickle.UnpicklingError(f"{op.name} at byte {pos - 1} is truncated")
                raw = data[pos:pos + arg.n]
                pos += arg.n
            elif arg.n == pickletools.UP_TO_NEWLINE:
                for _ in range(2 if arg.name == "stringnl_noescape_pair" else 1):
                    newline = data.find(b"\n", pos)
                    if newline < 0:
                        raise pickle.UnpicklingError(f"{op.name} at byte {pos - 1} has no end of line")
                    raw, pos = data[pos:newline], newline + 1
            else:
                counter = _COUNTS[arg.n]
                if pos + counter.size > size:
                    raise pickle.UnpicklingError(f"{op.name} at byte {pos - 1} is truncated")
                (count,) = counter.unpack_from(data, pos)
                pos += counter.size
                if count < 0 or count > size - pos:  # truncated, or a length bomb: refused before allocating
                    raise pickle.UnpicklingError(f"{op.name} declares {count} bytes but {size - pos} remain")
                pos += count
        name = op.name
        if name in _PUT_OPS:
            try:
                index = int(raw) if name == "PUT" else int.from_bytes(raw, "little")
            except ValueError:
                raise pickle.UnpicklingError(f"PUT with a bad index {raw[:20]!r}") from None
            if index < 0 or index > puts:
                raise PickleLimitError(f"memo index {index} out of sequence ({puts} entries so far)")
            puts = max(puts, index + 1)
        elif name == "MEMOIZE":
            puts += 1
        elif name == "FRAME" and int.from_bytes(raw, "little") > size:
            raise PickleLimitError(f"frame of {int.from_bytes(raw, 'little')} bytes in a {size}-byte file")
        elif name == "STOP":
            return
    raise pickle.UnpicklingError("no STOP opcode (truncated)")


# --- after loading: stand-ins -> numpy, within limits -------------------------------------------------
class _Converter:
    """Replace stand-ins by numpy arrays; bound nesting, cycles and shared-reference expansion."""

    def __init__(self) -> None:
        self.done: dict[int, tuple[Any, int]] = {}  # id -> (converted, logical item count)
        self.active: set[int] = set()
        self.keep: list[Any] = []  # keeps converted originals alive so ids stay unique

    def convert(self, obj: Any, depth: int = 0) -> tuple[Any, int]:
        if isinstance(obj, (str, bytes, int, float, bool, complex, type(None), np.generic)):
            return obj, 1
        if isinstance(obj, np.ndarray):
            return obj, max(1, obj.size)
        if depth > MAX_DEPTH:
            raise PickleLimitError(f"containers nested deeper than {MAX_DEPTH} levels")
        key = id(obj)
        if key in self.done:
            return self.done[key]
        if key in self.active:
            raise pickle.UnpicklingError("a container that contains itself")
        self.active.add(key)
        try:
            out, count = self._convert(obj, depth)
        finally:
            self.active.discard(key)
        if count > MAX_LOGICAL_ITEMS:
            raise PickleLimitError(f"nested lists expand to more than {MAX_LOGICAL_ITEMS} items (shared references)")
        self.done[key] = (out, count)
        self.keep.append(obj)
        return out, count

    def _items(self, values: Any, depth: int) -> tuple[list[Any], int]:
        out, total = [], 0
        for v in values:
            c, n = self.convert(v, depth + 1)
            out.append(c)
            total += n
            if total > MAX_LOGICAL_ITEMS:
                raise PickleLimitError(f"nested lists expand to more than {MAX_LOGICAL_ITEMS} items "
                                       "(shared references)")
        return out, total

    def _convert(self, obj: Any, depth: int) -> tuple[Any, int]:
        if isinstance(obj, _ArraySpec):
            if obj.array is None:
                raise pickle.UnpicklingError("an ndarray without data")
            return obj.array, max(1, obj.array.size)
        if isinstance(obj, _DTypeSpec):
            raise pickle.UnpicklingError("a bare dtype where data was expected")
        if isinstance(obj, _ChumpyArray):
            state = obj.state if isinstance(obj.state, dict) else {}
            if "x" in state:
                value = state["x"]
            elif obj.args:
                value = obj.args[0]
            else:
                raise pickle.UnpicklingError("a chumpy object without a stored value (a computed expression)")
            value, n = self.convert(value, depth + 1)
            return _float_array(value, "chumpy value"), n
        if isinstance(obj, _SparseMatrix):
            dense = _sparse_to_dense(obj, self, depth)
            return dense, dense.size
        if isinstance(obj, _RecordedState):
            raise pickle.UnpicklingError(f"unsupported object {type(obj).__name__}")
        if isinstance(obj, dict):
            keys = [k.decode("latin1") if isinstance(k, bytes) else k for k in obj]
            values, n = self._items(obj.values(), depth)
            return dict(zip(keys, values, strict=True)), n
        if isinstance(obj, list):
            return self._items(obj, depth)
        if isinstance(obj, tuple):
            items, n = self._items(obj, depth)
            return tuple(items), n
        if isinstance(obj, (set, frozenset)):
            items, n = self._items(obj, depth)
            return type(obj)(items), n
        if isinstance(obj, slice):
            return obj, 1
        if type(obj) is object:
            return obj, 1
        raise pickle.UnpicklingError(f"unsupported object {type(obj).__name__}")


def _float_array(value: Any, what: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError) as exc:
        raise pickle.UnpicklingError(f"{what} is not numeric ({str(exc)[:80]})") from None
    return arr


def _sparse_to_dense(obj: _SparseMatrix, conv: _Converter, depth: int) -> np.ndarray:
    raw = obj.state if isinstance(obj.state, dict) else {}
    state = {k: conv.convert(v, depth + 1)[0] for k, v in raw.items() if isinstance(k, str)}
    shape = state.get("_shape", state.get("shape"))
    if not isinstance(shape, tuple) or len(shape) != 2:
        raise pickle.UnpicklingError("sparse matrix without a 2-d shape")
    rows, cols = _shape(shape)
    if rows * cols > MAX_DENSE_ELEMENTS:
        raise PickleLimitError(f"sparse matrix {rows}x{cols} would expand beyond {MAX_DENSE_ELEMENTS} elements")

    def ints(name: str, value: Any) -> np.ndarray:
        try:
            arr = np.asarray(value)
        except (TypeError, ValueError) as exc:
            raise pickle.UnpicklingError(f"sparse {name} unreadable ({exc})") from None
        if arr.ndim != 1 or arr.dtype.kind not in "iub" and arr.size:
            raise pickle.UnpicklingError(f"sparse {name} is not a 1-d integer array")
        return arr.astype(np.int64)

    dense = np.zeros((rows, cols), dtype=np.float64)
    if obj.fmt == "coo":
        coords = state.get("coords")
        r = ints("row", state.get("row", coords[0] if isinstance(coords, tuple) and len(coords) == 2 else []))
        c = ints("col", state.get("col", coords[1] if isinstance(coords, tuple) and len(coords) == 2 else []))
        data = _float_array(state.get("data", []), "sparse data").ravel()
        if not (len(r) == len(c) == len(data)) or (r.size and (r.min() < 0 or r.max() >= rows
                                                                or c.min() < 0 or c.max() >= cols)):
            raise pickle.UnpicklingError("sparse COO coordinates do not fit the shape")
        np.add.at(dense, (r, c), data)
        return dense
    data = _float_array(state.get("data", []), "sparse data").ravel()
    indices = ints("indices", state.get("indices", []))
    indptr = ints("indptr", state.get("indptr", [0]))
    outer_size, inner_size = (cols, rows) if obj.fmt == "csc" else (rows, cols)
    if (len(indptr) != outer_size + 1 or len(indices) != len(data) or indptr[0] != 0 or indptr[-1] != len(data)
            or np.any(np.diff(indptr) < 0) or (indices.size and (indices.min() < 0 or indices.max() >= inner_size))):
        raise pickle.UnpicklingError("sparse matrix indices/indptr do not fit its shape")
    outer = np.repeat(np.arange(outer_size), np.diff(indptr))
    if obj.fmt == "csc":  # indptr runs over columns, indices are rows
        np.add.at(dense, (indices, outer), data)
    else:
        np.add.at(dense, (outer, indices), data)
    return dense


def _to_numpy(obj: Any) -> Any:
    """Replace chumpy and sparse stand-ins (recursively) by numpy arrays."""
    return _Converter().convert(obj)[0]


def safe_load_pickle(path: str | Path) -> Any:
    """Load a (Python-2 or -3) pickle of arrays; chumpy/sparse become numpy. One-line InputFileError on failure."""
    path = Path(path)
    try:
        with path.open("rb") as f:
            size = os.fstat(f.fileno()).st_size
            if size > MAX_PICKLE_BYTES:
                raise InputFileError(path, f"pickle of {size} bytes exceeds the limit of {MAX_PICKLE_BYTES} bytes")
            data = f.read(MAX_PICKLE_BYTES + 1)
        if len(data) > MAX_PICKLE_BYTES:
            raise InputFileError(path, f"pickle larger than the limit of {MAX_PICKLE_BYTES} bytes "
                                       "(not a regular file?)")
        prescan(data)
        obj = SafeUnpickler(io.BytesIO(data), encoding="latin1").load()
        return _to_numpy(obj)
    except FileNotFoundError:
        raise InputFileError(path, "file not found") from None
    except IsADirectoryError:
        raise InputFileError(path, "is a directory, expected a pickle file") from None
    except UnsafePickleError as exc:
        raise InputFileError(path, f"unsafe pickle: {_one_line(exc)}") from None
    except PickleLimitError as exc:
        raise InputFileError(path, f"pickle refused (memory limit): {_one_line(exc)}") from None
    except RecursionError:
        raise InputFileError(path, "truncated or corrupt pickle (nested too deeply)") from None
    except MemoryError:
        raise InputFileError(path, "truncated or corrupt pickle (would not fit in memory)") from None
    except OSError as exc:
        raise InputFileError(path, f"cannot read ({exc.strerror or exc})") from None
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError, IndexError, KeyError,
            OverflowError, UnicodeDecodeError, LookupError) as exc:
        raise InputFileError(path, f"truncated or corrupt pickle ({type(exc).__name__}: {_one_line(exc)})") from None


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text if len(text) <= 200 else text[:197] + "..."


def numeric_fields(data: Any, path: str | Path, fields: tuple[str, ...], what: str) -> list[np.ndarray]:
    """`fields` of a loaded dict as float64 arrays, in order; one-line InputFileErrors naming what the file is not
    (`what`, e.g. "a DIP-IMU recording"), the missing keys or the unreadable field."""
    if not isinstance(data, dict):
        raise InputFileError(path, f"not {what} (expected a dict)")
    missing = [k for k in fields if k not in data]
    if missing:
        raise InputFileError(path, f"not {what}: missing {', '.join(missing)}")
    return [float_array(data[k], path, k) for k in fields]


def float_array(value: Any, path: str | Path, field: str) -> np.ndarray:
    """A loaded field as a float64 array, or a one-line InputFileError naming the file and the field."""
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError) as exc:
        raise InputFileError(path, f"field {field} is not a numeric array ({_one_line(exc)})") from None

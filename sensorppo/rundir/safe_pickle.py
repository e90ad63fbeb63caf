"""What a checkpoint's pickle may ask for, checked before anything is built from it.

``torch.load(weights_only=True)`` already refuses code; two gaps remain for files from elsewhere, closed here:

- **Allocation.** torch's own allow-list admits ``builtins.bytearray`` (and friends), so a 200 KB file can ask
  for gigabytes. :func:`scan` reads the pickle statically (no object is built) and refuses any global that
  a sensorppo checkpoint never holds, and a file, pickle or archive larger than the bounds.
- **Earlier formats' numpy values.** Formats 1-2 pickled numpy arrays, scalars and dtypes. numpy's own
  reconstructors accept any dtype, including object fields hidden in a structured dtype, whose read
  dereferences raw bytes as pointers (a crash, or worse). :func:`numpy_reconstructors` are stand-ins under
  the same names that check the dtype (plain numeric kinds only, no fields, no subarrays) and the shape
  against the bytes given before any array exists, and :func:`resolve` swaps the checked arrays in.
"""

from __future__ import annotations

import io
import math
import os
import zipfile
from typing import Any

import numpy as np

MAX_FILE_BYTES = int(os.environ.get("SENSORPPO_MAX_CHECKPOINT_MB", "4096")) * 2**20
"""The largest checkpoint file read (``SENSORPPO_MAX_CHECKPOINT_MB``, default 4 GiB): checked before reading."""
MAX_PICKLE_BYTES = 64 * 2**20
"""The largest ``data.pkl`` inside a checkpoint (a sensorppo checkpoint's is a few hundred KB)."""

CHECKPOINT_GLOBALS = frozenset({
    "collections.OrderedDict", "torch._utils._rebuild_tensor_v2", "torch._utils._rebuild_parameter",
    *(f"torch.{kind}Storage" for kind in ("Float", "Double", "Half", "BFloat16", "Long", "Int", "Short", "Char",
                                           "Byte", "Bool", "ComplexFloat", "ComplexDouble")),
})
"""The globals a sensorppo checkpoint's pickle uses (format 3)."""
NUMPY_GLOBALS = frozenset({
    "_codecs.encode",  # how protocol 2 pickles the bytes of an array
    "numpy.ndarray", "numpy.dtype", "numpy._core.multiarray._reconstruct", "numpy.core.multiarray._reconstruct",
    "numpy._core.multiarray.scalar", "numpy.core.multiarray.scalar",
    *(f"numpy.dtypes.{k}DType" for k in ("Bool", "Int8", "Int16", "Int32", "Int64", "UInt8", "UInt16", "UInt32",
                                         "UInt64", "Float16", "Float32", "Float64")),
})
"""The numpy globals formats 1-2 pickled: admitted only through the checked stand-ins below."""
NUMERIC_CODES = frozenset({"b1", "i1", "i2", "i4", "i8", "u1", "u2", "u4", "u8", "f2", "f4", "f8", "c8", "c16"})
"""The dtypes an earlier checkpoint's numpy values may have (``?`` is ``b1``): numbers only."""
MAX_ELEMENTS = 2**31
"""The most elements one array of an earlier checkpoint may claim (checked before allocation)."""


class UnsafeCheckpoint(ValueError):
    """A checkpoint asks for something a sensorppo checkpoint never holds; the message says what."""


def scan(raw: bytes | memoryview, numpy_allowed: bool) -> None:
    """Check a ``torch.save`` archive statically: bounded sizes, and only the globals sensorppo writes.

    Raises :class:`UnsafeCheckpoint` naming what is refused. Nothing in the file is built or called.
    """
    from torch._weights_only_unpickler import get_globals_in_pkl

    try:
        archive = zipfile.ZipFile(io.BytesIO(raw))
    except zipfile.BadZipFile:
        raise UnsafeCheckpoint("it is not a torch.save archive (zip); sensorppo reads no other format") from None
    with archive:
        infos = archive.infolist()
        total = sum(i.file_size for i in infos)
        if total > MAX_FILE_BYTES:
            raise UnsafeCheckpoint(f"its archive unpacks to {total:,} bytes, over the bound of {MAX_FILE_BYTES:,} "
                                   f"(SENSORPPO_MAX_CHECKPOINT_MB)")
        pickles = [i for i in infos if i.filename.endswith("data.pkl")]
        if len(pickles) != 1:
            raise UnsafeCheckpoint(f"it holds {len(pickles)} pickles, a torch.save archive holds one")
        if pickles[0].file_size > MAX_PICKLE_BYTES:
            raise UnsafeCheckpoint(f"its pickle is {pickles[0].file_size:,} bytes, over the bound of "
                                   f"{MAX_PICKLE_BYTES:,} (a sensorppo checkpoint's is a few hundred KB)")
        data = archive.read(pickles[0])
    try:
        names = get_globals_in_pkl(io.BytesIO(data))
    except Exception as err:  # noqa: BLE001 - an opcode the scanner does not know is refused, not trusted
        raise UnsafeCheckpoint(f"its pickle cannot be scanned ({type(err).__name__}: {err})") from None
    allowed = CHECKPOINT_GLOBALS | (NUMPY_GLOBALS if numpy_allowed else frozenset())
    refused = sorted(set(names) - allowed)
    if refused:
        raise UnsafeCheckpoint(f"asks for {', '.join(refused[:4])}, which a sensorppo checkpoint never holds")


# ---------------------------------------------------------------- checked numpy stand-ins


class _DtypeStub:
    """What ``numpy.dtype(code, align, copy)`` and its BUILD state describe, before any dtype exists."""

    def __init__(self, code: Any = None, *_: Any):
        self.code, self.state = code, None

    def __setstate__(self, state: Any) -> None:
        self.state = state

    def resolve(self) -> np.dtype:
        code, state = self.code, self.state
        if isinstance(code, str) and code == "?":
            code = "b1"
        if not isinstance(code, str) or code not in NUMERIC_CODES:
            raise UnsafeCheckpoint(f"holds a numpy dtype {str(code)[:20]!r}; only plain numeric dtypes "
                                   f"({', '.join(sorted(NUMERIC_CODES))}) are read")
        order = "="
        if state is not None:
            # (version, byteorder, subarray, names, fields, itemsize, alignment, flags): no subarray, no fields.
            if not isinstance(state, tuple) or len(state) < 5 or any(x is not None for x in state[2:5]):
                raise UnsafeCheckpoint("holds a numpy dtype with fields or a subarray; only plain numeric "
                                       "dtypes are read")
            order = state[1] if state[1] in ("<", ">", "|", "=") else None
            if order is None:
                raise UnsafeCheckpoint(f"holds a numpy dtype with byte order {str(state[1])[:8]!r}")
        dtype = np.dtype(code)
        return dtype.newbyteorder(order) if order in ("<", ">") else dtype


class _ArrayStub:
    """``numpy._core.multiarray._reconstruct(ndarray, shape, typecode)`` and its BUILD state, checked."""

    def __init__(self, *_: Any):
        self.value: np.ndarray | None = None

    def __setstate__(self, state: Any) -> None:
        # (version, shape, dtype, is_fortran, raw bytes)
        if not isinstance(state, tuple) or len(state) != 5:
            raise UnsafeCheckpoint("holds a numpy array whose state is not (version, shape, dtype, order, data)")
        _, shape, dtype, fortran, data = state
        if not isinstance(dtype, _DtypeStub):
            raise UnsafeCheckpoint("holds a numpy array without a plain dtype")
        dt = dtype.resolve()
        if (not isinstance(shape, tuple) or len(shape) > 32
                or not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape)):
            raise UnsafeCheckpoint(f"holds a numpy array of shape {str(shape)[:40]}")
        count = math.prod(shape)
        if count > MAX_ELEMENTS:
            raise UnsafeCheckpoint(f"holds a numpy array of {count:,} elements, over the bound of {MAX_ELEMENTS:,}")
        if not isinstance(data, bytes | bytearray) or len(data) != count * dt.itemsize:
            raise UnsafeCheckpoint(f"holds a numpy array of shape {shape} {dt} whose data is not "
                                   f"{count * dt.itemsize:,} bytes")
        flat = np.frombuffer(bytes(data), dtype=dt, count=count)
        self.value = flat.reshape(shape, order="F" if fortran else "C").copy()


class _ScalarStub:
    """``numpy._core.multiarray.scalar(dtype, bytes)``, checked."""

    def __init__(self, dtype: Any = None, data: Any = None, *_: Any):
        if not isinstance(dtype, _DtypeStub):
            raise UnsafeCheckpoint("holds a numpy scalar without a plain dtype")
        dt = dtype.resolve()
        if not isinstance(data, bytes) or len(data) != dt.itemsize:
            raise UnsafeCheckpoint(f"holds a numpy {dt} scalar whose data is not {dt.itemsize} bytes")
        self.value = np.frombuffer(data, dtype=dt, count=1)[0]


def _dtype_class(*_: Any) -> _DtypeStub:
    return _DtypeStub()


def numpy_reconstructors() -> list[Any]:
    """``torch.serialization.safe_globals`` entries: each numpy name earlier formats use, bound to its stand-in."""
    out: list[Any] = [(_DtypeStub, "numpy.dtype"), (_ArrayStub, "numpy.ndarray"),
                      (_ArrayStub, "sensorppo.rundir.safe_pickle._ArrayStub")]
    for module in ("numpy._core.multiarray", "numpy.core.multiarray"):
        out += [(_ArrayStub, f"{module}._reconstruct"), (_ScalarStub, f"{module}.scalar")]
    out += [(_dtype_class, name) for name in NUMPY_GLOBALS if name.startswith("numpy.dtypes.")]
    return out


def resolve(obj: Any) -> Any:
    """``obj`` with every checked stand-in replaced by the array or scalar it built (containers rebuilt)."""
    if isinstance(obj, _ArrayStub | _ScalarStub):
        if obj.value is None:
            raise UnsafeCheckpoint("holds a numpy array that was never filled")
        return obj.value
    if isinstance(obj, _DtypeStub):
        return obj.resolve()
    if isinstance(obj, dict):
        return type(obj)((k, resolve(v)) for k, v in obj.items()) if type(obj) is not dict else {
            k: resolve(v) for k, v in obj.items()}
    if type(obj) in (list, tuple):
        return type(obj)(resolve(v) for v in obj)
    return obj

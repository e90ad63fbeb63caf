"""Checkpoint files of a run directory: their format, atomic writes and verified, weights-only reads.

A checkpoint holds everything needed to continue exactly: parameters, optimizer state, normalization
statistics, env simulator states, failure-chain states, every random generator, the iteration and step,
the pending observation and the encoder's carried state. ``model.pt`` and snapshots have the same format
with the weights and statistics only.

Loading a file never runs code from it: every file is read with ``torch.load(weights_only=True)`` after a
static check of its pickle (:mod:`sensorppo.rundir.safe_pickle`). Files of this format hold tensors and
plain containers (numpy values are stored as tensors); files of format 2 and 1 also hold numpy arrays,
scalars and dtypes, admitted through checked stand-ins. ``trust=True`` (``--trust-checkpoint``) only admits
the earlier formats' numpy types in a file of any format. docs/security.md.
"""

from __future__ import annotations

import hashlib
import io
import os
import pickle
import re
import struct
import tempfile
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from sensorppo.devices import to_cpu
from sensorppo.rundir import safe_pickle
from sensorppo.rundir.layout import LAST, PREVIOUS
from sensorppo.util import atomic_write, check_writable_target, make_dir

FORMAT_VERSION = 3
"""3: numpy values stored as tensors, so a file loads with torch's default weights-only allow-list.
2: a header with the payload's length and SHA-256 before the ``torch.save`` bytes, numpy values pickled
as numpy objects (still read, with the exact numpy types allowed). 1: bare ``torch.save`` (still read,
without an integrity check)."""
READS = (1, 2, 3)
_MAGIC = b"SENSORPPO-CKPT\n"
_HEADER = struct.Struct("<IQ32s")  # format version, payload length, SHA-256 of the payload
TRUST_HINT = ("sensorppo reads checkpoints only with torch.load(weights_only=True), so no flag loads it "
              "(--trust-checkpoint / trust=True only admit the earlier formats' numpy types in any file)")

RUN_KEYS = ("config", "in_dim", "act_dim", "agent", "global_step", "pipeline.obs_rms", "pipeline.ret_rms")
"""What loading a run for evaluation needs from ``model.pt`` or a checkpoint."""
RESUME_KEYS = (*RUN_KEYS, "iteration", "optimizer", "pipeline", "noise_gens", "mb_rngs", "next_obs",
               "next_start", "state")
"""What resuming a run needs from a checkpoint."""


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used: missing, truncated, corrupt, of an unknown format, asking
    for a type a checkpoint never holds, or lacking a key."""


# ---------------------------------------------------------------- numpy values as tensors

_ARRAY, _SCALAR = "__ndarray__", "__numpy_scalar__"
_NUMERIC_KINDS = "biufc"  # bool, signed, unsigned, float, complex: what a tensor holds exactly


def _encode(obj: Any) -> Any:
    """``obj`` with every numpy array and scalar replaced by ``{"__ndarray__": tensor}`` (or ``__numpy_scalar__``)."""
    if isinstance(obj, np.ndarray | np.generic):
        arr = np.asarray(obj)
        if arr.dtype.kind not in _NUMERIC_KINDS:
            raise TypeError(f"a checkpoint holds numeric numpy values only, got dtype {arr.dtype}")
        return {_ARRAY if isinstance(obj, np.ndarray) else _SCALAR: torch.from_numpy(arr.copy())}
    if isinstance(obj, dict):
        return {k: _encode(v) for k, v in obj.items()}
    if type(obj) in (list, tuple):
        return type(obj)(_encode(v) for v in obj)
    return obj


def _decode(obj: Any) -> Any:
    """The inverse of :func:`_encode`: the numpy arrays and scalars back (same dtype, same values)."""
    if isinstance(obj, dict):
        if len(obj) == 1 and isinstance(next(iter(obj.values())), torch.Tensor):
            key, value = next(iter(obj.items()))
            if key == _ARRAY:
                return value.numpy()
            if key == _SCALAR:
                return value.numpy()[()]
        return {k: _decode(v) for k, v in obj.items()}
    if type(obj) in (list, tuple):
        return type(obj)(_decode(v) for v in obj)
    return obj


def save_checkpoint(path: Path, payload: dict[str, Any], keep_previous: bool = False) -> None:
    """Write ``payload`` with its length and checksum, atomically (temporary file, then rename).

    ``keep_previous``: the file being replaced is kept as ``prev.pt`` beside it, renamed only once the new
    one is completely on disk, so a failed write (a full disk, a kill) leaves both earlier files intact.
    """
    make_dir(path.parent)  # a linked checkpoints/ is refused, not written through
    buffer = io.BytesIO()
    torch.save(_encode({"format_version": FORMAT_VERSION, **to_cpu(payload)}), buffer)
    body = buffer.getbuffer()

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            f.write(_MAGIC + _HEADER.pack(FORMAT_VERSION, len(body), hashlib.sha256(body).digest()))
            f.write(body)
            f.flush()
            os.fsync(f.fileno())  # on disk before the rename makes it the checkpoint

    if keep_previous and path.exists():
        previous = check_writable_target(path.with_name(PREVIOUS))
        check_writable_target(path)
        fd, name = tempfile.mkstemp(dir=path.parent, prefix=f"{path.name}.", suffix=".tmp")  # exclusive
        os.close(fd)
        tmp = Path(name)
        try:
            write(tmp)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        os.replace(path, previous)
        os.replace(tmp, path)
    else:
        atomic_write(path, write)


def _payload(path: Path, raw: bytes) -> tuple[int, bytes]:
    """(format version, the torch.save bytes) of a file, its header checked."""
    if not raw.startswith(_MAGIC):
        return 1, raw  # format 1: a bare torch.save file
    start = len(_MAGIC) + _HEADER.size
    if len(raw) < start:
        raise CheckpointError(f"{path} is truncated ({len(raw)} bytes, header incomplete)")
    version, length, digest = _HEADER.unpack_from(raw, len(_MAGIC))
    if version not in READS[1:]:
        raise CheckpointError(f"{path}: checkpoint format {version} is not one this version reads "
                              f"({', '.join(map(str, READS))}); use the sensorppo version that wrote it")
    body = raw[start:]
    if len(body) != length:
        raise CheckpointError(f"{path} is truncated: {len(body)} of {length} payload bytes")
    if hashlib.sha256(body).digest() != digest:
        raise CheckpointError(f"{path} is corrupt: its SHA-256 does not match the one written with it")
    return version, body


def _refused_types(body: bytes, err: Exception) -> str:
    """The types a refused file asked for, from its pickle (statically) or else from torch's message."""
    names: list[str] = []
    try:
        names = sorted(torch.serialization.get_unsafe_globals_in_checkpoint(io.BytesIO(body)))
    except Exception:  # noqa: BLE001 - not a zip checkpoint: the message below still names the type
        pass
    if not names:
        text = str(err)
        found = re.findall(r"GLOBAL ([\w.]+) was not an allowed global", text)
        found += re.findall(r"got <class '([^']+)'>", text)
        names = sorted(set(found))
    return ", ".join(names[:4]) or "a type outside the allow-list"


def load_checkpoint(path: Path, trust: bool = False) -> dict[str, Any]:
    """Read a checkpoint, checking its length and checksum; :class:`CheckpointError` names what is wrong.

    The payload is read with ``torch.load(weights_only=True)``; a file that asks for a type sensorppo
    never writes is refused. ``trust=True`` admits the numpy types of formats 1-2 in a file of any format;
    it never switches to the full unpickler, so no file can run code here.
    """
    path = Path(path)
    try:
        size = os.stat(path).st_size
    except FileNotFoundError:
        raise CheckpointError(f"{path} does not exist") from None
    if os.path.isdir(path):
        raise CheckpointError(f"{path} is a directory, not a checkpoint")
    if size > safe_pickle.MAX_FILE_BYTES:  # bounded before a byte is read
        raise CheckpointError(f"{path} is {size:,} bytes, over the bound of {safe_pickle.MAX_FILE_BYTES:,} "
                              f"(set SENSORPPO_MAX_CHECKPOINT_MB to read larger checkpoints you trust)")
    if size == 0:
        raise CheckpointError(f"{path} is empty (0 bytes): not a checkpoint (a copy cut short?)")
    try:
        raw = path.read_bytes()
    except IsADirectoryError:
        raise CheckpointError(f"{path} is a directory, not a checkpoint") from None
    version, body = _payload(path, raw)
    numpy_allowed = version < FORMAT_VERSION or trust
    try:
        safe_pickle.scan(body, numpy_allowed)
    except safe_pickle.UnsafeCheckpoint as err:
        earlier = f" (checkpoint format {version}, written by an earlier sensorppo)" if version < 3 else ""
        raise CheckpointError(f"{path}{earlier} {err}; not loaded, since unpickling it could run code or exhaust "
                              f"memory; {TRUST_HINT}") from None
    allowed = safe_pickle.numpy_reconstructors() if numpy_allowed else []
    try:
        with torch.serialization.safe_globals(allowed):
            data = torch.load(io.BytesIO(body), map_location="cpu", weights_only=True)
        data = safe_pickle.resolve(data) if numpy_allowed else data
    except safe_pickle.UnsafeCheckpoint as err:
        raise CheckpointError(f"{path} {err}; not loaded") from None
    except Exception as err:  # noqa: BLE001 - any unreadable file is reported the same way
        if isinstance(err, pickle.UnpicklingError) and "Weights only load failed" in str(err):
            with torch.serialization.safe_globals(allowed):
                types = _refused_types(body, err)
            earlier = f" (checkpoint format {version}, written by an earlier sensorppo)" if version < 3 else ""
            raise CheckpointError(f"{path}{earlier} asks for {types}, which a sensorppo checkpoint never holds; "
                                  f"not loaded, since unpickling it could run code from the file; "
                                  f"{TRUST_HINT}") from None
        first = (str(err).splitlines() or [""])[0]
        raise CheckpointError(f"{path} cannot be read ({type(err).__name__}: {first})") from err
    if not isinstance(data, dict) or data.get("format_version") not in READS:
        version = data.get("format_version") if isinstance(data, dict) else None
        raise CheckpointError(f"{path}: checkpoint format {version} is not one this version reads "
                              f"({', '.join(map(str, READS))})")
    return _decode(data) if data["format_version"] == 3 else data


def require(data: dict[str, Any], path: Path, keys: Iterable[str]) -> None:
    """:class:`CheckpointError` naming the first of ``keys`` (dotted: ``pipeline.obs_rms``) ``data`` lacks."""
    for key in keys:
        node: Any = data
        for part in key.split("."):
            if not isinstance(node, dict) or part not in node:
                raise CheckpointError(f"{path} lacks the key {key!r}: it is not a complete sensorppo "
                                      f"checkpoint (damaged, or written by another program)")
            node = node[part]


def load_resume_checkpoint(ckpt_dir: Path, done_iteration: int | None = None,
                           trust: bool = False) -> tuple[dict[str, Any], str]:
    """The newest usable checkpoint in ``ckpt_dir`` (``last.pt``, else ``prev.pt``) and a line saying which.

    ``done_iteration`` (from status.json) is how far the run had got, to say how many iterations a fallback
    redoes. Raises :class:`CheckpointError` naming both files when neither can be used.
    """
    errors = []
    for name in (LAST, PREVIOUS):
        try:
            data = load_checkpoint(ckpt_dir / name, trust=trust)
            require(data, ckpt_dir / name, RESUME_KEYS)
        except CheckpointError as err:
            errors.append(str(err))
            continue
        it = int(data["iteration"])
        if name == LAST:
            return data, f"resuming from {ckpt_dir / name} (iteration {it})"
        redo = f", redoing {done_iteration - it} iteration(s)" if done_iteration is not None else ""
        return data, f"{errors[0]}; falling back to {ckpt_dir / name} (iteration {it}{redo})"
    raise CheckpointError(f"no usable checkpoint to resume from: {'; '.join(errors)}. Start the run over with "
                          f"--force (or delete {ckpt_dir.parent}), or restore a checkpoint from a backup")

"""Checkpoints (atomic) and loading a trained run back for evaluation or analysis.

A checkpoint holds everything needed to continue exactly: parameters, optimizer state, normalization
statistics, env simulator states, failure-chain states, every random generator, the iteration and step,
the pending observation and the encoder's carried state. ``model.pt`` (the final model) has the same
format, so evaluation can load either.

Loading a file never runs code from it: every file is read with ``torch.load(weights_only=True)``, whose
unpickler builds tensors and plain containers only. Files of this format hold nothing else (numpy values
are stored as tensors); files of format 2 and 1 also hold numpy arrays, scalars and dtypes, which are
allowed by exact name and nothing more. A file asking for any other type is refused with one line naming
it, and no setting loads it otherwise: ``trust=True`` (``--trust-checkpoint``) only admits the earlier
formats' numpy types in a file of any format. docs/security.md.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import os
import pickle
import re
import struct
import tempfile
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from sensorppo.agent import Agent
from sensorppo.config import TrainConfig
from sensorppo.devices import resolve_device, to_cpu
from sensorppo.rundir import CHECKPOINTS, LAST, MODEL, PREVIOUS, SNAPSHOTS, safe_pickle, snapshot_name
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


def build_agent(cfg: TrainConfig, in_dim: int, act_dim: int) -> Agent:
    """The agent a config describes (weights initialized from the config's seeds)."""
    # UniTS splits its input into features and mask bits only when the mask is appended.
    arch = dataclasses.replace(cfg.arch, units_has_mask=cfg.mask_appended)
    return Agent(cfg.seeds, in_dim, act_dim, encoder=cfg.encoder, arch=arch, preset=cfg.preset,
                 init_log_std=cfg.init_log_std, precision=cfg.precision, action_space=cfg.action_space)


@dataclass
class LoadedRun:
    """A trained run: its config, its agent (K seeds) and the frozen observation statistics."""

    run_dir: Path
    config: TrainConfig
    agent: Agent
    obs_rms: dict[str, np.ndarray]  # mean, var [K, obs_dim]; count [K]
    ret_rms: dict[str, np.ndarray]  # reward-normalization statistics (var [K]): critic values are in these units
    global_step: int
    in_dim: int
    act_dim: int


class RunFileMissing(FileNotFoundError):
    """A run lacks ``model.pt`` (or its last checkpoint). The message says how to read the latest checkpoint
    in Python (``which='last'``); ``cli_message`` says it as a command-line flag (``--which last``)."""

    def __init__(self, path: Path, why: str | None = None):
        self.path = path
        if why is not None:  # a snapshot asked for with at=STEP
            super().__init__(f"{path} does not exist: {why}")
            self.cli_message = str(self)
            return
        super().__init__(f"{path} does not exist (is the run finished? try which='last')")
        self.cli_message = f"{path} does not exist (is the run finished? --which last reads its latest checkpoint)"


def kept_snapshots(run_dir: str | Path) -> list[int]:
    """The steps of the models a run kept along training (``snapshots/model-STEP.pt``), increasing."""
    folder = Path(run_dir) / SNAPSHOTS
    if not folder.is_dir() or folder.is_symlink():
        return []
    steps = []
    for name in os.listdir(folder):
        stem = name.removeprefix("model-").removesuffix(".pt")
        if name.startswith("model-") and name.endswith(".pt") and stem.isdigit():
            steps.append(int(stem))
    return sorted(steps)


def run_file(run_dir: str | Path, which: str, at: int | None = None) -> Path:
    """``RUN_DIR/model.pt`` (``which="final"``), ``RUN_DIR/checkpoints/last.pt`` (``"last"``), or with ``at``
    the model kept at that step (``RUN_DIR/snapshots/model-STEP.pt``, ``--keep-models-at``)."""
    if which not in ("final", "last"):
        raise ValueError(f"which must be 'final' or 'last', got {which!r}")
    if at is not None:
        if which != "final":
            raise ValueError("give either at=STEP (a kept snapshot) or which='last', not both")
        if isinstance(at, bool) or not isinstance(at, int) or at < 1:
            raise ValueError(f"at must be a step count >= 1 (one of the run's --keep-models-at), got {at!r}")
        path = Path(run_dir) / snapshot_name(at)
        if not path.exists():
            kept = kept_snapshots(run_dir)
            raise RunFileMissing(path, f"the run kept models at {', '.join(map(str, kept))}" if kept
                                 else "the run kept no snapshots (train with --keep-models-at)")
        return path
    return Path(run_dir) / (MODEL if which == "final" else f"{CHECKPOINTS}/{LAST}")


def _agrees_with_config_json(run_dir: Path, cfg: TrainConfig, path: Path) -> None:
    """The checkpoint's config is the one config.json shows (``info`` reads config.json): a run whose two
    records disagree is damaged or forged, and is refused naming the keys that differ."""
    from sensorppo.rundir import CONFIG, RunDirError, read_config

    if not (run_dir / CONFIG).is_file():
        return
    try:
        shown = read_config(run_dir / CONFIG)
    except (RunDirError, FileNotFoundError) as err:
        raise CheckpointError(f"{run_dir / CONFIG} cannot be read ({err})") from None
    a, b = shown.comparable(), cfg.comparable()
    differ = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k) and k != "action_space")
    if differ:
        raise CheckpointError(f"{path} and {run_dir / CONFIG} describe different runs (they differ in "
                              f"{', '.join(differ[:6])}); refusing to use either: the run is damaged or was "
                              f"edited (restore it from a copy)")


def check_statistics(obs_rms: Any, ret_rms: Any, k: int, in_dim: int, mask_appended: bool, path: Path) -> None:
    """The normalization statistics a checkpoint holds: the keys, shapes ``[K, d]`` / ``[K]``, finite, var >= 0."""
    d = in_dim // 2 if mask_appended else in_dim
    expect = {"obs_rms.mean": (k, d), "obs_rms.var": (k, d), "obs_rms.count": (k,), "ret_rms.var": (k,)}
    for key, shape in expect.items():
        group, name = key.split(".")
        table = obs_rms if group == "obs_rms" else ret_rms
        if not isinstance(table, dict) or name not in table:
            raise CheckpointError(f"{path} lacks the statistic pipeline.{key}: not a complete sensorppo checkpoint")
        value = np.asarray(table[name])
        if value.dtype.kind not in "biuf" or tuple(value.shape) != shape:
            raise CheckpointError(f"{path}: pipeline.{key} has shape {tuple(value.shape)} ({value.dtype}), "
                                  f"expected {shape} of numbers for {k} seed(s) and {d} features")
        if not np.isfinite(value).all() or (name in ("var", "count") and (value < 0).any()):
            raise CheckpointError(f"{path}: pipeline.{key} holds NaN, inf or a negative value; the frozen "
                                  f"statistics would turn every observation into junk")


def load_run(run_dir: str | Path, which: str = "final", device: str = "cpu", trust: bool = False,
             at: int | None = None) -> LoadedRun:
    """Load ``model.pt`` (``which="final"``), ``checkpoints/last.pt`` (``"last"``) or, with ``at``, the model
    kept at that step (``snapshots/model-STEP.pt``) of a run directory, with the agent on ``device`` (cpu,
    cuda, cuda:N, auto) whatever device trained it.

    ``trust``: admit the earlier formats' numpy types in a file of any format; loading stays weights-only
    (see :func:`load_checkpoint`)."""
    run_dir = Path(run_dir)
    path = run_file(run_dir, which, at)
    if not path.exists():
        raise RunFileMissing(path)
    data = load_checkpoint(path, trust=trust)
    require(data, path, RUN_KEYS)
    try:
        cfg = TrainConfig.from_record(data["config"])
        _agrees_with_config_json(run_dir, cfg, path)
        kind = data.get("action_space", "box")  # absent in runs that predate discrete actions: box
        if kind != cfg.action_space:
            raise ValueError(f"the checkpoint's action_space {kind!r} differs from its config's "
                             f"{cfg.action_space!r}")
        agent = build_agent(cfg, int(data["in_dim"]), int(data["act_dim"]))
        agent.load_state_dict(data["agent"])
    except (TypeError, ValueError, RuntimeError) as err:
        raise CheckpointError(f"{path}: its config or weights do not describe an agent ({type(err).__name__}: "
                              f"{str(err).splitlines()[0][:200]})") from None
    obs_rms, ret_rms = data["pipeline"]["obs_rms"], data["pipeline"]["ret_rms"]
    check_statistics(obs_rms, ret_rms, cfg.num_seeds, int(data["in_dim"]), cfg.mask_appended, path)
    bad = [name for name, value in agent.state_dict().items()
           if value.is_floating_point() and not bool(torch.isfinite(value).all())]
    if bad:
        raise CheckpointError(f"{path}: the weights {', '.join(bad[:3])} hold NaN or inf; an agent with them "
                              f"would evaluate to junk (a seed frozen in training is recorded in status.json)")
    agent.to(resolve_device(device))
    agent.eval()
    return LoadedRun(run_dir, cfg, agent, obs_rms, ret_rms,
                     int(data["global_step"]),
                     int(data["in_dim"]), int(data["act_dim"]))

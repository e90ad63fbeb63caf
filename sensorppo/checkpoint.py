"""Checkpoints (atomic) and loading a trained run back for evaluation or analysis.

A checkpoint holds everything needed to continue exactly: parameters, optimizer state, normalization
statistics, env simulator states, failure-chain states, every random generator, the iteration and step,
the pending observation and the encoder's carried state. ``model.pt`` (the final model) has the same
format, so evaluation can load either.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import os
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from sensorppo.agent import Agent
from sensorppo.config import TrainConfig
from sensorppo.devices import resolve_device, to_cpu
from sensorppo.util import atomic_write

FORMAT_VERSION = 2
"""2: a header with the payload's length and SHA-256 before the ``torch.save`` bytes. 1: bare ``torch.save``
(still read, without an integrity check)."""
_MAGIC = b"SENSORPPO-CKPT\n"
_HEADER = struct.Struct("<IQ32s")  # format version, payload length, SHA-256 of the payload

LAST, PREVIOUS = "last.pt", "prev.pt"


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used: missing, truncated, corrupt, or of an unknown format."""


def save_checkpoint(path: Path, payload: dict[str, Any], keep_previous: bool = False) -> None:
    """Write ``payload`` with its length and checksum, atomically (temporary file, then rename).

    ``keep_previous``: the file being replaced is kept as ``prev.pt`` beside it, renamed only once the new
    one is completely on disk, so a failed write (a full disk, a kill) leaves both earlier files intact.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()
    torch.save({"format_version": FORMAT_VERSION, **to_cpu(payload)}, buffer)
    body = buffer.getbuffer()

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            f.write(_MAGIC + _HEADER.pack(FORMAT_VERSION, len(body), hashlib.sha256(body).digest()))
            f.write(body)
            f.flush()
            os.fsync(f.fileno())  # on disk before the rename makes it the checkpoint

    if keep_previous and path.exists():
        tmp = path.with_name(path.name + ".tmp")
        try:
            write(tmp)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        os.replace(path, path.with_name(PREVIOUS))
        os.replace(tmp, path)
    else:
        atomic_write(path, write)


def load_checkpoint(path: Path) -> dict[str, Any]:
    """Read a checkpoint, checking its length and checksum; :class:`CheckpointError` names what is wrong."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise CheckpointError(f"{path} does not exist") from None
    if raw.startswith(_MAGIC):
        start = len(_MAGIC) + _HEADER.size
        if len(raw) < start:
            raise CheckpointError(f"{path} is truncated ({len(raw)} bytes, header incomplete)")
        version, length, digest = _HEADER.unpack_from(raw, len(_MAGIC))
        if version != FORMAT_VERSION:
            raise CheckpointError(f"{path}: checkpoint format {version} is not one this version reads "
                                  f"({FORMAT_VERSION}, or 1); use the sensorppo version that wrote it")
        body = memoryview(raw)[start:]
        if len(body) != length:
            raise CheckpointError(f"{path} is truncated: {len(body)} of {length} payload bytes")
        if hashlib.sha256(body).digest() != digest:
            raise CheckpointError(f"{path} is corrupt: its SHA-256 does not match the one written with it")
        source: Any = io.BytesIO(body)
    else:
        source = io.BytesIO(raw)  # format 1: a bare torch.save file
    try:
        # Our own files hold numpy arrays and generator states, so the full unpickler is needed.
        data = torch.load(source, map_location="cpu", weights_only=False)
    except Exception as err:  # noqa: BLE001 - any unreadable file is reported the same way
        raise CheckpointError(f"{path} cannot be read ({type(err).__name__}: {str(err).splitlines()[0]})") from err
    if not isinstance(data, dict) or data.get("format_version") not in (1, FORMAT_VERSION):
        version = data.get("format_version") if isinstance(data, dict) else None
        raise CheckpointError(f"{path}: checkpoint format {version} is not one this version reads "
                              f"({FORMAT_VERSION}, or 1)")
    return data


def load_resume_checkpoint(ckpt_dir: Path, done_iteration: int | None = None) -> tuple[dict[str, Any], str]:
    """The newest usable checkpoint in ``ckpt_dir`` (``last.pt``, else ``prev.pt``) and a line saying which.

    ``done_iteration`` (from status.json) is how far the run had got, to say how many iterations a fallback
    redoes. Raises :class:`CheckpointError` naming both files when neither can be used.
    """
    errors = []
    for name in (LAST, PREVIOUS):
        try:
            data = load_checkpoint(ckpt_dir / name)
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
                 init_log_std=cfg.init_log_std, precision=cfg.precision)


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


def load_run(run_dir: str | Path, which: str = "final", device: str = "cpu") -> LoadedRun:
    """Load ``model.pt`` (``which="final"``) or ``checkpoints/last.pt`` (``"last"``) of a run directory,
    with the agent on ``device`` (cpu, cuda, cuda:N, auto) whatever device trained it."""
    run_dir = Path(run_dir)
    if which not in ("final", "last"):
        raise ValueError(f"which must be 'final' or 'last', got {which!r}")
    path = run_dir / ("model.pt" if which == "final" else "checkpoints/last.pt")
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist (is the run finished? try which='last')")
    data = load_checkpoint(path)
    cfg = TrainConfig.from_record(data["config"])
    agent = build_agent(cfg, data["in_dim"], data["act_dim"])
    agent.load_state_dict(data["agent"])
    agent.to(resolve_device(device))
    agent.eval()
    return LoadedRun(run_dir, cfg, agent, data["pipeline"]["obs_rms"], data["pipeline"]["ret_rms"],
                     int(data["global_step"]),
                     int(data["in_dim"]), int(data["act_dim"]))

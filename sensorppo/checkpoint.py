"""Loading a trained run back for evaluation or analysis (the checkpoint file format is
:mod:`sensorppo.rundir.checkpoint_file`).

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

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from sensorppo.agent import Agent, build_agent  # noqa: F401 - build_agent re-exported: its earlier home
from sensorppo.config import TrainConfig
from sensorppo.devices import resolve_device
from sensorppo.rundir import CHECKPOINTS, LAST, MODEL, SNAPSHOTS, snapshot_name
from sensorppo.rundir.checkpoint_file import (  # noqa: F401 - the file format's names, re-exported here
    FORMAT_VERSION,
    READS,
    RESUME_KEYS,
    RUN_KEYS,
    TRUST_HINT,
    CheckpointError,
    load_checkpoint,
    load_resume_checkpoint,
    require,
    save_checkpoint,
)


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

"""Checkpoints (atomic) and loading a trained run back for evaluation or analysis.

A checkpoint holds everything needed to continue exactly: parameters, optimizer state, normalization
statistics, env simulator states, failure-chain states, every random generator, the iteration and step,
the pending observation and the encoder's carried state. ``model.pt`` (the final model) has the same
format, so evaluation can load either.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from sensorppo.agent import Agent
from sensorppo.config import TrainConfig
from sensorppo.devices import resolve_device, to_cpu
from sensorppo.util import atomic_write

FORMAT_VERSION = 1


def save_checkpoint(path: Path, payload: dict[str, Any]) -> None:
    """``torch.save`` to a temporary file, then rename: a kill never leaves a torn checkpoint."""
    path.parent.mkdir(parents=True, exist_ok=True)
    data = {"format_version": FORMAT_VERSION, **to_cpu(payload)}
    atomic_write(path, lambda tmp: torch.save(data, tmp))


def load_checkpoint(path: Path) -> dict[str, Any]:
    # Our own files hold numpy arrays and generator states, so the full unpickler is needed.
    data = torch.load(path, map_location="cpu", weights_only=False)
    if data.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{path}: checkpoint format {data.get('format_version')} is not {FORMAT_VERSION}")
    return data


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
    cfg = TrainConfig.from_dict(data["config"])
    agent = build_agent(cfg, data["in_dim"], data["act_dim"])
    agent.load_state_dict(data["agent"])
    agent.to(resolve_device(device))
    agent.eval()
    return LoadedRun(run_dir, cfg, agent, data["pipeline"]["obs_rms"], data["pipeline"]["ret_rms"],
                     int(data["global_step"]),
                     int(data["in_dim"]), int(data["act_dim"]))

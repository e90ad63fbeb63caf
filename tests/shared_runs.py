"""Trained runs shared by several test modules (conftest's session fixtures build them once)."""

from __future__ import annotations

import shutil
from pathlib import Path

from sensorppo.config import TrainConfig
from sensorppo.encoders import EncoderConfig, known_encoders
from sensorppo.train import train

TINY_ARCH = EncoderConfig(hidden_size=16, num_heads=2, window=4, memory_len=4, dropout=0.0, prompt_tokens=2,
                          num_layers=1)


def train_tiny_encoder_runs(root: Path) -> dict[str, Path]:
    """One Hopper-v4 run per registered encoder under ``root``: 2 seeds, one iteration of 128 steps under the
    paper's failures, the smallest architecture."""
    out = {}
    for enc in known_encoders():
        cfg = TrainConfig(env="Hopper-v4", encoder=enc, failure="paper", seed=1, num_seeds=2, total_steps=128,
                          num_steps=128, num_minibatches=2, update_epochs=1, seq_len=16, burn_in=8, arch=TINY_ARCH,
                          run_dir=str(root / enc), progress=False, tensorboard=False)
        out[enc] = train(cfg)
    return out


def copy_runs(runs: dict[str, Path], root: Path) -> dict[str, Path]:
    """Copies of ``{name: run_dir}`` under ``root``, for a module that writes into its runs."""
    return {name: Path(shutil.copytree(run, Path(root) / name)) for name, run in runs.items()}

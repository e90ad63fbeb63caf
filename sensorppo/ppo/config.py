"""PPO's own settings: CleanRL's update and the sequence-training rules, one frozen dataclass.

Defaults are the paper's PPO table (CleanRL's ``ppo_continuous_action`` defaults). ``sensorppo.ppo`` reads
only these fields; :class:`sensorppo.config.TrainConfig` extends this class with the run, pipeline and
encoder settings.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

ADAM_KERNELS = ("fused", "foreach")
"""The values of ``PPOConfig.adam_kernel`` (see there)."""


@dataclass(frozen=True)
class PPOConfig:
    """Hyperparameters of the PPO update and of sequence training (truncated BPTT with burn-in)."""

    # ---- PPO (paper table = CleanRL ppo_continuous_action defaults) ----
    learning_rate: float = 3e-4
    """Adam learning rate."""
    anneal_lr: bool = True
    """Anneal the learning rate linearly to 0 over training."""
    num_steps: int = 2048
    """Rollout length per seed per iteration."""
    gamma: float = 0.99
    """Discount factor."""
    gae_lambda: float = 0.95
    """GAE lambda."""
    num_minibatches: int = 32
    """Minibatches per epoch (sequence encoders: 1/num_minibatches of the segments each)."""
    update_epochs: int = 10
    """PPO epochs per iteration."""
    norm_adv: bool = True
    """Normalize advantages per minibatch (per seed)."""
    clip_coef: float = 0.2
    """PPO surrogate clipping coefficient."""
    clip_vloss: bool = True
    """Clip the value loss as CleanRL does."""
    ent_coef: float = 0.0
    """Entropy coefficient."""
    vf_coef: float = 0.5
    """Value loss coefficient."""
    max_grad_norm: float = 0.5
    """Per-seed global gradient norm clip."""
    adam_eps: float = 1e-5
    """Adam epsilon."""
    adam_kernel: Literal["fused", "foreach"] = "fused"
    """Adam's arithmetic: fused (torch's one-pass fused kernel, ~5x faster on CPU; equal to foreach up to float
    rounding, ~1e-7 per step) or foreach (torch.optim.Adam(foreach=True) op for op, bitwise as runs made before
    the fused kernel existed; config.json files without this key are such runs). Like the device, not part of
    a run's identity: a resumed run uses the kernel it is given."""
    old_logprob: Literal["rollout", "recompute"] = "rollout"
    """Where PPO's old log-probs and values come from: rollout (what the rollout forward computed, CleanRL) or
    recompute (the stored batch evaluated once by the training forward before the first epoch: no grad, no
    dropout, same precision), so the first ratio is exactly 1 even when the two forwards round differently."""
    target_kl: float | None = None
    """CleanRL's early stop: a seed stops this iteration's epochs once the approx KL of an epoch's last
    minibatch exceeds this (per seed, with its own Adam step count; None = off, the paper's setting)."""
    bootstrap_truncated: bool = False
    """Bootstrap the value at time-limit truncations (off = CleanRL: truncation treated as termination)."""

    # ---- sequence training ----
    seq_len: int = 16
    """Segment length for truncated BPTT (sequence encoders)."""
    burn_in: int | Literal["exact"] = 8
    """Steps re-run without gradient before each segment from the stored state (encoders with state);
    "exact": the encoder's state horizon (GTrXL: num_layers x memory_len), which rebuilds the state exactly
    (docs/training.md)."""

    def __post_init__(self) -> None:
        validate_ppo(self)


def _check(ok: bool, message: str) -> None:
    if not ok:
        raise ValueError(message)


def flag(name: str) -> str:
    """The command-line flag of a config field: ``learning_rate`` -> ``--learning-rate``."""
    return "--" + name.replace("_", "-")


def _number(cfg: PPOConfig, name: str, allowed: str, ok) -> None:
    """``name`` must be a finite number for which ``ok`` holds (NaN and inf would train to garbage)."""
    value = getattr(cfg, name)
    _check(isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value) and ok(value),
           f"{name} ({flag(name)}) must be a finite number {allowed}, got {value!r}")


def validate_ppo(cfg: PPOConfig) -> None:
    """Reject bad PPO settings, naming the field, its flag, its value and what is allowed."""
    _number(cfg, "learning_rate", "> 0", lambda v: v > 0)
    _number(cfg, "gamma", "in (0, 1]", lambda v: 0.0 < v <= 1.0)
    _number(cfg, "gae_lambda", "in [0, 1]", lambda v: 0.0 <= v <= 1.0)
    _check(cfg.update_epochs >= 1, f"update_epochs must be >= 1, got {cfg.update_epochs}")
    _check(cfg.num_minibatches >= 1, f"num_minibatches must be >= 1, got {cfg.num_minibatches}")
    _check(
        cfg.num_steps % cfg.num_minibatches == 0,
        f"num_steps ({cfg.num_steps}) must be divisible by num_minibatches ({cfg.num_minibatches})",
    )
    _check(cfg.seq_len >= 1, f"seq_len must be >= 1, got {cfg.seq_len}")
    _check(cfg.burn_in == "exact" or (type(cfg.burn_in) is int and cfg.burn_in >= 0),
           f"burn_in must be an integer >= 0 or 'exact', got {cfg.burn_in!r}")
    _number(cfg, "clip_coef", "> 0", lambda v: v > 0)
    _number(cfg, "ent_coef", ">= 0", lambda v: v >= 0)
    _number(cfg, "vf_coef", ">= 0", lambda v: v >= 0)
    if cfg.target_kl is not None:
        _number(cfg, "target_kl", "> 0 (or None: off)", lambda v: v > 0)
    _check(cfg.adam_kernel in ADAM_KERNELS,
           f"adam_kernel must be one of {', '.join(ADAM_KERNELS)}, got {cfg.adam_kernel!r}")
    _check(cfg.old_logprob in ("rollout", "recompute"),
           f"old_logprob must be rollout or recompute, got {cfg.old_logprob!r}")
    _number(cfg, "max_grad_norm", "> 0", lambda v: v > 0)
    _number(cfg, "adam_eps", "> 0", lambda v: v > 0)

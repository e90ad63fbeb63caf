"""``BoundArgs``, the arguments of ``sensorppo bound``, and the rules for its per-sensor lists.

Shared by the command line (:mod:`sensorppo.bound.cli`) and the run-based estimate
(:mod:`sensorppo.bound.run_estimate`), so that neither imports the other.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Literal

import numpy as np
import tyro

from sensorppo.failure.settings import OVERRIDE_NAMES

DEFAULT_OBS_DIM = 11
"""d when every per-sensor value is a single one and --obs-dim is not given (Hopper-v4)."""

FAILURE_OVERRIDES = OVERRIDE_NAMES
"""The BoundArgs fields that override a failure preset (the failure settings' own override names)."""

PER_SENSOR = ("pi_x", "B", "h")
"""The BoundArgs fields that take one value per sensor (or one for all)."""


@dataclass
class BoundArgs:
    """Evaluate the robustness bound (Theorem 5.1). Per-sensor lists: one value each, or one for all."""

    gamma: float | None = None
    """Discount factor; default 0.99, or the run's gamma with --run."""
    delta: float = 0.05
    """The bound holds with probability at least 1 - delta."""
    pi_x: list[float] | None = None
    """Per-sensor stationary availability; default: the failure model's. Given without failure settings,
    no failure model is used and --tau is required."""
    failure: str | None = None
    """Failure preset that pi_x and tau come from; default paper, or the run's training failure with --run
    (paper if it trained without failures)."""
    p_fail: float | None = None
    """Override the preset's per-sensor failure probability."""
    p_recover: float | None = None
    """Override the preset's per-sensor recovery probability."""
    p_group_fail: float | None = None
    """Override the preset's group failure probability."""
    p_group_recover: float | None = None
    """Override the preset's group recovery probability."""
    groups: int | str | None = None
    """Override the preset's sensor groups: a number, or index lists separated by ';' ("0,1,2;3,4,5")."""
    obs_dim: int | None = None
    """Number of observed features d when every per-sensor value is a single one (default 11, Hopper).
    Lists of more than one value set d themselves. Not used with --run (the run's inputs set d)."""
    B: list[float] | None = None
    """Bound on |h_i(s)| (normalized features), per sensor or one for all."""
    h: list[float] | None = None
    """Stationary mean of |h_i(S)|, per sensor or one for all."""
    L_pi: float | None = None
    """Wasserstein-Lipschitz constant of the policy (L1 on observations)."""
    L_Q: float | None = None
    """Lipschitz constant of Q in the action."""
    tau: float | None = None
    """Mixing time; default: the mask chain's (see --tau-source)."""
    tau_source: Literal["exact", "spectral"] = "exact"
    """Which mask-chain tau to use when --tau is not given: exact t_mix(1/8) (a lower bound on the
    theorem's tau) or the shortcut ln4/min(gap) (an approximation; not an upper bound)."""
    B_source: Literal["visited", "clip"] = "visited"
    """With --run, when --B is not given: B_i as the largest |h_i| over the visited states (a lower bound
    on the supremum) or the observation clip obs_clip (certified: normalized features are clipped to it)."""
    json: bool = False
    """Print JSON instead of the readable summary."""
    run: str | None = None
    """Estimate the constants from the trained run in this directory (Markov policies only: MLP)."""
    env_imports: Annotated[tuple[str, ...], tyro.conf.arg(name="env_import", metavar="MODULE"),
                           tyro.conf.UseAppendAction] = ()
    """With --run: a module the run's env needs imported; a run directory never makes sensorppo import a
    module by itself, so name each one you trust (give the flag once per module)."""
    which: Literal["final", "last"] = "final"
    """With --run: the final model or the last checkpoint."""
    device: str = "cpu"
    """With --run: where the agent runs (cpu, cuda, cuda:N, auto); the estimators themselves run on the CPU."""
    trust_checkpoint: bool = False
    """With --run: admit the earlier checkpoint formats' numpy types in a file of any format;
    loading stays torch.load(weights_only=True), so no setting runs code from a file (docs/security.md)."""
    seed_index: int = 0
    """With --run: which of the run's K seeds (0-based)."""
    episodes: int = 10
    """With --run: evaluation episodes for the state sample and the measured degradation."""
    eval_seed: int = 1_000_000
    """With --run: env seed of the first evaluation episode."""
    max_steps: int = 1000
    """With --run: step limit per episode."""
    q_states: int = 32
    """With --run: states at which L_Q is estimated by one-step look-ahead."""
    action_norm: Literal["l2", "l1"] = "l2"
    """Action-space norm of the Wasserstein metric and of L_Q."""
    measure: bool = True
    """With --run: also measure the full-vs-masked degradation of the same agent."""
    sweep: bool = False
    """Evaluate the bound over failure severities (pi_x from 1.0 down to --sweep-min-pi-x)."""
    sweep_points: int = 6
    """Number of severities in the sweep."""
    sweep_min_pi_x: float = 0.5
    """Smallest pi_x of the sweep."""
    figure: str | None = None
    """With --sweep: write the sweep figure to this path (PNG and PDF)."""


def flag(name: str) -> str:
    """The command-line flag of a BoundArgs field: ``pi_x`` -> ``--pi-x``."""
    return "--" + name.replace("_", "-")


def per_sensor(name: str, values: list[float] | None, d: int, what: str = "sensors") -> np.ndarray | None:
    """``values`` of the field ``name`` as a length-``d`` array (one value is broadcast); None stays None."""
    if values is None:
        return None
    if len(values) not in (1, d):
        raise ValueError(f"{flag(name)} takes one value for all {what} or {d} values, got {len(values)}")
    return np.broadcast_to(np.asarray(values, dtype=np.float64), (d,)).copy()


def n_sensors(args: BoundArgs) -> int:
    """d for constants given on the command line: the common length of the per-sensor lists that hold
    more than one value; with none such, --obs-dim (default 11) broadcasts the single values."""
    lengths = {flag(n): len(v) for n in PER_SENSOR if (v := getattr(args, n)) is not None and len(v) > 1}
    if len(set(lengths.values())) > 1:
        given = ", ".join(f"{f} has {n} values" for f, n in lengths.items())
        raise ValueError(f"per-sensor lists must agree on the number of sensors: {given}; give each list "
                         "one value per sensor (the same count for all) or a single value for all sensors")
    if not lengths:
        return DEFAULT_OBS_DIM if args.obs_dim is None else args.obs_dim
    d = next(iter(lengths.values()))
    if args.obs_dim is not None and args.obs_dim != d:
        given = ", ".join(lengths)
        raise ValueError(f"--obs-dim {args.obs_dim} disagrees with {given} ({d} values): the lists set the "
                         f"number of sensors; leave --obs-dim out or make it {d}")
    return d

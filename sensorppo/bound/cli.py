"""``sensorppo bound``: evaluate Theorem 5.1 from given constants, from a trained run, or over severities.

Without ``--run`` every constant (B, h, L_pi, L_Q) is given on the command line; pi_x and tau come from
the failure model (a preset plus overrides) unless given. With ``--run RUN_DIR`` the constants are
estimated from the run's agent (:func:`sensorppo.bound.run_estimate.bound_from_run`) and any constant
given on the command line replaces its estimate. ``--sweep`` evaluates the bound over failure severities
with pi_x from 1.0 down to ``--sweep-min-pi-x``.
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import asdict, dataclass
from typing import Any, Literal

import numpy as np

from sensorppo.bound.estimate import TAU_NOTE, tau_for_mask_chain
from sensorppo.bound.run_estimate import bound_from_run
from sensorppo.bound.sweep import sweep_figure, sweep_severities
from sensorppo.bound.theorem import compute_bound
from sensorppo.failure import FailureParams, resolve_failure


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
    groups: int | None = None
    """Override the preset's number of sensor groups."""
    obs_dim: int = 11
    """Number of observed features d (Hopper: 11); used to broadcast single values and for the exact tau."""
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
    """Which mask-chain tau to use when --tau is not given: exact t_mix(1/8) or ln4/min(gap)."""
    json: bool = False
    """Print JSON instead of the readable summary."""
    run: str | None = None
    """Estimate the constants from the trained run in this directory (Markov policies only: MLP)."""
    which: Literal["final", "last"] = "final"
    """With --run: the final model or the last checkpoint."""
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


_FAILURE_OVERRIDES = ("p_fail", "p_recover", "p_group_fail", "p_group_recover", "groups")
__all__ = ["BoundArgs", "bound_from_run", "format_terms", "main", "main_bound", "run_bound", "sweep_figure",
           "sweep_severities"]


def _per_sensor(name: str, values: list[float] | None, d: int) -> np.ndarray | None:
    if values is None:
        return None
    if len(values) not in (1, d):
        raise ValueError(f"--{name} takes one value for all sensors or {d} values, got {len(values)}")
    return np.broadcast_to(np.asarray(values, dtype=np.float64), (d,)).copy()


def failure_params(args: BoundArgs) -> FailureParams | None:
    """The failure model the arguments describe, or None when --pi-x is given without failure settings."""
    overrides = {k: getattr(args, k) for k in _FAILURE_OVERRIDES if getattr(args, k) is not None}
    given = sorted(overrides) + (["failure"] if args.failure is not None else [])
    if args.pi_x is not None and not given:
        return None
    if args.pi_x is not None:
        raise ValueError(
            f"give either --pi-x or failure-model settings ({', '.join(given)}), not both: "
            "pi_x is a closed form of the failure model"
        )
    return resolve_failure(args.failure or "paper", **overrides)


def _tau(args: BoundArgs, params: FailureParams | None, obs_dim: int) -> tuple[float, dict[str, Any]]:
    info: dict[str, Any] = {"note": TAU_NOTE}
    if params is not None:
        info = tau_for_mask_chain(params, obs_dim)
    if args.tau is not None:
        info.update(tau=float(args.tau), tau_source="given")
    elif params is None:
        raise ValueError("--tau is required with --pi-x (there is no failure model to compute tau from)")
    else:
        info.update(tau=float(info[f"tau_{args.tau_source}"]), tau_source=args.tau_source)
    return info["tau"], info


def _check_args(args: BoundArgs) -> None:
    if args.obs_dim < 1:
        raise ValueError(f"obs_dim must be >= 1, got {args.obs_dim}")
    if args.sweep_points < 2:
        raise ValueError(f"sweep_points must be >= 2, got {args.sweep_points}")
    if not 0.0 < args.sweep_min_pi_x < 1.0:
        raise ValueError(f"sweep_min_pi_x must be in (0, 1), got {args.sweep_min_pi_x}")
    if args.run is not None:
        need = 2 if args.measure else 1  # a bootstrap interval needs two paired episodes
        for name, value, low in (("episodes", args.episodes, need), ("max_steps", args.max_steps, 1),
                                 ("q_states", args.q_states, 1), ("seed_index", args.seed_index, 0)):
            if value < low:
                raise ValueError(f"{name} must be >= {low}, got {value}")


def run_bound(args: BoundArgs) -> dict[str, Any]:
    """Evaluate the bound as the arguments ask and return every term (and the sweep rows with --sweep)."""
    _check_args(args)
    if args.run is not None:
        return bound_from_run(args.run, args)
    d = args.obs_dim
    missing = ["--" + n.replace("_", "-") for n in ("B", "h", "L_pi", "L_Q") if getattr(args, n) is None]
    if missing:
        raise ValueError(f"without --run, give the constants {', '.join(missing)}")
    params = failure_params(args)
    pi_x = _per_sensor("pi-x", args.pi_x, d)
    if pi_x is None:
        assert params is not None
        pi_x = np.full(d, params.pi_x)
    tau, tau_info = _tau(args, params, d)
    B, h = _per_sensor("B", args.B, d), _per_sensor("h", args.h, d)
    gamma = 0.99 if args.gamma is None else args.gamma
    terms = compute_bound(gamma, args.delta, pi_x, B, h, args.L_pi, args.L_Q, tau)
    result: dict[str, Any] = {
        "terms": terms.to_json(),
        "tau": tau_info,
        "inputs": {"pi_x": pi_x.tolist(), "B": B.tolist(), "h": h.tolist(), "L_pi": args.L_pi,
                   "L_Q": args.L_Q, "failure": None if params is None else asdict(params)},
    }
    if args.sweep:
        if params is None:
            raise ValueError("--sweep needs a failure model (a preset and overrides), not --pi-x")
        rows = sweep_severities(
            params, d, B=B, h=h, L_pi=args.L_pi, L_Q=args.L_Q, gamma=gamma, delta=args.delta,
            pi_x_values=np.linspace(1.0, args.sweep_min_pi_x, args.sweep_points), tau_source=args.tau_source,
        )
        result["sweep"] = rows
        if args.figure:
            result["figure"] = [str(p) for p in sweep_figure(rows, args.figure)]
    return result


def _num(x: Any) -> str:
    if isinstance(x, str):
        return x
    if x is None:
        return "-"
    x = float(x)
    if math.isinf(x):
        return "inf"
    return f"{x:.4g}"


def format_terms(result: dict[str, Any]) -> str:
    """A readable summary of :func:`run_bound`'s result (or of a bare ``BoundTerms.to_json()`` dict)."""
    t = result.get("terms", result)
    gamma = float(t["gamma"])
    side = "1/(1-gamma)" if t["capped"] else "sqrt + linear"
    lines = [
        f"Theorem 5.1 bound  (gamma = {_num(gamma)}, delta = {_num(t['delta'])}, d = {t['n_sensors']}, "
        f"tau = {_num(t['tau'])})",
        f"  C_max = L_Q L_pi sum_i B_i                        {_num(t['c_max'])}",
        f"  mean bound on mu_S = L_Q L_pi/(1-gamma) sum_i (1-pi_x,i) h_i   {_num(t['mean_bound'])}",
        f"  sqrt term   C_max sqrt(2 tau/(1-gamma^2) ln(2/delta))  {_num(t['sqrt_term'])}",
        f"  linear term (4/3) C_max tau ln(2/delta)                {_num(t['linear_term'])}",
        f"  sqrt + linear = {_num(t['bernstein_u'])}   vs   C_max/(1-gamma) = {_num(t['cap'])}",
        f"  deviation = C_max min{{sqrt + linear, 1/(1-gamma)}}  {_num(t['deviation'])}   (took {side})",
        f"  total: S <= mean bound + deviation w.p. >= 1-delta  {_num(t['total'])}",
    ]
    tau = result.get("tau")
    if tau:
        lines.append(
            f"  tau used: {_num(tau.get('tau'))} ({tau.get('tau_source', '-')}); mask chain: "
            f"spectral-gap bound ln4/min(gap) = {_num(tau.get('tau_spectral'))}, "
            f"exact t_mix(1/8) = {_num(tau.get('tau_exact'))}"
        )
        lines.append("  note: " + tau["note"])
    consts = result.get("constants")
    if consts:
        lines.append("Constants (estimated from the run unless given):")
        for key in ("L_pi", "L_Q", "value_scale"):
            c = consts.get(key)
            if c:
                lines.append(f"  {key}: {_num(c.get('value'))}  [{c.get('method', '')}]")
        lines.append(f"  sum B_i = {_num(sum(consts['B']))}, sum h_i = {_num(sum(consts['h']))} over "
                     f"{len(consts['B'])} policy inputs")
    m = result.get("measured")
    if m:
        dl, rg = m["discounted_loss"], m["return_gap"]
        lines.append(
            f"Measured over {m['n_episodes']} paired episodes ({int(100 * m['confidence'])}% bootstrap CI): "
            f"discounted loss {_num(dl['mean'])} [{_num(dl['ci_low'])}, {_num(dl['ci_high'])}], "
            f"return gap {_num(rg['mean'])} [{_num(rg['ci_low'])}, {_num(rg['ci_high'])}]"
        )
    rows = result.get("sweep")
    if rows:
        lines.append("Sweep:   pi_x   tau    mean_bound   deviation   total   measured_loss")
        for r in rows:
            meas = r.get("measured_loss")
            lines.append(f"        {r['pi_x']:.3f}  {_num(r['tau'])}  {_num(r['mean_bound'])}  "
                         f"{_num(r['deviation'])}  {_num(r['total'])}  {_num(meas)}")
    if result.get("figure"):
        lines.append("Figure: " + ", ".join(result["figure"]))
    return "\n".join(lines)


def main_bound(args: BoundArgs) -> int:
    """Evaluate and print (JSON with ``--json``); returns the exit status (2 with a message on bad input)."""
    try:
        result = run_bound(args)
    except (ValueError, FileNotFoundError) as err:  # bad input: a one-line message, not a traceback
        print(f"sensorppo bound: error: {err}", file=sys.stderr)
        return 2
    print(json.dumps(result, indent=2, default=str) if args.json else format_terms(result))
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m sensorppo.bound.cli``: parse ``BoundArgs`` with tyro and run :func:`main_bound`."""
    import tyro

    return main_bound(tyro.cli(BoundArgs, args=argv, prog="sensorppo bound"))


if __name__ == "__main__":
    raise SystemExit(main())

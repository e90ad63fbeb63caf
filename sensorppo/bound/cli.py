"""``sensorppo bound``: evaluate Theorem 5.1 from given constants, from a trained run, or over severities.

Without ``--run`` every constant (B, h, L_pi, L_Q) is given on the command line; pi_x and tau come from
the failure model (a preset plus overrides) unless given. The number of sensors d is the common length
of the per-sensor lists given with more than one value, else ``--obs-dim``. With ``--run RUN_DIR`` the
constants are estimated from the run's agent (:func:`sensorppo.bound.run_estimate.bound_from_run`) and
any constant given on the command line replaces its estimate. ``--sweep`` evaluates the bound over
failure severities with pi_x from 1.0 down to ``--sweep-min-pi-x``. Every value is labelled certified,
lower bound, approximation or given (:mod:`sensorppo.bound.labels`).
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import asdict, replace
from typing import Any

import numpy as np

from sensorppo.bound.args import FAILURE_OVERRIDES, BoundArgs, flag, n_sensors, per_sensor
from sensorppo.bound.estimate import TAU_NOTE, tau_for_mask_chain
from sensorppo.bound.labels import CERTIFIED, GIVEN, LEGEND, tau_label
from sensorppo.bound.run_estimate import bound_from_run
from sensorppo.bound.run_session import require_zeroing
from sensorppo.bound.sweep import sweep_figure, sweep_severities
from sensorppo.bound.theorem import compute_bound
from sensorppo.failure import FailureParams, FailureSettings, resolve_failure

__all__ = ["BoundArgs", "bound_from_run", "format_terms", "main", "main_bound", "run_bound", "sweep_figure",
           "sweep_severities"]


def failure_params(args: BoundArgs) -> FailureParams | None:
    """The failure model the arguments describe, or None when --pi-x is given without failure settings."""
    overrides = {k: getattr(args, k) for k in FAILURE_OVERRIDES if getattr(args, k) is not None}
    given = sorted(overrides) + (["failure"] if args.failure is not None else [])
    if args.pi_x is not None and not given:
        return None
    if args.pi_x is not None:
        raise ValueError(
            f"give either --pi-x or failure-model settings ({', '.join(given)}), not both: "
            "pi_x is a closed form of the failure model"
        )
    condition = args.failure or "paper"
    require_zeroing(FailureSettings(preset=condition), f"--failure {condition!r}")
    return resolve_failure(condition, **overrides)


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
    info["label"] = tau_label(info["tau_source"])
    return info["tau"], info


def _check_args(args: BoundArgs) -> None:
    if args.obs_dim is not None and args.obs_dim < 1:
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


def _bound_from_given(args: BoundArgs) -> dict[str, Any]:
    """The bound at constants given on the command line (pi_x and tau from the failure model unless given)."""
    missing = [flag(n) for n in ("B", "h", "L_pi", "L_Q") if getattr(args, n) is None]
    if missing:
        raise ValueError(f"without --run, give the constants {', '.join(missing)}")
    params = failure_params(args)
    if params is not None and params.dim is not None and args.obs_dim is None:
        args = replace(args, obs_dim=params.dim)  # a condition file knows its sensors
    d = n_sensors(args)
    pi_x = per_sensor("pi_x", args.pi_x, d)
    if pi_x is None:
        assert params is not None
        pi_x = params.availability(d) if params.heterogeneous else np.full(d, params.pi_x)
    tau, tau_info = _tau(args, params, d)
    B, h = per_sensor("B", args.B, d), per_sensor("h", args.h, d)
    gamma = 0.99 if args.gamma is None else args.gamma
    terms = compute_bound(gamma, args.delta, pi_x, B, h, args.L_pi, args.L_Q, tau)
    labels = {"pi_x": GIVEN if params is None else CERTIFIED, "B": GIVEN, "h": GIVEN, "L_pi": GIVEN,
              "L_Q": GIVEN, "tau": tau_info["label"]}
    result: dict[str, Any] = {
        "terms": terms.to_json(),
        "tau": tau_info,
        "labels": labels,
        "inputs": {"pi_x": pi_x.tolist(), "B": B.tolist(), "h": h.tolist(), "L_pi": args.L_pi,
                   "L_Q": args.L_Q, "failure": None if params is None else asdict(params)},
    }
    if args.sweep:
        if params is None:
            raise ValueError("--sweep needs a failure model (a preset and overrides), not --pi-x")
        rows = sweep_severities(
            params, d, B=B, h=h, L_pi=args.L_pi, L_Q=args.L_Q, gamma=gamma, delta=args.delta,
            pi_x_values=np.linspace(1.0, args.sweep_min_pi_x, args.sweep_points), tau_source=args.tau_source,
            labels={k: labels[k] for k in ("B", "h", "L_pi", "L_Q")},
        )
        result["sweep"] = rows
        if args.figure:
            result["figure"] = [str(p) for p in sweep_figure(rows, args.figure)]
    return result


def run_bound(args: BoundArgs) -> dict[str, Any]:
    """Evaluate the bound as the arguments ask and return every term (and the sweep rows with --sweep)."""
    _check_args(args)
    if args.run is not None:
        from sensorppo.envs.custom import allow_env_imports

        allow_env_imports(args.env_imports)  # the user's own; the run's record alone imports nothing
        return bound_from_run(args.run, args)
    return _bound_from_given(args)


def _num(x: Any) -> str:
    if isinstance(x, str):
        return x
    if x is None:
        return "-"
    x = float(x)
    if math.isinf(x):
        return "inf"
    return f"{x:.4g}"


_TAU_METHODS = {
    "exact": "exact t_mix(1/8) of the mask chain; the augmented chain's is at least this",
    "spectral": "the shortcut ln4/min(gap), not an upper bound on t_mix",
}


def _value(x: Any) -> Any:
    return x.get("value") if isinstance(x, dict) else x


def _constant_lines(result: dict[str, Any]) -> list[str]:
    """One line per constant: its value, its label and, for estimates, how it was obtained."""
    labels = result.get("labels")
    if not labels:
        return []
    values = result.get("constants") or result.get("inputs") or {}
    tau = result.get("tau", {})
    methods = {"B": values.get("B_method"), "h": values.get("h_method"), "pi_x": "closed form of the failure model",
               "tau": _TAU_METHODS.get(tau.get("tau_source", ""))}
    for key in ("L_pi", "L_Q", "value_scale"):
        if isinstance(values.get(key), dict):
            methods[key] = values[key].get("method")
    unit = "policy inputs" if "constants" in result else "sensors"
    lines = [f"Constants ({LEGEND}):"]
    for key, label in labels.items():
        v = values.get(key)
        if key == "tau":
            shown = f"{_num(tau.get('tau'))} ({tau.get('tau_source', '-')})"
        elif isinstance(v, list):
            how = "mean" if key == "pi_x" else "sum"
            shown = f"{how} {_num(np.mean(v) if key == 'pi_x' else sum(v))} over {len(v)} {unit}"
        else:
            shown = _num(_value(v))
        method = methods.get(key) if label != GIVEN else None
        lines.append(f"  {key:<11} {shown:<34} [{label}]" + (f"  {method}" if method else ""))
    if "B_certified" in values and labels.get("B") != CERTIFIED:
        lines.append(f"  (certified B_i, the observation clip: sum {_num(sum(values['B_certified']))}; "
                     "use it with --B-source clip)")
    return lines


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
            f"spectral-gap shortcut ln4/min(gap) = {_num(tau.get('tau_spectral'))}, "
            f"exact t_mix(1/8) = {_num(tau.get('tau_exact'))}"
        )
        lines.append("  note: " + tau["note"])
    lines += _constant_lines(result)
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
        print(f"sensorppo bound: error: {getattr(err, 'cli_message', err)}", file=sys.stderr)
        return 2
    print(json.dumps(result, indent=2, default=str) if args.json else format_terms(result))
    return 0


def main(argv: list[str] | None = None) -> int:
    """``sensorppo bound`` from Python: parse ``argv`` as ``BoundArgs`` and run :func:`main_bound`."""
    from sensorppo.cli_parse import UsageError, parse

    try:
        args = parse(BoundArgs, sys.argv[1:] if argv is None else list(argv), "sensorppo bound")
    except UsageError as err:
        print(f"sensorppo bound: error: {err}", file=sys.stderr)
        return 2
    return main_bound(args)


if __name__ == "__main__":  # ``python -m sensorppo.bound.cli``: the ``sensorppo bound`` command itself
    from sensorppo.cli import main as sensorppo_main  # run as a script, this module is the command floor

    raise SystemExit(sensorppo_main(["bound", *sys.argv[1:]]))

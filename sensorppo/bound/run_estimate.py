"""The bound for a trained run: estimate every constant from one seed's agent, then evaluate the theorem.

The theorem is about a Markov policy pi(. | o_t) on the current observation, so only runs whose policy is
one (the MLP encoder, or the cleanrl preset's MLP actor) are accepted (:func:`open_run`). For such a run,
with the training failure model unless the arguments replace it, :func:`estimate_constants`

1. rolls out the agent (mean action, frozen observation statistics) under failures from the evaluation
   seeds, recording the unmasked normalized features h(S_t), the masks and the simulator states;
2. takes B_i, h_i from those features; with the mask appended to the policy input, each mask bit is one
   more input with B = h = 1 (masking feature i also flips bit i from 1 to 0) and the feature's pi_x;
3. takes L_pi from autograd Jacobians of the mean at the full and masked inputs and on the segments
   between;
4. takes L_Q by finite differences of the one-step look-ahead r + gamma V(s') from restored MuJoCo
   states, with the critic's value converted to raw-reward units;
5. and tau from the mask chain.

:func:`bound_from_constants` replaces estimates by the values given in the arguments, labels each value
(:mod:`sensorppo.bound.labels`) and evaluates the theorem; :func:`bound_from_run` composes the two and
adds the measured full-vs-masked degradation of the same agent and, on request, the severity sweep.
"""

from __future__ import annotations

import contextlib
import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from sensorppo import rundir
from sensorppo.bound.args import BoundArgs, per_sensor
from sensorppo.bound.estimate import (
    PolicyLipschitz,
    QLipschitz,
    estimate_B_h,
    lipschitz_policy,
    lipschitz_q,
    mujoco_q_lookahead,
    tau_for_mask_chain,
)
from sensorppo.bound.labels import APPROXIMATION, CERTIFIED, LOWER_BOUND, labelled, tau_label
from sensorppo.bound.measure import PolicyRollout, Trajectory, measured_degradation
from sensorppo.bound.run_session import RunSession, open_run, stored_return_std
from sensorppo.bound.sweep import sweep_figure, sweep_severities
from sensorppo.bound.theorem import compute_bound
from sensorppo.failure import FailureParams
from sensorppo.util import atomic_write_text

_CRITIC_NOTE = (
    "; Q is the look-ahead on the learned critic, which estimates the value of the stochastic training "
    "policy, not Q of the evaluated deterministic (mean-action) policy: an approximation"
)


def fit_value_scale(values: list[np.ndarray], trajs: list[Trajectory], gamma: float) -> float:
    """Slope of the Monte-Carlo discounted return on the critic's value along ``trajs`` (least squares).

    The critic is trained on normalized rewards, so V_raw ~= slope * V. Steps of an episode cut by the
    step limit are used only while the rest of the episode covers the horizon where gamma^t >= 0.01.
    """
    horizon = math.ceil(math.log(0.01) / math.log(gamma))
    v_all, g_all = [], []
    for v, tr in zip(values, trajs, strict=True):
        g = np.zeros(len(tr.rewards))
        acc = 0.0
        for t in range(len(tr.rewards) - 1, -1, -1):
            acc = tr.rewards[t] + gamma * acc
            g[t] = acc
        keep = len(g) if tr.terminated else max(0, len(g) - horizon)
        v_all.append(v[:keep]), g_all.append(g[:keep])
    v_cat, g_cat = np.concatenate(v_all), np.concatenate(g_all)
    if len(v_cat) < 10 or np.ptp(v_cat) == 0.0:
        raise ValueError(
            f"cannot fit the value scale: {len(v_cat)} usable steps; give --L-Q, or more/longer --episodes"
        )
    return float(np.polyfit(v_cat, g_cat, 1)[0])


@dataclass(frozen=True)
class RunConstants:
    """The bound's constants estimated from one seed of a run, before any given value replaces them.

    The per-input arrays run over the policy inputs: the ``obs_dim`` features, then (with the mask
    appended) the ``obs_dim`` mask bits, each with B = h = 1 and its feature's pi_x.
    """

    gamma: float
    params: FailureParams
    """The failure model pi_x and tau come from."""
    obs_dim: int
    B: np.ndarray
    """Largest |h_i| over the visited states (a lower bound on the supremum); 1 for the mask bits."""
    B_certified: np.ndarray
    """obs_clip for the features (normalized features are clipped to it), 1 for the mask bits."""
    h: np.ndarray
    """Mean |h_i| over the visited states (an approximation of the stationary mean); 1 for the mask bits."""
    pi_x: np.ndarray
    """The failure model's availability (closed form)."""
    policy_lipschitz: PolicyLipschitz
    q_lipschitz: QLipschitz
    value_scale: float
    """Factor from the critic's normalized-reward units to raw reward."""
    value_scale_method: str
    tau_info: dict[str, Any]
    """:func:`sensorppo.bound.estimate.tau_for_mask_chain` of the failure model."""
    visited_states: int
    masked_rewards: dict[int, np.ndarray] = field(default_factory=dict)
    """Rewards of the masked evaluation episodes by env seed (the measured degradation reuses them)."""

    @property
    def n_inputs(self) -> int:
        """Length of the per-input arrays."""
        return len(self.B)


def _with_mask_bits(features: np.ndarray, bits: np.ndarray, append: bool) -> np.ndarray:
    return np.concatenate([features, bits]) if append else features


def _value_scale(session: RunSession, trajs: list[Trajectory]) -> tuple[float, str]:
    stored = stored_return_std(session.loaded, session.seed_index, session.which)
    if stored is not None:
        return stored, "reward normalizer std sqrt(var + 1e-8) from the checkpoint"
    scale = fit_value_scale([session.value_np(t.inputs) for t in trajs], trajs, session.gamma)
    return scale, "least-squares slope of Monte-Carlo discounted returns on the critic's value"


def _q_lipschitz(session: RunSession, rollout: PolicyRollout, trajs: list[Trajectory], x_full: np.ndarray,
                 x_masked: np.ndarray, scale: float, args: BoundArgs, rng: np.random.Generator) -> QLipschitz:
    """L_Q at ``args.q_states`` visited states, around the full- and the masked-input action at each."""
    ones = np.ones(session.obs_dim)

    def value_raw(obs: np.ndarray) -> float:
        # Q^pi of the theorem is the full-observation policy's: V on the full input of s'.
        return scale * float(session.value_np(rollout.inputs(session.normalize(obs), ones)[None])[0])

    look = mujoco_q_lookahead(session.look_env, value_raw, session.gamma)
    snaps = [s for t in trajs for s in t.snapshots]
    picks = rng.choice(len(snaps), size=min(len(snaps), args.q_states), replace=False)
    base = np.concatenate([session.policy_np(x_full[picks]), session.policy_np(x_masked[picks])])
    space = session.env.action_space
    lq = lipschitz_q(lambda i, a: look(snaps[i], a), np.concatenate([picks, picks]), base,
                     action_low=space.low, action_high=space.high, action_norm=args.action_norm, rng=rng)
    return replace(lq, method=lq.method + _CRITIC_NOTE)


def estimate_constants(session: RunSession, args: BoundArgs | None = None) -> RunConstants:
    """Estimate B, h, pi_x, L_pi, L_Q (and the value scale) and the mask chain's tau from an open run.

    Runs ``args.episodes`` masked evaluation episodes from env seeds ``args.eval_seed + i``; L_pi is
    evaluated on at most 2000 of their states (a fixed random subsample), L_Q on ``args.q_states``.
    """
    args = args if args is not None else BoundArgs()
    rng = np.random.default_rng(0)
    rollout = session.rollout(snapshots=True)
    seeds = [args.eval_seed + i for i in range(args.episodes)]
    trajs = [rollout.episode(s, masked=True, record_snapshots=True) for s in seeds]
    feats = np.concatenate([t.features for t in trajs])
    x_masked = np.concatenate([t.inputs for t in trajs])
    x_full = rollout.inputs(feats, np.ones_like(feats))

    d, append = session.obs_dim, session.append_mask
    B, h = estimate_B_h(feats)
    ones = np.ones(d)
    pi_x = session.params.availability(d) if session.params.heterogeneous else np.full(d, session.params.pi_x)

    sub = rng.choice(len(feats), size=min(len(feats), 2000), replace=False)  # keeps the Jacobians fast
    lp = lipschitz_policy(session.policy_t, x_masked[sub], pairs=(x_full[sub], x_masked[sub]),
                          action_norm=args.action_norm, rng=rng)
    scale, scale_method = _value_scale(session, trajs)
    lq = _q_lipschitz(session, rollout, trajs, x_full, x_masked, scale, args, rng)
    return RunConstants(
        gamma=session.gamma, params=session.params, obs_dim=d,
        B=_with_mask_bits(B, ones, append), B_certified=_with_mask_bits(np.full(d, session.cfg.obs_clip), ones,
                                                                         append),
        h=_with_mask_bits(h, ones, append), pi_x=_with_mask_bits(pi_x, pi_x, append),
        policy_lipschitz=lp, q_lipschitz=lq, value_scale=scale, value_scale_method=scale_method,
        tau_info=tau_for_mask_chain(session.params, d), visited_states=len(feats),
        masked_rewards={s: t.rewards for s, t in zip(seeds, trajs, strict=True)},
    )


class _Chosen(NamedTuple):
    """The values the theorem is evaluated at (estimates, or the given values replacing them)."""

    pi_x: np.ndarray
    B: np.ndarray
    h: np.ndarray
    L_pi: float
    L_Q: float
    tau: float
    tau_source: str
    labels: dict[str, str]


def _choose(constants: RunConstants, args: BoundArgs) -> _Chosen:
    if args.B_source not in ("visited", "clip"):
        raise ValueError(f"B_source must be 'visited' or 'clip', got {args.B_source!r}")
    n, what = constants.n_inputs, "policy inputs"
    B_est, B_label = ((constants.B_certified, CERTIFIED) if args.B_source == "clip"
                      else (constants.B, LOWER_BOUND))

    def pick(name: str, estimate: np.ndarray) -> np.ndarray:
        given = per_sensor(name, getattr(args, name), n, what)
        return estimate if given is None else given

    tau_source = "given" if args.tau is not None else args.tau_source
    tau = float(args.tau) if args.tau is not None else float(constants.tau_info[f"tau_{args.tau_source}"])
    labels = {
        "pi_x": labelled(CERTIFIED, args.pi_x is not None),
        "B": labelled(B_label, args.B is not None),
        "h": labelled(APPROXIMATION, args.h is not None),
        "L_pi": labelled(LOWER_BOUND, args.L_pi is not None),
        "L_Q": labelled(APPROXIMATION, args.L_Q is not None),
        "tau": tau_label(tau_source),
        "value_scale": APPROXIMATION,
    }
    return _Chosen(
        pi_x=pick("pi_x", constants.pi_x), B=pick("B", B_est), h=pick("h", constants.h),
        L_pi=args.L_pi if args.L_pi is not None else constants.policy_lipschitz.jacobian,
        L_Q=args.L_Q if args.L_Q is not None else constants.q_lipschitz.value,
        tau=tau, tau_source=tau_source, labels=labels,
    )


def bound_from_constants(constants: RunConstants, args: BoundArgs | None = None) -> dict[str, Any]:
    """Evaluate Theorem 5.1 at ``constants``, with the values given in ``args`` replacing their estimates.

    Given: ``B``, ``h``, ``pi_x`` (one value or one per policy input), ``L_pi``, ``L_Q``, ``tau``; also
    ``delta``, ``tau_source`` and ``B_source``. Returns the terms, tau, the label of every value
    (``"labels"``) and the constants with how each was estimated.
    """
    args = args if args is not None else BoundArgs()
    c = _choose(constants, args)
    terms = compute_bound(constants.gamma, args.delta, c.pi_x, c.B, c.h, c.L_pi, c.L_Q, c.tau)
    lp, lq, labels = constants.policy_lipschitz, constants.q_lipschitz, c.labels
    return {
        "terms": terms.to_json(),
        "tau": {**constants.tau_info, "tau": c.tau, "tau_source": c.tau_source, "label": labels["tau"]},
        "labels": labels,
        "constants": {
            "B": c.B.tolist(), "h": c.h.tolist(), "pi_x": c.pi_x.tolist(),
            "B_certified": constants.B_certified.tolist(),
            "B_method": f"features: largest |h_i| over {constants.visited_states} visited states, a lower bound "
                        "on the supremum (B_certified: the observation clip); mask bits: 1",
            "h_method": f"features: mean |h_i| over {constants.visited_states} visited states, an approximation "
                        "of the stationary mean; mask bits: 1",
            "L_pi": {"value": c.L_pi, "given": args.L_pi is not None, "label": labels["L_pi"],
                     "jacobian": lp.jacobian, "sampled_lower": lp.sampled, "sampled_label": LOWER_BOUND,
                     "method": lp.jacobian_method, "sampled_method": lp.sampled_method},
            "L_Q": {"value": c.L_Q, "given": args.L_Q is not None, "label": labels["L_Q"], "estimate": lq.value,
                    "per_scale": {str(s): v for s, v in lq.per_scale.items()},
                    "gradient_norm": lq.gradient_norm, "method": lq.method},
            "value_scale": {"value": constants.value_scale, "method": constants.value_scale_method,
                            "label": labels["value_scale"]},
            "visited_states": constants.visited_states,
        },
    }


def _measure(session: RunSession, constants: RunConstants) -> dict[str, Any]:
    """Full vs masked episodes from the estimation's starts (the masked ones already ran)."""
    rollout = session.rollout()

    def rollout_fn(s: int, masked: bool) -> np.ndarray:
        return constants.masked_rewards[s] if masked else rollout(s, False)

    return measured_degradation(rollout_fn, list(constants.masked_rewards), constants.gamma)


def _sweep(session: RunSession, constants: RunConstants, args: BoundArgs) -> dict[str, Any]:
    """The bound over severities at the chosen constants; writes the figure and the table (JSON)."""
    c = _choose(constants, args)
    factory: Callable[[FailureParams], Callable[[int, bool], np.ndarray]] | None = None
    if args.measure:
        def factory(p: FailureParams) -> Callable[[int, bool], np.ndarray]:
            return session.rollout(p)

    rows = sweep_severities(
        constants.params, constants.obs_dim, B=c.B, h=c.h, L_pi=c.L_pi, L_Q=c.L_Q, gamma=constants.gamma,
        delta=args.delta, pi_x_values=np.linspace(1.0, args.sweep_min_pi_x, args.sweep_points),
        tau_source=args.tau_source, rollout_factory=factory, env_seeds=list(constants.masked_rewards),
        n_features=constants.n_inputs, labels={k: c.labels[k] for k in ("B", "h", "L_pi", "L_Q")},
    )
    # With a run, the sweep lands in the run directory unless a path is given.
    figure = args.figure or str(Path(session.run_dir) / rundir.BOUND / "sweep")
    Path(figure).parent.mkdir(parents=True, exist_ok=True)
    table = Path(figure).with_suffix(".json")
    # Into the run directory only while holding its lock (one writer at a time).
    inside = args.figure is None
    with rundir.locked(session.run_dir, "bound --sweep") if inside else contextlib.nullcontext():
        atomic_write_text(table, json.dumps(rows, indent=2, default=str) + "\n")
        paths = [str(p) for p in sweep_figure(rows, figure)]
    return {"sweep": rows, "figure": paths, "table": str(table)}


def bound_from_run(run_dir: str | Path, args: BoundArgs | None = None, load: Callable[..., Any] | None = None
                   ) -> dict[str, Any]:
    """Estimate the constants from ``run_dir`` (seed ``args.seed_index``) and evaluate the bound.

    :func:`estimate_constants` then :func:`bound_from_constants` (constants given in ``args`` replace
    their estimates), plus the run's description, the measured degradation (``args.measure``) and the
    severity sweep (``args.sweep``). ``load`` defaults to ``sensorppo.checkpoint.load_run``.
    """
    args = args if args is not None else BoundArgs()
    with open_run(run_dir, args, load) as session:
        constants = estimate_constants(session, args)
        result = bound_from_constants(constants, args)
        result["run"] = session.describe()
        if args.measure:
            result["measured"] = _measure(session, constants)
        if args.sweep:
            result.update(_sweep(session, constants, args))
    return result

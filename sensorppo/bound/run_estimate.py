"""The bound for a trained run: estimate every constant from one seed's agent and evaluate the theorem.

The theorem is about a Markov policy pi(. | o_t) on the current observation, so only runs whose policy is
one (the MLP encoder, or the cleanrl preset's MLP actor) are accepted. For such a run, with the
training failure model unless the arguments replace it:

1. roll out the agent (mean action, frozen observation statistics) under failures from the evaluation
   seeds, recording the unmasked normalized features h(S_t), the masks and the simulator states;
2. B_i, h_i from those features; with the mask appended to the policy input, each mask bit is one more
   input with B = h = 1 (masking feature i also flips bit i from 1 to 0) and the feature's pi_x;
3. L_pi from autograd Jacobians of the mean at the full and masked inputs and on the segments between;
4. L_Q by finite differences of the one-step look-ahead r + gamma V(s') from restored MuJoCo states,
   with the critic's value converted to raw-reward units;
5. tau from the mask chain, and the measured full-vs-masked degradation of the same agent.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from sensorppo.bound.estimate import (
    estimate_B_h,
    lipschitz_policy,
    lipschitz_q,
    mujoco_q_lookahead,
    mujoco_snapshot,
    tau_for_mask_chain,
)
from sensorppo.bound.measure import PolicyRollout, Trajectory, measured_degradation
from sensorppo.bound.sweep import sweep_figure, sweep_severities
from sensorppo.bound.theorem import compute_bound
from sensorppo.failure import FailureParams, resolve_failure

if TYPE_CHECKING:
    from sensorppo.bound.cli import BoundArgs

_OVERRIDES = ("p_fail", "p_recover", "p_group_fail", "p_group_recover", "groups")


def _require_markov(cfg: Any, agent: Any, run_dir: str | Path) -> None:
    stateless = getattr(agent, "stateless", None)
    if stateless is None:
        stateless = cfg.encoder == "mlp"
    if not stateless:
        raise ValueError(
            f"the bound applies to a Markov policy pi(.|o_t) on the current observation (the MLP encoder); "
            f"run {run_dir} uses encoder {cfg.encoder!r}, whose action depends on the observation history, "
            "so the theorem's Lipschitz assumption does not apply to it. Its measured degradation is still "
            "available through sensorppo.bound.measure.measured_degradation (see docs/bound.md)."
        )


def _seed_fn(
    method: Callable[..., Any], agent: Any, k: int, n_seeds: int
) -> Callable[[torch.Tensor], torch.Tensor]:
    """Seed k's output of an ensemble method taking ``x [T, K, B, D]``, for inputs ``[N, D]``."""

    def f(x: torch.Tensor) -> torch.Tensor:
        n = x.shape[0]
        xx = x.to(torch.float32)[None, None].expand(1, n_seeds, n, x.shape[1]).contiguous()
        start = torch.ones(1, n_seeds, n, dtype=torch.bool)
        out, _ = method(xx, agent.initial_state(n), start)
        return out[0, k]

    return f


def _failure(args: BoundArgs, cfg: Any) -> FailureParams:
    """The run's training failure model, with the preset and overrides of ``args`` taking precedence.

    A run trained with full observations (``none``) is held against the paper's failures by default:
    under ``none`` nothing is ever masked and the bound is trivially 0.
    """
    trained = "paper" if cfg.failure == "none" else cfg.failure
    preset = args.failure if args.failure is not None else trained
    overrides = {}
    for name in _OVERRIDES:
        value = getattr(args, name)
        if value is None and args.failure is None:
            value = getattr(cfg, name, None)  # the run's own overrides belong to the run's own preset
        if value is not None:
            overrides[name] = value
    return resolve_failure(preset, **overrides)


def _obs_stats(obs_rms: Any) -> tuple[np.ndarray, np.ndarray]:
    """Mean and var [K, obs_dim] from a {"mean", "var"} dict, an object with .mean/.var, or a pair."""
    if isinstance(obs_rms, dict):
        mean, var = obs_rms["mean"], obs_rms["var"]
    elif hasattr(obs_rms, "mean") and hasattr(obs_rms, "var") and not isinstance(obs_rms, np.ndarray):
        mean, var = obs_rms.mean, obs_rms.var
    else:
        mean, var = obs_rms
    mean, var = np.asarray(mean, dtype=np.float64), np.asarray(var, dtype=np.float64)
    if mean.ndim != 2 or mean.shape != var.shape:
        raise ValueError(f"obs_rms mean/var must both be [K, obs_dim], got {mean.shape} and {var.shape}")
    return mean, var


def _stored_return_std(loaded: Any, k: int, which: str) -> float | None:
    """The reward normalizer's std sqrt(var + 1e-8) of seed k: from the loaded run when it carries the
    statistics, else from the checkpoint file's pipeline state; None when neither has them."""
    held = (getattr(loaded, n, None) for n in ("ret_rms", "return_rms"))
    rms = next((r for r in held if r is not None), None)
    run_dir = getattr(loaded, "run_dir", None)
    if rms is None and run_dir is not None:
        path = Path(run_dir) / ("model.pt" if which == "final" else "checkpoints/last.pt")
        if path.exists():
            from sensorppo.checkpoint import load_checkpoint

            rms = load_checkpoint(path).get("pipeline", {}).get("ret_rms")
    if rms is None:
        return None
    var = rms["var"] if isinstance(rms, dict) else getattr(rms, "var", rms)
    return float(np.sqrt(np.asarray(var, dtype=np.float64).reshape(-1)[k] + 1e-8))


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


def bound_from_run(run_dir: str | Path, args: BoundArgs | None = None, load: Callable[..., Any] | None = None
                   ) -> dict[str, Any]:
    """Estimate the constants from ``run_dir`` (seed ``args.seed_index``) and evaluate the bound.

    Constants given in ``args`` (B, h, L_pi, L_Q, tau, pi_x) replace their estimates. ``load`` defaults
    to ``sensorppo.checkpoint.load_run``.
    """
    from sensorppo.bound.cli import BoundArgs, _per_sensor

    args = args if args is not None else BoundArgs()
    torch.set_num_threads(1)  # small batches: more threads only contend (several times slower here)
    if load is None:
        try:
            from sensorppo.checkpoint import load_run as load
        except ModuleNotFoundError as err:
            if err.name != "sensorppo.checkpoint":
                raise
            raise RuntimeError(
                "--run needs sensorppo.checkpoint.load_run (the trained-run API), which this installation "
                "does not have yet; give the constants --B --h --L-pi --L-Q instead"
            ) from err
    from sensorppo.envs.pipeline import make_env

    loaded = load(run_dir, which=args.which)
    cfg, agent = loaded.config, loaded.agent
    _require_markov(cfg, agent, run_dir)
    mean, var = _obs_stats(loaded.obs_rms)
    n_seeds, obs_dim = mean.shape
    k = args.seed_index
    if not 0 <= k < n_seeds:
        raise ValueError(f"seed_index must be in 0..{n_seeds - 1} (the run has {n_seeds} seeds), got {k}")
    gamma = float(args.gamma if args.gamma is not None else cfg.gamma)
    params = _failure(args, cfg)
    append = bool(cfg.mask_appended)
    rng = np.random.default_rng(0)

    policy_t = _seed_fn(agent.policy_mean, agent, k, n_seeds)
    value_t = _seed_fn(agent.value, agent, k, n_seeds)

    def normalize(obs: np.ndarray) -> np.ndarray:
        # As the training pipeline: float32 normalized features, clipped to +-obs_clip.
        norm = ((obs - mean[k]) / np.sqrt(var[k] + 1e-8)).astype(np.float32)
        return np.clip(norm, -cfg.obs_clip, cfg.obs_clip).astype(np.float64)

    def policy_np(x: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return policy_t(torch.as_tensor(x, dtype=torch.float32)).double().numpy()

    def value_np(x: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return value_t(torch.as_tensor(x, dtype=torch.float32)).double().numpy().reshape(-1)

    env, look_env = make_env(cfg.env), make_env(cfg.env)
    try:
        rollout = PolicyRollout(env, policy_np, normalize, params, append, max_steps=args.max_steps,
                                failure_start=getattr(cfg, "failure_start", "stationary"),
                                snapshot=lambda: mujoco_snapshot(env))
        seeds = [args.eval_seed + i for i in range(args.episodes)]
        trajs = [rollout.episode(s, masked=True, record_snapshots=True) for s in seeds]
        feats = np.concatenate([t.features for t in trajs])
        x_masked = np.concatenate([t.inputs for t in trajs])
        x_full = rollout.inputs(feats, np.ones_like(feats))

        # 2. B and h over the policy inputs (mask bits: B = h = 1).
        B, h = estimate_B_h(feats)
        pi_x = np.full(obs_dim, params.pi_x)
        if append:
            B, h, pi_x = (np.concatenate([a, b]) for a, b in ((B, np.ones(obs_dim)), (h, np.ones(obs_dim)),
                                                               (pi_x, pi_x)))
        n_in = len(B)

        # 3. L_pi at full and masked inputs and between them (a subsample keeps this fast).
        sub = rng.choice(len(feats), size=min(len(feats), 2000), replace=False)
        lp = lipschitz_policy(policy_t, x_masked[sub], pairs=(x_full[sub], x_masked[sub]),
                              action_norm=args.action_norm, rng=rng)

        # 4. L_Q by one-step look-ahead with V in raw-reward units.
        stored = _stored_return_std(loaded, k, args.which)
        if stored is not None:
            scale, scale_method = stored, "reward normalizer std sqrt(var + 1e-8) from the checkpoint"
        else:
            scale = fit_value_scale([value_np(t.inputs) for t in trajs], trajs, gamma)
            scale_method = "least-squares slope of Monte-Carlo discounted returns on the critic's value"
        ones = np.ones(obs_dim)
        look = mujoco_q_lookahead(
            look_env, lambda o: scale * float(value_np(rollout.inputs(normalize(o), ones)[None])[0]), gamma)
        snaps = [s for t in trajs for s in t.snapshots]
        picks = rng.choice(len(snaps), size=min(len(snaps), args.q_states), replace=False)
        base = np.concatenate([policy_np(x_full[picks]), policy_np(x_masked[picks])])
        states = np.concatenate([picks, picks])
        lq = lipschitz_q(lambda i, a: look(snaps[i], a), states, base, action_low=env.action_space.low,
                         action_high=env.action_space.high, action_norm=args.action_norm, rng=rng)

        # 5. tau, overrides, the theorem.
        tau_info = tau_for_mask_chain(params, obs_dim)
        tau = float(args.tau) if args.tau is not None else float(tau_info[f"tau_{args.tau_source}"])
        tau_info.update(tau=tau, tau_source="given" if args.tau is not None else args.tau_source)
        B = _per_sensor("B", args.B, n_in) if args.B is not None else B
        h = _per_sensor("h", args.h, n_in) if args.h is not None else h
        if args.pi_x is not None:
            pi_x = _per_sensor("pi-x", args.pi_x, n_in)
        L_pi = args.L_pi if args.L_pi is not None else lp.jacobian
        L_Q = args.L_Q if args.L_Q is not None else lq.value
        terms = compute_bound(gamma, args.delta, pi_x, B, h, L_pi, L_Q, tau)

        result: dict[str, Any] = {
            "terms": terms.to_json(),
            "tau": tau_info,
            "constants": {
                "B": B.tolist(), "h": h.tolist(), "pi_x": pi_x.tolist(),
                "L_pi": {"value": L_pi, "given": args.L_pi is not None, "jacobian": lp.jacobian,
                         "sampled_lower": lp.sampled, "method": lp.jacobian_method,
                         "sampled_method": lp.sampled_method},
                "L_Q": {"value": L_Q, "given": args.L_Q is not None, "estimate": lq.value,
                        "per_scale": {str(s): v for s, v in lq.per_scale.items()},
                        "gradient_norm": lq.gradient_norm, "method": lq.method},
                "value_scale": {"value": scale, "method": scale_method},
                "visited_states": len(feats),
            },
            "run": {"run_dir": str(run_dir), "env": cfg.env, "encoder": cfg.encoder, "which": args.which,
                    "seed": cfg.seed + k, "gamma": gamma, "failure": params.describe(),
                    "policy_input": "features + mask bits" if append else "features"},
        }
        if args.measure:
            cached = {s: t.rewards for s, t in zip(seeds, trajs, strict=True)}  # masked episodes ran above

            def rollout_fn(s: int, masked: bool) -> np.ndarray:
                return cached[s] if masked else rollout(s, False)

            result["measured"] = measured_degradation(rollout_fn, seeds, gamma)
        if args.sweep:
            def factory(p: FailureParams) -> Callable[[int, bool], np.ndarray]:
                return PolicyRollout(env, policy_np, normalize, p, append, max_steps=args.max_steps,
                                     failure_start=rollout.failure_start)

            rows = sweep_severities(
                params, obs_dim, B=B, h=h, L_pi=L_pi, L_Q=L_Q, gamma=gamma, delta=args.delta,
                pi_x_values=np.linspace(1.0, args.sweep_min_pi_x, args.sweep_points),
                tau_source=args.tau_source, rollout_factory=factory if args.measure else None,
                env_seeds=seeds, n_features=n_in,
            )
            result["sweep"] = rows
            # With a run, the sweep lands in the run directory unless a path is given.
            figure = args.figure or str(Path(args.run) / "bound" / "sweep")
            Path(figure).parent.mkdir(parents=True, exist_ok=True)
            result["figure"] = [str(p) for p in sweep_figure(rows, figure)]
            table = Path(figure).with_suffix(".json")
            table.write_text(json.dumps(rows, indent=2, default=str) + "\n")
            result["table"] = str(table)
        return result
    finally:
        env.close()
        look_env.close()

"""Estimators of the bound's constants: B_i, h_i, L_pi, L_Q and tau.

All of them are empirical: maxima and means over visited states, Jacobians at sampled points, finite
differences of a one-step look-ahead Q. The maxima are lower bounds on the suprema the theorem asks for
(:mod:`sensorppo.bound.labels` names what each value is worth); docs/bound.md says what each one is.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import torch

from sensorppo.failure import FailureParams

ActionNorm = Literal["l2", "l1"]
_ACTION_NORMS = ("l2", "l1")


def _check_norm(action_norm: str) -> None:
    if action_norm not in _ACTION_NORMS:
        raise ValueError(f"action_norm must be one of {_ACTION_NORMS}, got {action_norm!r}")


def _as_2d(name: str, x: Any) -> np.ndarray:
    a = x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)
    a = a.astype(np.float64)
    if a.ndim != 2 or a.shape[0] == 0 or a.shape[1] == 0:
        raise ValueError(f"{name} must be a non-empty [N, d] array, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} holds non-finite values")
    return a


# ----- B_i and h_i ------------------------------------------------------------------------------------


def estimate_B_h(obs: Any) -> tuple[np.ndarray, np.ndarray]:
    """Per-feature ``B_i = max |o_i|`` and ``h_i = mean |o_i|`` over visited observations ``obs`` [N, d].

    Pass the *unmasked* normalized features of the states the deployed agent visits (the observation map
    h(S_t) of the theorem, before failures zero anything).
    """
    a = np.abs(_as_2d("obs", obs))
    return a.max(axis=0), a.mean(axis=0)


# ----- L_pi -------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PolicyLipschitz:
    """Two estimates of L_pi (observation metric L1, action metric ``action_norm``)."""

    jacobian: float
    """max over evaluated points of the L1 -> action-norm operator norm of the Jacobian of the mean: a lower
    bound on the true constant (the sup of that norm), since only sampled points are evaluated."""
    sampled: float
    """max over sampled pairs of ||mu(o) - mu(o')|| / ||o - o'||_1: a lower bound on the true constant."""
    action_norm: str
    jacobian_method: str
    sampled_method: str
    details: dict[str, Any] = field(default_factory=dict)


def _operator_norm(jac: torch.Tensor, action_norm: str) -> torch.Tensor:
    """Per-sample operator norm from (R^d, L1) to (R^A, action_norm): the largest column norm.

    The L1 unit ball's extreme points are +-e_j, so sup_{||v||_1 <= 1} ||J v|| = max_j ||J e_j||.
    ``jac``: [N, A, d] -> [N].
    """
    p = 2 if action_norm == "l2" else 1
    return torch.linalg.vector_norm(jac, ord=p, dim=1).amax(dim=1)


def batch_jacobian(mean_fn: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor) -> torch.Tensor:
    """Jacobians ``[N, A, d]`` of a row-wise function ``mean_fn: [N, d] -> [N, A]`` by A backward passes.

    Row n of the output must depend on row n of the input only (true for any Markov policy evaluated
    on a batch), so the gradient of ``sum_n mean[n, a]`` with respect to ``x[n]`` is row a of J(x[n]).
    """
    x = x.detach().clone().requires_grad_(True)
    with torch.enable_grad():
        out = mean_fn(x)
        if out.ndim != 2 or out.shape[0] != x.shape[0]:
            raise ValueError(f"mean_fn must map [N, d] to [N, A]; got {tuple(x.shape)} -> {tuple(out.shape)}")
        rows = []
        for a in range(out.shape[1]):
            (g,) = torch.autograd.grad(out[:, a].sum(), x, retain_graph=a + 1 < out.shape[1])
            rows.append(g)
    return torch.stack(rows, dim=1)


def _action_dist(da: torch.Tensor, action_norm: str) -> torch.Tensor:
    return torch.linalg.vector_norm(da, ord=2 if action_norm == "l2" else 1, dim=-1)


def lipschitz_policy(
    mean_fn: Callable[[torch.Tensor], torch.Tensor],
    obs: Any,
    pairs: tuple[Any, Any] | None = None,
    n_random_pairs: int = 256,
    n_masks: int = 256,
    drop_prob: float = 0.5,
    segment_points: int = 2,
    action_norm: ActionNorm = "l2",
    batch_size: int = 1024,
    rng: np.random.Generator | None = None,
) -> PolicyLipschitz:
    """Estimate L_pi of a Gaussian policy with state-independent std from its mean ``mean_fn``.

    For two Gaussians with the same covariance, W1 = ||mu(o) - mu(o')||: the translation coupling
    a' = a + (mu(o') - mu(o)) costs exactly that, and a linear 1-Lipschitz test function attains it
    (in the Euclidean case this is also W1 <= W2 = ||mu(o) - mu(o')||_2). The std terms cancel, so L_pi is
    the Lipschitz constant of the mean from (R^d, L1) to (R^A, ``action_norm``), and
    ``||mu(o) - mu(o')|| <= sup_{segment} ||J_mu||_{1->norm} ||o - o'||_1``.

    - ``jacobian``: the largest L1 -> action-norm operator norm (max column norm) of the autograd
      Jacobian over ``obs`` and, when ``pairs = (o, o')`` is given (e.g. full vs masked inputs), also at
      ``pairs`` and ``segment_points`` random points on each segment between them. The constant is the
      supremum of that norm, so this maximum over finitely many points is a lower bound on it.
    - ``sampled``: the largest ratio ||mu(o) - mu(o')|| / ||o - o'||_1 over ``pairs``, ``n_random_pairs``
      random pairs of ``obs`` rows and ``n_masks`` random maskings of ``obs`` rows (each feature zeroed
      with probability ``drop_prob``). Every ratio is a lower bound on the true constant.

    ``mean_fn`` maps [N, d] float32 tensors to [N, A] and must be row-wise (row n depends only on row n).
    """
    _check_norm(action_norm)
    if not 0.0 < drop_prob <= 1.0:
        raise ValueError(f"drop_prob must be in (0, 1], got {drop_prob}")
    rng = rng if rng is not None else np.random.default_rng(0)
    o = _as_2d("obs", obs)
    n, d = o.shape
    pa = pb = None
    if pairs is not None:
        pa, pb = _as_2d("pairs[0]", pairs[0]), _as_2d("pairs[1]", pairs[1])
        if pa.shape != pb.shape or pa.shape[1] != d:
            raise ValueError(f"pairs must be two [M, {d}] arrays, got {pa.shape} and {pb.shape}")

    # Points where the Jacobian is evaluated.
    points = [o]
    if pa is not None:
        points += [pa, pb]
        for _ in range(segment_points):
            t = rng.random((pa.shape[0], 1))
            points.append(pa + t * (pb - pa))
    pts = np.concatenate(points)
    jac_max = 0.0
    for i in range(0, len(pts), batch_size):
        x = torch.as_tensor(pts[i : i + batch_size], dtype=torch.float32)
        jac_max = max(jac_max, float(_operator_norm(batch_jacobian(mean_fn, x), action_norm).max()))

    # Sampled ratios.
    lhs, rhs = [], []
    if pa is not None:
        lhs.append(pa), rhs.append(pb)
    if n >= 2 and n_random_pairs > 0:
        i = rng.integers(n, size=n_random_pairs)
        j = (i + rng.integers(1, n, size=n_random_pairs)) % n  # j != i
        lhs.append(o[i]), rhs.append(o[j])
    if n_masks > 0:
        rows = o[rng.integers(n, size=n_masks)]
        keep = rng.random(rows.shape) >= drop_prob
        lhs.append(rows), rhs.append(rows * keep)
    ratio_max, n_ratios = 0.0, 0
    if lhs:
        a_all, b_all = np.concatenate(lhs), np.concatenate(rhs)
        dist_in = np.abs(a_all - b_all).sum(axis=1)
        ok = dist_in > 1e-9  # identical inputs carry no information
        a_all, b_all, dist_in = a_all[ok], b_all[ok], dist_in[ok]
        n_ratios = len(dist_in)
        with torch.no_grad():
            for i in range(0, n_ratios, batch_size):
                ma = mean_fn(torch.as_tensor(a_all[i : i + batch_size], dtype=torch.float32))
                mb = mean_fn(torch.as_tensor(b_all[i : i + batch_size], dtype=torch.float32))
                r = _action_dist(ma - mb, action_norm).double().numpy() / dist_in[i : i + batch_size]
                ratio_max = max(ratio_max, float(r.max()))

    norm_name = "Euclidean" if action_norm == "l2" else "L1"
    return PolicyLipschitz(
        jacobian=jac_max,
        sampled=ratio_max,
        action_norm=action_norm,
        jacobian_method=(
            f"max over {len(pts)} points ({n} visited inputs"
            + (f", {len(pa)} pairs, {segment_points} points on each pair's segment" if pa is not None else "")
            + f") of the L1->{norm_name} operator norm (max column norm) of the autograd Jacobian of the "
            "policy mean; W1 between equal-covariance Gaussians equals the mean distance; a lower bound "
            "(the constant is the supremum of that norm, only sampled points are evaluated)"
        ),
        sampled_method=(
            f"max of ||mu(o)-mu(o')||_{action_norm[1]}/||o-o'||_1 over {n_ratios} pairs "
            f"(given pairs, random pairs of visited inputs, random masks, drop {drop_prob}); a lower bound"
        ),
        details={"jacobian_points": len(pts), "sampled_pairs": n_ratios},
    )


# ----- L_Q --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class QLipschitz:
    """A finite-difference estimate of L_Q: a lower bound on sup |Q(s,a)-Q(s,a')| / ||a-a'|| of the ``q_fn``
    it was taken on (for a look-ahead built on a learned critic, an approximation of the theorem's L_Q)."""

    value: float
    """max ratio over all states, scales and directions."""
    per_scale: dict[float, float]
    """max ratio at each perturbation scale (a ratio that grows as the scale shrinks hints at noise)."""
    gradient_norm: float
    """max over states of the dual norm of the central-difference gradient at the smallest scale."""
    action_norm: str
    method: str


def lipschitz_q(
    q_fn: Callable[[int, np.ndarray], float],
    states: Any,
    actions: Any,
    scales: tuple[float, ...] = (0.01, 0.05, 0.2),
    n_directions: int = 4,
    action_low: Any = None,
    action_high: Any = None,
    action_norm: ActionNorm = "l2",
    rng: np.random.Generator | None = None,
) -> QLipschitz:
    """Estimate L_Q by finite differences of ``q_fn(state_index, action)`` around ``actions[k]``.

    ``states`` is a sequence of state indices passed to ``q_fn`` (e.g. indices of stored simulator
    snapshots) and ``actions`` [N, A] the base action at each. At every state and scale the ratio
    |Q(s, a) - Q(s, a')| / ||a - a'|| is taken for ``n_directions`` random unit directions, for the
    coordinate directions (central differences) and for the direction that maximizes the linearized
    change (the estimated gradient; its dual norm is reported as ``gradient_norm``). Actions are clipped
    to ``[action_low, action_high]`` when given and the distance is measured between the clipped actions.
    """
    _check_norm(action_norm)
    if not scales or any(s <= 0 for s in scales):
        raise ValueError(f"scales must be positive numbers, got {scales}")
    rng = rng if rng is not None else np.random.default_rng(0)
    idx = list(states)
    acts = _as_2d("actions", actions)
    if len(idx) != len(acts):
        raise ValueError(f"states and actions must have the same length, got {len(idx)} and {len(acts)}")
    a_dim = acts.shape[1]
    p = 2 if action_norm == "l2" else 1
    low = np.broadcast_to(np.asarray(-np.inf if action_low is None else action_low, np.float64), (a_dim,))
    high = np.broadcast_to(np.asarray(np.inf if action_high is None else action_high, np.float64), (a_dim,))

    def clip(a: np.ndarray) -> np.ndarray:
        return np.clip(a, low, high)

    def unit(v: np.ndarray) -> np.ndarray:
        return v / np.linalg.norm(v, ord=p)

    per_scale = {float(s): 0.0 for s in scales}
    grad_norm = 0.0
    n_evals = 0
    for k, s_idx in enumerate(idx):
        a0 = clip(acts[k])
        q0 = float(q_fn(s_idx, a0))
        for scale in sorted(scales):
            grad = np.zeros(a_dim)
            dirs = [unit(rng.standard_normal(a_dim)) for _ in range(n_directions)]
            for j in range(a_dim):  # central differences along each coordinate
                e = np.zeros(a_dim)
                e[j] = scale
                ap, am = clip(a0 + e), clip(a0 - e)
                qp, qm = float(q_fn(s_idx, ap)), float(q_fn(s_idx, am))
                n_evals += 2
                span = ap[j] - am[j]
                grad[j] = (qp - qm) / span if span > 0 else 0.0
                for a1, q1 in ((ap, qp), (am, qm)):
                    dist = float(np.linalg.norm(a1 - a0, ord=p))
                    if dist > 0:
                        per_scale[float(scale)] = max(per_scale[float(scale)], abs(q1 - q0) / dist)
            if scale == min(scales):
                grad_norm = max(grad_norm, float(np.linalg.norm(grad, ord=2 if p == 2 else np.inf)))
            if np.any(grad != 0):
                # Steepest direction for the norm: the gradient (l2), or its largest coordinate (l1).
                if p == 2:
                    dirs.append(unit(grad))
                else:
                    e = np.zeros(a_dim)
                    j = int(np.argmax(np.abs(grad)))
                    e[j] = np.sign(grad[j])
                    dirs.append(e)
            for u in dirs:
                for sign in (1.0, -1.0):
                    a1 = clip(a0 + sign * scale * u)
                    dist = np.linalg.norm(a1 - a0, ord=p)
                    if dist > 0:
                        n_evals += 1
                        ratio = abs(float(q_fn(s_idx, a1)) - q0) / float(dist)
                        per_scale[float(scale)] = max(per_scale[float(scale)], ratio)
    return QLipschitz(
        value=max(per_scale.values()),
        per_scale=per_scale,
        gradient_norm=grad_norm,
        action_norm=action_norm,
        method=(
            f"max finite-difference ratio |Q(s,a)-Q(s,a')|/||a-a'||_{p} over {len(idx)} states, scales "
            f"{sorted(per_scale)}, {n_directions} random + {a_dim} coordinate + gradient directions "
            f"({n_evals} Q evaluations); a lower bound on this Q's supremum"
        ),
    )


def mujoco_snapshot(env: Any) -> dict[str, np.ndarray | float]:
    """The simulator state of a MuJoCo gymnasium env: qpos, qvel, act, the solver warm start and the time.

    A snapshot taken on one instance can be restored in another instance of the same env id.
    """
    data = env.unwrapped.data
    return {"qpos": data.qpos.copy(), "qvel": data.qvel.copy(), "act": data.act.copy(),
            "qacc_warmstart": data.qacc_warmstart.copy(), "time": float(data.time)}


class MujocoLookahead:
    """One-step look-ahead Q(s, a) ~= r(s, a) + gamma * V(s') on a MuJoCo gymnasium env.

    Use an env instance dedicated to this (each call overwrites its simulator state). ``value_fn``
    takes the raw next observation and returns V in raw-reward units; V(s') = 0 when the step
    terminates. Actions are clipped to the action space, as the training pipeline does.
    """

    def __init__(self, env: Any, value_fn: Callable[[np.ndarray], float], gamma: float) -> None:
        if not 0.0 < gamma <= 1.0:
            raise ValueError(f"gamma must be in (0, 1], got {gamma}")
        base = env.unwrapped
        if not (hasattr(base, "data") and hasattr(base, "set_state")):
            raise TypeError(f"{type(base).__name__} is not a MuJoCo env (needs .data and .set_state)")
        self.env, self.base = env, base
        self.value_fn, self.gamma = value_fn, float(gamma)
        self.low, self.high = env.action_space.low, env.action_space.high

    def snapshot(self) -> dict[str, np.ndarray | float]:
        """The current state of this look-ahead env (see :func:`mujoco_snapshot`)."""
        return mujoco_snapshot(self.env)

    def restore(self, snap: dict[str, Any]) -> None:
        """Put the simulator back into ``snap`` (set_state, then the fields set_state leaves alone)."""
        self.base.set_state(snap["qpos"], snap["qvel"])
        data = self.base.data
        if data.act.size:
            data.act[:] = snap["act"]
        # The warm start feeds the constraint solver: restoring it makes repeated calls bit-identical.
        data.qacc_warmstart[:] = snap["qacc_warmstart"]
        data.time = snap["time"]

    def __call__(self, snap: dict[str, Any], action: np.ndarray) -> float:
        """r(s, a) + gamma * V(s') from the state ``snap`` (V(s') = 0 when the step terminates)."""
        self.restore(snap)
        a = np.clip(np.asarray(action, dtype=np.float64), self.low, self.high)
        obs, reward, terminated, _, _ = self.base.step(a)
        tail = 0.0 if terminated else self.gamma * float(self.value_fn(np.asarray(obs)))
        return float(reward) + tail


def mujoco_q_lookahead(env: Any, value_fn: Callable[[np.ndarray], float], gamma: float) -> MujocoLookahead:
    """A :class:`MujocoLookahead` for ``env``: save states with ``.snapshot()``, evaluate ``q(snap, a)``."""
    return MujocoLookahead(env, value_fn, gamma)


# ----- tau --------------------------------------------------------------------------------------------

TAU_NOTE = (
    "The theorem needs the mixing time of the augmented chain (S_t, M_t), which cannot be computed for "
    "a MuJoCo task. The mixing time of the mask chain (the sensor and group chains (z, y) that generate "
    "M_t) is used instead. That chain is a component of the Markov augmented chain (S_t, z_t, y_t), and a "
    "marginal is never farther from stationarity in total variation than the joint law, so the augmented "
    "chain mixes no faster than its mask component: this tau can only understate the augmented chain's "
    "tau, and the deviation term it gives is optimistic. tau_exact is the exact worst-start t_mix(1/8) of "
    "(z, y). tau_spectral = ln4/min(gap) is the paper's shortcut and not an upper bound: a two-state chain "
    "with gap g contracts by |1 - g| per step (rate_sensor, rate_group), which exceeds e^-g when g > 1, and "
    "the product of d + G chains mixes more slowly than any one of them."
)


def tau_for_mask_chain(params: FailureParams, obs_dim: int, eps: float = 1 / 8) -> dict[str, Any]:
    """Both mask-chain tau values: the spectral-gap shortcut ln4/min(gap_sensor, gap_group) and the exact
    worst-start t_mix(eps) of the chain (z, y) that generates the mask, with each layer's per-step
    contraction rate |1 - gap| (a two-state chain's distance from stationarity shrinks by that factor).

    The shortcut is not an upper bound on t_mix: for gap > 1 the rate |1 - gap| exceeds e^-gap (the paper's
    groups: gap 1.45, rate 0.45 > 0.235), and the product of d + G chains mixes more slowly than one.

    The theorem needs the mixing time of the augmented chain (S_t, M_t), which cannot be computed for
    MuJoCo. The augmented chain mixes no faster than its mask component (the mask's law is a marginal of
    the joint law, and TV of a marginal is at most TV of the joint), so these values are proxies that
    can only understate the tau the theorem asks for. See ``TAU_NOTE``.
    """
    exact = params.exact_mixing_time(obs_dim, eps)
    return {
        "tau_spectral": float(params.tau_bound),
        "tau_exact": float(exact) if math.isinf(exact) else int(exact),
        "eps": eps,
        "gap_sensor": params.gap_sensor,
        "gap_group": params.gap_group,
        "rate_sensor": abs(1.0 - params.gap_sensor),
        "rate_group": abs(1.0 - params.gap_group),
        "note": TAU_NOTE,
    }

"""Tests of the Theorem 5.1 bound: closed forms, Bernstein inversion, estimators, measurement, CLI."""

from __future__ import annotations

import json
import math
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest
import torch

from sensorppo.bound import (
    bernstein_tail,
    bernstein_u,
    bernstein_u_exact,
    compute_bound,
    estimate_B_h,
    lipschitz_policy,
    lipschitz_q,
    measured_degradation,
    mujoco_q_lookahead,
    tau_for_mask_chain,
)
from sensorppo.bound.cli import BoundArgs, format_terms, main, run_bound
from sensorppo.bound.estimate import mujoco_snapshot
from sensorppo.bound.run_estimate import bound_from_run, fit_value_scale
from sensorppo.bound.sweep import severity_for_pi_x, sweep_figure, sweep_severities
from sensorppo.config import TrainConfig
from sensorppo.failure import FailureParams, get_preset

# ----- closed forms -------------------------------------------------------------------------------------


def test_terms_hand_computed_capped():
    # L_Q L_pi = 1, sum B = 5 -> C_max = 5; mean = 1/0.1 * (0.5*1 + 0.2*0.5) = 6.
    # ln(2/0.1) = 2.9957323; sqrt(2*2/0.19*2.9957323) = 7.9415394; (4/3)*2*2.9957323 = 7.9886195.
    # sqrt + linear = 15.930 > 1/(1-0.9) = 10, so the min takes the cap: deviation = 5 * 10 = 50.
    t = compute_bound(0.9, 0.1, [0.5, 0.8], [2.0, 3.0], [1.0, 0.5], L_pi=0.5, L_Q=2.0, tau=2.0)
    assert t.c_max == pytest.approx(5.0)
    assert t.mean_bound == pytest.approx(6.0)
    assert t.sqrt_term == pytest.approx(5 * 7.9415394, rel=1e-7)
    assert t.linear_term == pytest.approx(5 * 7.9886195, rel=1e-7)
    assert t.capped is True
    assert t.deviation == pytest.approx(50.0)
    assert t.total == pytest.approx(56.0)
    assert t.n_sensors == 2


def test_terms_hand_computed_uncapped_and_broadcast():
    # d = 4, pi_x = 0.75, B = 2, h = 1, L = 0.1 * 3 = 0.3: C_max = 0.3 * 8 = 2.4,
    # mean = 0.3/0.01 * 4 * 0.25 = 30. ln 40 = 3.6888795; sqrt(2/0.0199 * 3.6888795) = 19.254653;
    # (4/3) * 3.6888795 = 4.9185060; 24.173 < 100, so no cap.
    t = compute_bound(0.99, 0.05, 0.75, 2.0, 1.0, L_pi=0.1, L_Q=3.0, tau=1.0, n_sensors=4)
    assert t.c_max == pytest.approx(2.4)
    assert t.mean_bound == pytest.approx(30.0)
    assert t.sqrt_term == pytest.approx(2.4 * 19.254653, rel=1e-7)
    assert t.linear_term == pytest.approx(2.4 * 4.9185060, rel=1e-7)
    assert not t.capped
    assert t.deviation == pytest.approx(t.sqrt_term + t.linear_term)
    assert t.total == pytest.approx(30.0 + 2.4 * (19.254653 + 4.9185060), rel=1e-7)
    # Per-sensor arrays give the same as broadcast scalars.
    t2 = compute_bound(0.99, 0.05, [0.75] * 4, [2.0] * 4, 1.0, L_pi=0.1, L_Q=3.0, tau=1.0)
    assert t2.total == pytest.approx(t.total)


def test_bound_monotone_in_pi_x_and_tau_and_capped():
    args = dict(gamma=0.99, delta=0.05, B=3.0, h=1.0, L_pi=0.2, L_Q=1.5, n_sensors=5)
    by_pi = [compute_bound(pi_x=p, tau=2.0, **args) for p in (0.3, 0.5, 0.7, 0.9, 1.0)]
    means = [t.mean_bound for t in by_pi]
    assert all(a > b for a, b in zip(means, means[1:], strict=False))
    assert means[-1] == 0.0
    totals = [compute_bound(pi_x=0.6, tau=tau, **args).total for tau in (0.0, 0.5, 1.0, 2.0, 4.0)]
    assert all(a < b for a, b in zip(totals, totals[1:], strict=False))
    huge = compute_bound(pi_x=0.6, tau=1e6, **args)
    never = compute_bound(pi_x=0.6, tau=math.inf, **args)
    for t in (huge, never):
        assert t.capped
        assert t.deviation == pytest.approx(t.c_max / (1 - 0.99))
    assert never.total == pytest.approx(huge.total)
    assert compute_bound(pi_x=0.6, tau=0.0, **args).deviation == 0.0


def test_json_keys_and_serializable():
    t = compute_bound(0.99, 0.05, 0.6, 2.0, 1.0, 0.1, 1.0, math.inf, n_sensors=3)
    d = t.to_json()
    for key in ("c_max", "mean_bound", "sqrt_term", "linear_term", "deviation", "total"):
        assert key in d
    back = json.loads(json.dumps(d))
    assert back["sqrt_term"] == "inf" and back["capped"] is True


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(gamma=1.0), "gamma"),
        (dict(delta=0.0), "delta"),
        (dict(pi_x=[0.5, 1.2]), "pi_x"),
        (dict(B=[-1.0, 2.0]), "B must"),
        (dict(B=[2.0, 2.0, 2.0]), "mismatched"),
        (dict(L_pi=-0.1), "L_pi"),
        (dict(tau=float("nan")), "tau"),
        (dict(h=[3.0, 0.5]), "must not exceed"),
    ],
)
def test_compute_bound_rejects_bad_input(kwargs, match):
    base = dict(gamma=0.9, delta=0.1, pi_x=[0.5, 0.8], B=[2.0, 2.0], h=[1.0, 0.5], L_pi=0.5, L_Q=2.0, tau=2.0)
    base.update(kwargs)
    with pytest.raises(ValueError, match=match):
        compute_bound(**base)


def test_scalars_need_n_sensors():
    with pytest.raises(ValueError, match="n_sensors"):
        compute_bound(0.9, 0.1, 0.5, 2.0, 1.0, 0.5, 2.0, 1.0)


def test_bernstein_inversion_grid():
    for c in (0.1, 1.0, 10.0):
        for gamma in (0.5, 0.9, 0.99):
            for tau in (0.5, 1.0, 5.0, 50.0):
                for delta in (1e-3, 0.05, 0.5):
                    u = bernstein_u(c, gamma, tau, delta)
                    u_exact = bernstein_u_exact(c, gamma, tau, delta)
                    assert bernstein_tail(u, c, gamma, tau) <= delta / 2 * (1 + 1e-9)
                    assert bernstein_tail(u_exact, c, gamma, tau) == pytest.approx(delta / 2, rel=1e-9)
                    assert u_exact <= u * (1 + 1e-12)
                    # Below the exact root the tail exceeds delta/2: the root is the smallest valid u.
                    assert bernstein_tail(0.99 * u_exact, c, gamma, tau) > delta / 2


# ----- estimators ---------------------------------------------------------------------------------------


def test_estimate_B_h():
    obs = np.array([[1.0, -2.0], [-3.0, 0.0], [0.5, 1.0]])
    B, h = estimate_B_h(obs)
    np.testing.assert_allclose(B, [3.0, 2.0])
    np.testing.assert_allclose(h, [1.5, 1.0])
    with pytest.raises(ValueError, match=r"\[N, d\]"):
        estimate_B_h(np.zeros(3))


@pytest.mark.parametrize("action_norm, p", [("l2", 2), ("l1", 1)])
def test_lipschitz_policy_linear(action_norm, p):
    g = torch.Generator().manual_seed(0)
    W = torch.randn(3, 6, generator=g)
    expected = float(torch.linalg.vector_norm(W, ord=p, dim=0).max())  # max column norm

    def mean_fn(x):
        return x @ W.T + 0.3

    rng = np.random.default_rng(1)
    obs = rng.normal(size=(50, 6))
    est = lipschitz_policy(mean_fn, obs, pairs=(obs, obs * (rng.random(obs.shape) > 0.5)),
                           action_norm=action_norm, rng=rng)
    assert est.jacobian == pytest.approx(expected, rel=1e-5)
    assert 0.0 < est.sampled <= expected * (1 + 1e-5)
    assert "Jacobian" in est.jacobian_method and "lower bound" in est.sampled_method


def test_lipschitz_policy_tanh_sampled_below_jacobian():
    # For a 1-D tanh the sup of |mu'| is at 0, where the sampled points concentrate.
    obs = np.linspace(-0.5, 0.5, 41)[:, None]
    est = lipschitz_policy(lambda x: torch.tanh(2.0 * x), obs, rng=np.random.default_rng(0))
    assert est.jacobian == pytest.approx(2.0, rel=1e-6)
    assert est.sampled < est.jacobian


def _linear_system_q(alpha, beta, gamma):
    # s' = s + beta . a (policy a = 0 keeps s fixed), r(s, a) = alpha * s + c . a with c = beta:
    # V(s) = alpha s / (1 - gamma), Q(s, a) = alpha s + beta.a + gamma alpha (s + beta.a)/(1 - gamma),
    # linear in a with gradient beta * (1 + gamma alpha / (1 - gamma)).
    def q(s, a):
        drift = float(np.dot(beta, a))
        return alpha * s + drift + gamma * alpha * (s + drift) / (1 - gamma)

    return q, np.asarray(beta) * (1 + gamma * alpha / (1 - gamma))


def test_lipschitz_q_linear_system_1d():
    q, grad = _linear_system_q(alpha=0.5, beta=[2.0], gamma=0.9)
    states = np.array([-1.0, 0.0, 3.0])
    est = lipschitz_q(lambda i, a: q(states[i], a), range(3), np.zeros((3, 1)), rng=np.random.default_rng(0))
    assert est.value == pytest.approx(abs(grad[0]), rel=1e-9)  # 2 * (1 + 4.5) = 11
    assert est.gradient_norm == pytest.approx(11.0, rel=1e-9)
    assert all(v == pytest.approx(11.0, rel=1e-9) for v in est.per_scale.values())


@pytest.mark.parametrize("action_norm, dual", [("l2", 2), ("l1", np.inf)])
def test_lipschitz_q_linear_system_2d_clipped(action_norm, dual):
    q, grad = _linear_system_q(alpha=-0.3, beta=[1.0, -2.5], gamma=0.95)
    states = np.array([0.5, -2.0])
    actions = np.array([[0.0, 0.0], [1.0, -1.0]])  # the second sits on the action-box corner
    est = lipschitz_q(lambda i, a: q(states[i], a), range(2), actions, action_low=-1.0, action_high=1.0,
                      action_norm=action_norm, rng=np.random.default_rng(0))
    expected = float(np.linalg.norm(grad, ord=dual))
    assert est.value <= expected * (1 + 1e-9)
    assert est.value == pytest.approx(expected, rel=1e-9)  # the gradient direction attains it


def test_tau_for_mask_chain_uses_failure_model():
    params = get_preset("paper")
    info = tau_for_mask_chain(params, 11)
    assert info["tau_spectral"] == pytest.approx(params.tau_bound)
    assert info["tau_exact"] == params.exact_mixing_time(11)
    assert "augmented chain" in info["note"] and "no faster" in info["note"]


# ----- MuJoCo look-ahead --------------------------------------------------------------------------------


def test_mujoco_lookahead_reproduces_the_trajectory():
    env, look_env = gym.make("Hopper-v4"), gym.make("Hopper-v4")
    env.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(5):
        env.step(rng.uniform(-1, 1, 3))
    snap = mujoco_snapshot(env)
    a = rng.uniform(-1, 1, 3)
    _, reward, terminated, _, _ = env.step(a)
    look = mujoco_q_lookahead(look_env, value_fn=lambda obs: 0.0, gamma=0.99)
    assert look(snap, a) == pytest.approx(float(reward), abs=1e-9)
    # Repeated calls are identical, the value enters as gamma * V(s'), out-of-box actions are clipped.
    look_v = mujoco_q_lookahead(look_env, value_fn=lambda obs: 10.0, gamma=0.5)
    first = look_v(snap, a)
    assert look_v(snap, a) == first
    assert first == pytest.approx(float(reward) + (0.0 if terminated else 5.0), abs=1e-9)
    assert look(snap, np.array([5.0, -5.0, 5.0])) == look(snap, np.array([1.0, -1.0, 1.0]))
    env.close(), look_env.close()


# ----- measured degradation -----------------------------------------------------------------------------


def test_measured_degradation_paired():
    gamma = 0.9

    def rollout(seed, masked):
        # Full: reward 1 for 10 steps. Masked: ends after 5 + seed % 3 steps with reward 0.5.
        return np.full(5 + seed % 3, 0.5) if masked else np.ones(10)

    seeds = list(range(6))
    m = measured_degradation(rollout, seeds, gamma, n_resamples=500)
    full = sum(gamma**t for t in range(10))
    losses = [full - 0.5 * sum(gamma**t for t in range(5 + s % 3)) for s in seeds]
    gaps = [10 - 0.5 * (5 + s % 3) for s in seeds]
    assert m["discounted_loss"]["mean"] == pytest.approx(np.mean(losses))
    assert m["return_gap"]["mean"] == pytest.approx(np.mean(gaps))
    for key in ("discounted_loss", "return_gap"):
        ci = m[key]
        assert ci["ci_low"] <= ci["mean"] <= ci["ci_high"] and ci["ci_low"] < ci["ci_high"]
    np.testing.assert_allclose(m["per_episode"]["discounted_loss"], losses)
    with pytest.raises(ValueError, match="at least 2"):
        measured_degradation(rollout, [0], gamma)


# ----- sweep and CLI ------------------------------------------------------------------------------------


def test_severity_sweep_and_figure(tmp_path):
    base = get_preset("paper")
    for target in (1.0, 0.8, 0.5):
        assert severity_for_pi_x(base, target).pi_x == pytest.approx(target, abs=1e-8)
    with pytest.raises(ValueError, match="out of reach"):
        severity_for_pi_x(FailureParams(0.01, 0.9, 0.01, 0.9), 1e-4)
    rows = sweep_severities(base, 11, B=3.0, h=1.0, L_pi=0.1, L_Q=1.0, gamma=0.99, delta=0.05,
                            pi_x_values=[1.0, 0.75, 0.5],
                            rollout_factory=lambda p: (lambda s, m: np.ones(3) * (1 - p.pi_x * m)),
                            env_seeds=[0, 1, 2])
    assert [r["pi_x"] for r in rows] == pytest.approx([1.0, 0.75, 0.5], abs=1e-8)
    means = [r["mean_bound"] for r in rows]
    assert means[0] == 0.0 and means[0] < means[1] < means[2]
    assert rows[1]["measured_loss"] == pytest.approx(0.75 * (1 + 0.99 + 0.99**2))
    paths = sweep_figure(rows, tmp_path / "sweep")
    assert {p.suffix for p in paths} == {".png", ".pdf"} and all(p.stat().st_size > 0 for p in paths)


def test_run_bound_default_preset_and_format():
    res = run_bound(BoundArgs(B=[3.0], h=[0.8], L_pi=0.5, L_Q=2.0))
    params = get_preset("paper")
    assert res["inputs"]["pi_x"] == pytest.approx([params.pi_x] * 11)
    assert res["tau"]["tau"] == params.exact_mixing_time(11)
    assert res["terms"]["c_max"] == pytest.approx(2.0 * 0.5 * 3.0 * 11)
    text = format_terms(res)
    for piece in ("C_max", "mean bound", "sqrt term", "linear term", "took", "total", "spectral-gap",
                  "exact"):
        assert piece in text
    spectral = run_bound(BoundArgs(B=[3.0], h=[0.8], L_pi=0.5, L_Q=2.0, tau_source="spectral"))
    assert spectral["tau"]["tau"] == pytest.approx(params.tau_bound)


def test_run_bound_errors():
    with pytest.raises(ValueError, match="--L-Q"):
        run_bound(BoundArgs(B=[3.0], h=[0.8], L_pi=0.5))
    with pytest.raises(ValueError, match="--tau is required"):
        run_bound(BoundArgs(B=[3.0], h=[0.8], L_pi=0.5, L_Q=2.0, pi_x=[0.6]))
    with pytest.raises(ValueError, match="not both"):
        run_bound(BoundArgs(B=[3.0], h=[0.8], L_pi=0.5, L_Q=2.0, pi_x=[0.6], p_fail=0.1, tau=2.0))
    with pytest.raises(ValueError, match="--B has 2 values, --h has 3 values"):
        run_bound(BoundArgs(B=[3.0, 2.0], h=[0.8, 0.8, 0.8], L_pi=0.5, L_Q=2.0))
    with pytest.raises(ValueError, match="episodes must be >= 2"):
        run_bound(BoundArgs(run="some-run", episodes=1))
    ok = run_bound(BoundArgs(B=[3.0], h=[0.8], L_pi=0.5, L_Q=2.0, pi_x=[0.6], tau=2.0, obs_dim=4))
    assert ok["terms"]["n_sensors"] == 4 and ok["tau"]["tau_source"] == "given"


def test_main_parses_and_prints_json(capsys):
    assert main(["--B", "3", "--h", "0.8", "--L-pi", "0.5", "--L-Q", "2", "--obs-dim", "3", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["terms"]["c_max"] == pytest.approx(9.0)
    assert main(["--B", "3", "--L-pi", "0.5", "--L-Q", "2"]) == 2
    assert "give the constants --h" in capsys.readouterr().err


# ----- bound from a run (synthetic agent behind the run API) ---------------------------------------------


class _LinearAgent:
    """A K-seed agent with linear policy mean W_k x and linear value v_k . x (the ensemble API)."""

    stateless = True

    def __init__(self, k, d_in, a_dim, seed=0):
        g = torch.Generator().manual_seed(seed)
        self.W = 0.1 * torch.randn(k, a_dim, d_in, generator=g)
        self.v = torch.randn(k, d_in, generator=g)

    def initial_state(self, batch):
        return {}

    def policy_mean(self, x, state, episode_start):
        return torch.einsum("kad,tkbd->tkba", self.W, x), state

    def value(self, x, state, episode_start):
        return torch.einsum("kd,tkbd->tkb", self.v, x), state


def _fake_run(encoder="mlp"):
    cfg = TrainConfig(env="Hopper-v4", encoder=encoder, failure="paper", num_seeds=2)
    agent = _LinearAgent(2, 22, 3)
    loaded = SimpleNamespace(config=cfg, agent=agent,
                             obs_rms={"mean": np.zeros((2, 11)), "var": np.ones((2, 11))},
                             return_rms={"var": np.full(2, 4.0)})
    return loaded, agent


def test_bound_from_run_with_synthetic_agent():
    loaded, agent = _fake_run()
    args = BoundArgs(seed_index=1, episodes=2, max_steps=25, q_states=2)
    res = bound_from_run("fake-run", args, load=lambda run_dir, which: loaded)
    consts = res["constants"]
    assert len(consts["B"]) == 22 and consts["B"][11:] == [1.0] * 11  # mask bits
    expected_lpi = float(torch.linalg.vector_norm(agent.W[1], dim=0).max())
    assert consts["L_pi"]["value"] == pytest.approx(expected_lpi, rel=1e-5)
    assert consts["L_pi"]["sampled_lower"] <= expected_lpi * (1 + 1e-5)
    assert consts["value_scale"]["value"] == pytest.approx(2.0, rel=1e-6)
    assert consts["L_Q"]["value"] > 0
    assert res["terms"]["n_sensors"] == 22 and res["terms"]["total"] >= res["terms"]["mean_bound"] > 0
    assert res["measured"]["n_episodes"] == 2
    assert "Measured" in format_terms(res)


def test_bound_from_run_rejects_history_policies():
    loaded, _ = _fake_run(encoder="gru")
    loaded.agent.stateless = False
    with pytest.raises(ValueError, match="Markov policy"):
        bound_from_run("fake-run", BoundArgs(), load=lambda run_dir, which: loaded)


def test_fit_value_scale_recovers_slope():
    gamma = 0.9
    rewards = np.random.default_rng(0).normal(size=40)
    g = np.array([sum(gamma**j * r for j, r in enumerate(rewards[t:])) for t in range(40)])
    traj = SimpleNamespace(rewards=rewards, terminated=True)
    assert fit_value_scale([g / 3.0], [traj], gamma) == pytest.approx(3.0, rel=1e-9)


def test_bound_from_a_trained_run(tmp_path):
    # The real path end to end: a one-iteration run, loaded back through sensorppo.checkpoint.load_run.
    from sensorppo.train import train

    cfg = TrainConfig(env="Hopper-v4", encoder="mlp", num_seeds=1, total_steps=64, num_steps=64,
                      num_minibatches=2, update_epochs=1, run_dir=str(tmp_path / "run"), progress=False,
                      tensorboard=False)
    run_dir = train(cfg)
    res = run_bound(BoundArgs(run=str(run_dir), episodes=2, max_steps=20, q_states=2))
    assert res["run"]["encoder"] == "mlp" and res["terms"]["n_sensors"] == 22
    assert "checkpoint" in res["constants"]["value_scale"]["method"]
    assert res["constants"]["L_pi"]["sampled_lower"] <= res["constants"]["L_pi"]["jacobian"] * (1 + 1e-4)
    assert math.isfinite(res["terms"]["total"]) and res["measured"]["n_episodes"] == 2


def test_real_recurrent_agent_is_rejected():
    from sensorppo.agent import Agent

    cfg = TrainConfig(env="Hopper-v4", encoder="gru")
    loaded = SimpleNamespace(config=cfg, agent=Agent([1], 22, 3, encoder="gru"),
                             obs_rms={"mean": np.zeros((1, 11)), "var": np.ones((1, 11))})
    with pytest.raises(ValueError, match="history"):
        bound_from_run("gru-run", BoundArgs(), load=lambda run_dir, which: loaded)


# ----- per-sensor lengths, labels, contraction rates, module structure ------------------------------------


def test_run_bound_takes_d_from_the_per_sensor_lists():
    res = run_bound(BoundArgs(pi_x=[0.6, 0.7, 0.8], B=[1.0, 2.0, 3.0], h=[0.5, 1.0, 1.5], L_pi=1.0, L_Q=1.0,
                              tau=2.0))
    # mean bound = 1/(1-0.99) * (0.4*0.5 + 0.3*1 + 0.2*1.5) = 80; C_max = 6.
    assert res["terms"]["n_sensors"] == 3
    assert res["terms"]["mean_bound"] == pytest.approx(80.0)
    assert res["terms"]["c_max"] == pytest.approx(6.0)
    # With the failure model: d = 4 from --B, single values broadcast to it, tau of a 4-feature chain.
    res = run_bound(BoundArgs(B=[3.0, 3.0, 2.0, 2.0], h=[0.8], L_pi=0.5, L_Q=2.0))
    params = get_preset("paper")
    assert res["inputs"]["pi_x"] == pytest.approx([params.pi_x] * 4)
    assert res["inputs"]["h"] == [0.8] * 4
    assert res["tau"]["tau"] == params.exact_mixing_time(4)
    assert main(["--pi-x", "0.6", "0.7", "0.8", "--B", "1", "2", "3", "--h", "0.5", "1", "1.5", "--L-pi", "1",
                 "--L-Q", "1", "--tau", "2", "--json"]) == 0


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(B=[1.0, 2.0], h=[0.5, 0.5, 0.5]), r"--B has 2 values.*--h has 3 values"),
        (dict(B=[1.0, 2.0, 3.0], h=[0.5], obs_dim=5), r"--obs-dim 5.*3 values"),
        (dict(B=[], h=[0.5]), "--B takes one value"),
    ],
)
def test_run_bound_rejects_disagreeing_lengths(kwargs, match):
    with pytest.raises(ValueError, match=match):
        run_bound(BoundArgs(L_pi=1.0, L_Q=1.0, **kwargs))


def test_labels_in_json_from_given_constants(capsys):
    assert main(["--B", "3", "--h", "0.8", "--L-pi", "0.5", "--L-Q", "2", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["labels"] == {"pi_x": "certified", "B": "given", "h": "given", "L_pi": "given", "L_Q": "given",
                             "tau": "lower bound"}
    assert out["tau"]["label"] == "lower bound"
    spectral = run_bound(BoundArgs(B=[3.0], h=[0.8], L_pi=0.5, L_Q=2.0, tau_source="spectral", sweep=True,
                                   sweep_points=2))
    assert spectral["labels"]["tau"] == "approximation"
    assert all(r["labels"]["tau"] == "approximation" and r["labels"]["pi_x"] == "certified"
               and r["labels"]["B"] == "given" for r in spectral["sweep"])
    given = run_bound(BoundArgs(B=[3.0], h=[0.8], L_pi=0.5, L_Q=2.0, pi_x=[0.6], tau=2.0))
    assert given["labels"]["pi_x"] == "given" and given["labels"]["tau"] == "given"
    text = format_terms(spectral)
    assert "certified" in text and "approximation" in text and "given" in text


def test_labels_in_json_from_a_run(tmp_path):
    loaded, _ = _fake_run()
    args = BoundArgs(episodes=2, max_steps=25, q_states=2, measure=False, sweep=True, sweep_points=2,
                     figure=str(tmp_path / "sweep"))
    res = json.loads(json.dumps(bound_from_run("fake-run", args, load=lambda run_dir, which: loaded), default=str))
    assert res["labels"] == {"pi_x": "certified", "B": "lower bound", "h": "approximation", "L_pi": "lower bound",
                             "L_Q": "approximation", "tau": "lower bound", "value_scale": "approximation"}
    consts = res["constants"]
    assert consts["L_pi"]["label"] == "lower bound" and consts["L_pi"]["sampled_label"] == "lower bound"
    assert "lower bound" in consts["L_pi"]["method"]
    assert consts["L_Q"]["label"] == "approximation"
    assert "stochastic training policy" in consts["L_Q"]["method"]
    # The certified B_i: the observation clip for the features, 1 for the mask bits.
    assert consts["B_certified"] == [10.0] * 11 + [1.0] * 11
    table = json.loads((tmp_path / "sweep.json").read_text())
    assert all(r["labels"]["L_pi"] == "lower bound" and r["labels"]["tau"] == "lower bound" for r in table)
    text = format_terms(res)
    assert "lower bound" in text and "approximation" in text and "certified" in text
    clip = bound_from_run("fake-run", BoundArgs(episodes=2, max_steps=25, q_states=2, measure=False,
                                                B_source="clip"), load=lambda run_dir, which: loaded)
    assert clip["labels"]["B"] == "certified" and clip["constants"]["B"] == consts["B_certified"]
    given = bound_from_run("fake-run", BoundArgs(episodes=2, max_steps=25, q_states=2, measure=False, L_Q=1.0),
                           load=lambda run_dir, which: loaded)
    assert given["labels"]["L_Q"] == "given" and given["constants"]["L_Q"]["label"] == "given"


def test_tau_for_mask_chain_reports_contraction_rates():
    # A two-state chain with gap g contracts by |1 - g| per step. For the paper's groups (g = 1.45) that is
    # 0.45 > e^{-1.45} = 0.235: the group chain mixes more slowly than the sensor chain (|1 - 0.91| = 0.09).
    params = get_preset("paper")
    info = tau_for_mask_chain(params, 11)
    assert info["rate_sensor"] == pytest.approx(0.09)
    assert info["rate_group"] == pytest.approx(0.45)
    assert info["rate_group"] > math.exp(-params.gap_group)
    assert "not an upper bound" in info["note"]
    # The group chain alone (sensors that never fail): its exact t_mix(1/4) exceeds ln4 / gap_group.
    groups_only = FailureParams(0.0, 0.9, 0.55, 0.9, groups=1)
    assert groups_only.exact_mixing_time(1, 0.25) == 2 > math.log(4) / params.gap_group


def _bound_imports(module_path):
    """The sensorppo.bound modules that ``module_path`` imports anywhere (also inside functions)."""
    import ast

    found = set()
    for node in ast.walk(ast.parse(module_path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("sensorppo.bound."):
            found.add(node.module)
        elif isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name.startswith("sensorppo.bound."))
    return found


def test_bound_modules_have_no_import_cycle():
    from pathlib import Path

    import sensorppo.bound

    pkg = Path(sensorppo.bound.__file__).parent
    graph = {f"sensorppo.bound.{p.stem}": _bound_imports(p) for p in pkg.glob("*.py") if p.stem != "__init__"}

    def reaches(start, target, seen=()):
        return any(m == target or (m not in seen and reaches(m, target, (*seen, m))) for m in graph.get(start, ()))

    cycles = [m for m in graph if reaches(m, m)]
    assert not cycles, f"import cycles through {cycles}: {graph}"


def test_bound_from_run_is_estimate_then_evaluate():
    from sensorppo.bound.run_estimate import bound_from_constants, estimate_constants
    from sensorppo.bound.run_session import open_run

    loaded, _ = _fake_run()
    args = BoundArgs(seed_index=1, episodes=2, max_steps=25, q_states=2, measure=False)
    whole = bound_from_run("fake-run", args, load=lambda run_dir, which: loaded)
    with open_run("fake-run", args, load=lambda run_dir, which: loaded) as run:
        constants = estimate_constants(run, args)
    parts = bound_from_constants(constants, args)
    assert parts["terms"] == whole["terms"] and parts["labels"] == whole["labels"]
    assert parts["constants"] == whole["constants"]
    # Evaluating again needs no run: a smaller delta widens only the deviation.
    tighter = bound_from_constants(constants, BoundArgs(delta=0.01))
    assert tighter["terms"]["mean_bound"] == pytest.approx(whole["terms"]["mean_bound"])
    assert tighter["terms"]["deviation"] > whole["terms"]["deviation"]


def test_run_normalization_is_the_pipelines():
    from sensorppo.bound.run_session import frozen_normalizer
    from sensorppo.envs.pipeline import EnvPipeline

    rng = np.random.default_rng(0)
    mean, var = rng.normal(size=(1, 11)), rng.uniform(0.01, 2.0, size=(1, 11))
    pipe = EnvPipeline("Hopper-v4", [7], get_preset("none"), append_mask=False, obs_clip=1.5)
    pipe.obs_rms.load_state_dict({"mean": mean, "var": var, "count": np.ones(1)})
    pipe.frozen = True
    processed = pipe.reset()[0]
    raw, _ = gym.make("Hopper-v4").reset(seed=7)
    normalize = frozen_normalizer(mean[0], var[0], obs_clip=1.5)
    np.testing.assert_array_equal(normalize(raw), processed)
    np.testing.assert_array_equal(normalize(np.stack([raw, raw]))[1], processed)
    pipe.close()

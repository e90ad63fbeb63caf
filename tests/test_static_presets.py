"""Static and memoryless baselines: velocity-only / position-only on the MuJoCo v4 tasks, iid-dropout and
flicker, and the outage-length law they are checked against."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest

from sensorppo.cli import main
from sensorppo.config import TrainConfig
from sensorppo.envs.pipeline import EnvPipeline
from sensorppo.failure import FailureSettings, SensorFailure, get_preset
from sensorppo.failure.layouts import LAYOUTS, static_hidden
from sensorppo.failure.outages import geometric_pmf, outage_length_pmf, outage_lengths
from sensorppo.failure.plot import simulate_masks
from sensorppo.failure.presets import BASELINES, preset_names
from sensorppo.seeds import failure_rng

# The tables of docs/failure-model.md: (positions, velocities) of each task's default observation.
DOCUMENTED = {
    "Hopper-v4": (range(0, 5), range(5, 11)),
    "Walker2d-v4": (range(0, 8), range(8, 17)),
    "HalfCheetah-v4": (range(0, 8), range(8, 17)),
    "Ant-v4": (range(0, 13), range(13, 27)),
}
EXCLUDED = {"Hopper-v4": 1, "Walker2d-v4": 1, "HalfCheetah-v4": 1, "Ant-v4": 2}  # x (Ant: x, y) left out


def _make(env_id: str, **kw) -> gym.Env:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return gym.make(env_id, **kw)


@pytest.mark.parametrize("env_id", list(DOCUMENTED))
def test_layout_is_qpos_then_qvel(env_id):
    """The documented split matches the env's own qpos/qvel sizes and its observations."""
    env = _make(env_id)
    model, data = env.unwrapped.model, env.unwrapped.data
    lay = LAYOUTS[env_id]
    assert (lay.n_pos, lay.n_vel) == (model.nq - EXCLUDED[env_id], model.nv)
    assert env.observation_space.shape == (lay.dim,)
    pos, vel = DOCUMENTED[env_id]
    assert static_hidden("velocity-only", env_id) == tuple(pos)
    assert static_hidden("position-only", env_id) == tuple(vel)
    env.reset(seed=0)
    for _ in range(20):
        obs, *_ = env.step(env.action_space.sample())
    np.testing.assert_array_equal(obs[: lay.n_pos], data.qpos[EXCLUDED[env_id]:])
    clipped = env_id in ("Hopper-v4", "Walker2d-v4")  # these two clip qvel to +-10
    qvel = np.clip(data.qvel, -10, 10) if clipped else data.qvel
    np.testing.assert_array_equal(obs[lay.n_pos:], qvel)
    env.close()


def test_ant_contact_forces_are_hidden_by_both_presets():
    assert static_hidden("velocity-only", "Ant-v4", 111) == (*range(13), *range(27, 111))
    assert static_hidden("position-only", "Ant-v4", 111) == tuple(range(13, 111))
    env = SensorFailure(_make("Ant-v4", use_contact_forces=True), preset="position-only")
    obs, _ = env.reset(seed=0)
    np.testing.assert_array_equal(obs[111:], [1.0] * 13 + [0.0] * 98)
    with pytest.raises(ValueError, match="has 27 or 111 features, the observation has 29"):
        static_hidden("velocity-only", "Ant-v4", 29)


@pytest.mark.parametrize("preset", ["velocity-only", "position-only"])
def test_static_presets_hide_exactly_the_documented_indices(preset):
    cfg = TrainConfig(env="Walker2d-v4", failure=preset)
    params = cfg.failure_settings.resolve()
    pos, vel = DOCUMENTED["Walker2d-v4"]
    hidden = list(pos) if preset == "velocity-only" else list(vel)
    assert list(params.hidden) == hidden and params.pi_x == 1.0
    np.testing.assert_array_equal(params.availability(17), [0.0 if i in hidden else 1.0 for i in range(17)])
    keep = np.ones(17, dtype=np.float32)
    keep[hidden] = 0.0
    masks = simulate_masks(params, 17, 300, failure_rng(1))
    np.testing.assert_array_equal(masks, np.broadcast_to(keep, masks.shape))
    pipe = EnvPipeline("Walker2d-v4", [1, 2], params)
    obs = pipe.reset()
    for t in range(50):
        obs = pipe.step(np.full((2, pipe.act_dim), 0.2 * np.sin(t))).obs
        np.testing.assert_array_equal(obs[:, 17:], np.broadcast_to(keep, (2, 17)))
        assert (obs[:, hidden] == 0).all() and (obs[:, 17:][:, keep == 1] == 1).all()


def test_static_presets_need_one_of_the_four_tasks():
    with pytest.raises(ValueError, match="needs the env"):
        FailureSettings(preset="velocity-only").resolve()
    with pytest.raises(ValueError, match="defined for Hopper-v4, Walker2d-v4, HalfCheetah-v4, Ant-v4.*Pendulum-v1"):
        TrainConfig(env="Pendulum-v1", failure="position-only")
    with pytest.raises(ValueError, match="defined for"):
        SensorFailure(_make("Pendulum-v1"), preset="velocity-only")
    assert {"iid-dropout", "flicker", "velocity-only", "position-only"} <= set(preset_names())


# ---------------------------------------------------------------- memoryless presets


def test_memoryless_presets_are_two_layer_chains():
    iid, flicker = BASELINES["iid-dropout"], BASELINES["flicker"]
    assert iid.p_fail + iid.p_recover == 1.0 and iid.p_group_fail == 0.0
    assert flicker.p_group_fail + flicker.p_group_recover == 1.0 and flicker.p_fail == 0.0
    assert flicker.n_groups == 1
    for p in (iid, flicker):
        assert p.pi_x == pytest.approx(0.65) and p.exact_mixing_time(11) == 1
        assert p.p_recover_stationary == pytest.approx(p.p_recover_eff)  # eq. 2 is exact here
        np.testing.assert_allclose(outage_length_pmf(p, 30), geometric_pmf(0.65, 30))


@pytest.mark.parametrize("name", ["iid-dropout", "flicker"])
def test_memoryless_presets_match_their_closed_forms(name):
    params = get_preset(name)
    masks = simulate_masks(params, 11, 60_000, failure_rng(3))
    assert masks.mean() == pytest.approx(params.pi_x, abs=0.005)
    x = masks[:, 0]
    assert (1 - x[1:])[x[:-1] == 0].mean() == pytest.approx(1 - params.pi_x, abs=0.01)  # memoryless
    if name == "flicker":
        assert (masks == masks[:, :1]).all()  # the whole observation goes together
    lengths = outage_lengths(masks)
    assert lengths.mean() == pytest.approx(1 / 0.65, rel=0.02)
    empirical = np.bincount(lengths, minlength=6)[1:6] / lengths.size
    np.testing.assert_allclose(empirical, geometric_pmf(0.65, 5), atol=0.01)


def test_exact_outage_law_of_the_paper_setting():
    """The phase-type law: mean 1 / p_recover_stationary, and a simulation agrees; eq. 2's geometric does not."""
    params = get_preset("paper")
    pmf = outage_length_pmf(params, 200)
    assert pmf.sum() == pytest.approx(1.0) and (np.arange(1, 201) * pmf).sum() == pytest.approx(params.mean_outage)
    lengths = outage_lengths(simulate_masks(params, 11, 40_000, failure_rng(5)))
    empirical = np.bincount(lengths, minlength=5)[1:5] / lengths.size
    np.testing.assert_allclose(empirical, pmf[:4], atol=0.005)
    assert abs(geometric_pmf(params.p_recover_eff, 1)[0] - empirical[0]) > 0.05
    assert outage_lengths(np.array([[0], [1], [0], [0], [1], [0]])).tolist() == [2]  # censored runs left out


def test_failure_plot(tmp_path, capsys):
    out = tmp_path / "flicker.png"
    assert main(["failure", "--preset", "flicker", "--plot", str(out), "--steps", "200", "--hist-steps",
                 "2000"]) == 0
    assert out.read_bytes()[:4] == b"\x89PNG"
    assert main(["failure", "--preset", "position-only", "--env", "Ant-v4", "--plot", str(tmp_path / "a.pdf"),
                 "--steps", "50", "--hist-steps", "100"]) == 0
    assert '"obs_dim": 27' in capsys.readouterr().out
    assert main(["failure", "--preset", "velocity-only"]) == 2
    assert "needs the env" in capsys.readouterr().err

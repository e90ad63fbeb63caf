"""Fault modes (zero, hold, noise, drift), the mask's visibility and failure conditions (PRESET+MODIFIER).

The pipeline tests run three pipelines on the same env seeds and actions: one without failures gives the
true normalized features (normalization sees the raw observation, whatever the mask), one with the
paper's zeroing gives the masks, and one with the fault mode under test.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import warnings

import gymnasium as gym
import numpy as np
import pytest

from sensorppo.bound.args import BoundArgs
from sensorppo.bound.cli import failure_params
from sensorppo.bound.run_session import run_failure
from sensorppo.cli import main
from sensorppo.config import TrainConfig
from sensorppo.envs.pipeline import EnvPipeline
from sensorppo.failure import FailureSettings, SensorFailure, get_preset, resolve_failure
from sensorppo.failure.faults import FaultModel, FaultSpec, derived_fault_rng
from sensorppo.failure.settings import FAULT_NAMES, parse_condition
from sensorppo.grid import SpecError, expand_jobs
from sensorppo.grid.spec import parse_spec
from sensorppo.seeds import episode_failure_rng

ENV, SEEDS, STEPS = "Hopper-v4", [3, 4], 400


def _actions(t: int, k: int, act_dim: int) -> np.ndarray:
    return 0.8 * np.sin(0.3 * t + np.arange(act_dim) + k)


def _rollout(params, steps: int = STEPS, **kw) -> tuple[np.ndarray, np.ndarray, EnvPipeline]:
    """Observations [T+1, K, D_in] and episode-start flags [T+1, K] of a pipeline on fixed actions."""
    pipe = EnvPipeline(ENV, SEEDS, params, **kw)
    obs, starts = [pipe.reset()], [np.ones(pipe.k, dtype=bool)]
    for t in range(steps):
        res = pipe.step(np.stack([_actions(t, k, pipe.act_dim) for k in range(pipe.k)]))
        obs.append(res.obs)
        starts.append(res.done.copy())
    return np.stack(obs), np.stack(starts), pipe


@pytest.fixture(scope="module")
def reference() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """True normalized features, masks, zeroed observations and episode starts for the paper preset."""
    true, _, pipe = _rollout(get_preset("none"))
    zeroed, starts, _ = _rollout(get_preset("paper"))
    d = pipe.obs_dim
    return true[..., :d], zeroed[..., d:], zeroed, starts


def _with_fault(condition: str, **fault) -> object:
    return FailureSettings(preset=condition, **fault).resolve()


# ---------------------------------------------------------------- each mode against its definition


def test_hold_reports_the_last_healthy_reading(reference):
    true, mask, _, starts = reference
    obs, _, _ = _rollout(_with_fault("paper+hold"))
    d = true.shape[-1]
    held = np.zeros(true.shape[1:], dtype=np.float32)
    checked = 0
    for t in range(true.shape[0]):
        held[starts[t]] = 0.0  # a new episode holds 0 until the sensor is first healthy
        down = mask[t] == 0
        np.testing.assert_array_equal(obs[t, :, :d][down], held[down])
        np.testing.assert_array_equal(obs[t, :, :d][~down], true[t][~down])
        held = np.where(down, held, true[t])
        checked += int(down.sum())
    assert checked > 1000


def test_noise_adds_gaussian_noise_of_the_set_scale(reference):
    true, mask, _, _ = reference
    d = true.shape[-1]
    obs, _, _ = _rollout(_with_fault("paper+noise", fault_scale=0.3))
    down = (mask == 0) & (np.abs(true) < 8.0)  # away from the clip at 10
    err = (obs[..., :d] - true)[down]
    assert err.size > 3000
    assert abs(err.std() - 0.3) < 0.02 and abs(err.mean()) < 0.02
    rows = FaultModel(FaultSpec("noise", 0.25), 1, 200_000, [np.random.default_rng(0)])
    draw = rows.readings(np.zeros((1, 200_000)), np.zeros((1, 200_000)))
    assert abs(draw.std() - 0.25) < 0.002 and abs(draw.mean()) < 0.002


@pytest.mark.parametrize("reset", [True, False])
def test_ramp_drift_is_scale_times_faulty_steps(reference, reset):
    """Ramp: the bias is s per faulty step, counted since the last recovery (reset) or over the episode."""
    true, mask, _, starts = reference
    d = true.shape[-1]
    obs, _, _ = _rollout(_with_fault("paper+drift", fault_scale=0.01, drift_kind="ramp", drift_reset=reset))
    count, longest = np.zeros(true.shape[1:]), 0.0
    for t in range(true.shape[0]):
        count[starts[t]] = 0
        down = mask[t] == 0
        count = np.where(down, count + 1, 0 if reset else count)
        expected = np.clip(true[t] + 0.01 * count, -10, 10)
        np.testing.assert_allclose(obs[t, :, :d][down], expected[down], atol=1e-5)
        longest = max(longest, count.max())
    assert longest >= (3 if reset else 10)


def test_drift_closed_forms():
    """After n faulty steps from 0: E|B_n| = s sqrt(2n/pi) (walk), B_n = s n (ramp)."""
    n_rows, s = 40_000, 0.2
    rngs = [np.random.default_rng(i) for i in range(n_rows)]
    walk = FaultModel(FaultSpec("drift", s, "walk"), n_rows, 1, rngs)
    ramp = FaultModel(FaultSpec("drift", s, "ramp"), n_rows, 1)
    zeros, down = np.zeros((n_rows, 1)), np.zeros((n_rows, 1))
    for n in range(1, 31):
        b_walk = walk.readings(zeros, down)
        b_ramp = ramp.readings(zeros, down)
        np.testing.assert_allclose(b_ramp, s * n)
        if n in (1, 4, 16, 30):
            assert np.abs(b_walk).mean() == pytest.approx(s * math.sqrt(2 * n / math.pi), rel=0.02)
    up = np.ones((n_rows, 1))
    ramp.readings(zeros, up)  # recovery clears the bias ...
    np.testing.assert_allclose(ramp.readings(zeros, down), s)
    kept = FaultModel(FaultSpec("drift", s, "ramp", drift_reset=False), 1, 1)
    for m in (0, 0, 1, 1, 0):  # ... or keeps it for the next fault
        out = kept.readings(np.zeros((1, 1)), np.full((1, 1), m))
    np.testing.assert_allclose(out, 3 * s)


@pytest.mark.parametrize("condition", ["paper+hold", "paper+noise", "paper+drift"])
def test_modes_never_touch_healthy_sensors_nor_the_masks(reference, condition):
    _, mask, zeroed, _ = reference
    d = mask.shape[-1]
    obs, _, _ = _rollout(_with_fault(condition, fault_scale=0.5))
    np.testing.assert_array_equal(obs[..., d:], mask)  # the mask stream is the same under every mode
    healthy = mask == 1
    np.testing.assert_array_equal(obs[..., :d][healthy], zeroed[..., :d][healthy])
    assert not np.array_equal(obs[..., :d][~healthy], zeroed[..., :d][~healthy])
    assert np.abs(obs[..., :d]).max() <= 10.0  # faulty readings are clipped like the features


def test_hidden_mask_changes_only_the_width(reference):
    _, _, zeroed, _ = reference
    d = zeroed.shape[-1] // 2
    cfg = TrainConfig(failure="paper+hidden")
    assert not cfg.mask_appended and not cfg.failure_settings.mask_visible
    obs, _, pipe = _rollout(cfg.failure_settings.resolve(), append_mask=cfg.mask_appended)
    assert pipe.in_dim == d and obs.shape[-1] == d
    np.testing.assert_array_equal(obs, zeroed[..., :d])
    wrapped = SensorFailure(gym.make("Pendulum-v1"), preset="paper+hidden")
    visible = SensorFailure(gym.make("Pendulum-v1"))
    assert wrapped.observation_space.shape == (3,) and visible.observation_space.shape == (6,)
    a, _ = wrapped.reset(seed=5)
    b, _ = visible.reset(seed=5)
    np.testing.assert_array_equal(a, b[:3])


# ---------------------------------------------------------------- defaults, resume, evaluation streams


def test_defaults_are_the_paper_model():
    assert FailureSettings().resolve() == get_preset("paper") and get_preset("paper").fault.is_zero
    pipe = EnvPipeline(ENV, SEEDS, TrainConfig().failure_settings.resolve())
    assert pipe.faults is None and "faults" not in pipe.state_dict()
    written = TrainConfig().to_dict()
    assert not {"fault", "fault_scale", "drift_kind", "drift_reset", "mask_visible"} & set(written)
    stored = TrainConfig(failure="paper+drift", fault_scale=0.3, drift_reset=False).to_dict()
    assert TrainConfig.from_dict(stored).failure_settings.fault_spec == FaultSpec("drift", 0.3, "walk", False)


@pytest.mark.parametrize(("condition", "extra"), [("paper+drift", {}), ("paper+drift", {"drift_reset": False}),
                                                ("paper+noise", {}), ("paper+hold", {})])
def test_resume_with_a_fault_is_exact(condition, extra):
    params = _with_fault(condition, fault_scale=0.2, **extra)
    _, _, pipe = _rollout(params, steps=150)
    saved = copy.deepcopy(pipe.state_dict())
    assert "faults" in saved

    def go(p: EnvPipeline) -> np.ndarray:
        return np.stack([p.step(np.stack([_actions(t, k, p.act_dim) for k in range(p.k)])).obs
                         for t in range(150, 250)])

    first = go(pipe)
    again = EnvPipeline(ENV, SEEDS, params)
    again.reset()
    again.load_state_dict(copy.deepcopy(saved))
    np.testing.assert_array_equal(go(again), first)
    for key in ("last", "bias"):
        np.testing.assert_array_equal(again.faults.state_dict()[key], pipe.faults.state_dict()[key])
    with pytest.raises(ValueError, match="holds no fault state"):
        again.load_state_dict({k: v for k, v in saved.items() if k != "faults"})


def test_evaluation_episodes_get_their_own_fault_stream():
    """Episode k's fault generator is tied to its mask generator (common random numbers across policies)."""
    pipe = EnvPipeline(ENV, SEEDS, _with_fault("paper+noise"),
                       episode_failure_rng=lambda k, ep: episode_failure_rng(9, SEEDS[k], ep))
    pipe.reset()  # processing the first observation draws d normals
    fresh = derived_fault_rng(episode_failure_rng(9, SEEDS[1], 0))
    fresh.standard_normal(pipe.obs_dim)
    assert pipe.faults.rngs[1].bit_generator.state == fresh.bit_generator.state
    mask_stream = episode_failure_rng(9, SEEDS[1], 0)
    derived_fault_rng(mask_stream)
    assert mask_stream.random() == episode_failure_rng(9, SEEDS[1], 0).random()  # the masks are untouched


# ---------------------------------------------------------------- the standalone wrapper


def test_wrapper_fault_modes():
    from gymnasium.utils.env_checker import check_env

    def pair(**kw):
        a = SensorFailure(gym.make("Pendulum-v1"), preset="fast-individual", **kw)
        b = SensorFailure(gym.make("Pendulum-v1"), preset="fast-individual")
        return a, b

    hold, zero = pair(fault="hold")
    oa, _ = hold.reset(seed=2)
    ob, _ = zero.reset(seed=2)
    last = np.where(ob[3:] > 0, ob[:3], 0.0)
    for _ in range(100):
        act = np.array([0.3], dtype=np.float32)
        oa, *_ = hold.step(act)
        ob, *_ = zero.step(act)
        np.testing.assert_array_equal(oa[3:], ob[3:])
        np.testing.assert_array_equal(oa[:3], np.where(ob[3:] > 0, ob[:3], last))
        last = np.where(ob[3:] > 0, ob[:3], last)
    noisy = SensorFailure(gym.make("Pendulum-v1"), preset="paper+noise", fault_scale=0.2)
    assert np.isinf(noisy.observation_space.high[:3]).all()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for env in (noisy, hold):
            check_env(env, skip_render_check=True)
    with pytest.raises(ValueError, match="both ways"):
        SensorFailure(gym.make("Pendulum-v1"), append_mask=True, mask_visible=False)
    with pytest.raises(ValueError, match="both ways"):
        SensorFailure(gym.make("Pendulum-v1"), preset="paper+hidden", mask_visible=True)
    assert SensorFailure(gym.make("Pendulum-v1"), mask_visible=False).observation_space.shape == (3,)


# ---------------------------------------------------------------- names and validation


def test_conditions_parse_and_normalise():
    assert parse_condition("paper") == ("paper", None, None)
    assert parse_condition("mixed+drift+hidden") == ("mixed", "drift", False)
    s = FailureSettings(preset="paper+hold")
    assert s == FailureSettings(preset="paper", fault="hold") and s.condition == "paper+hold"
    assert resolve_failure("paper+noise").fault.kind == "noise"
    assert TrainConfig(failure="slow-recovery+hold").failure_settings.resolve().fault.kind == "hold"
    run = TrainConfig(failure="paper+drift", fault_scale=0.3).failure_settings
    assert run.under("fast-group") == FailureSettings(preset="fast-group", fault_scale=0.3)
    assert run.under("paper+hold").fault_spec == FaultSpec("hold", 0.3)
    hidden = TrainConfig(failure="paper+hidden").failure_settings
    assert not hidden.under("paper").mask_visible


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"fault": "bogus"}, "fault must be one of zero, hold, noise, drift, sample, got 'bogus'"),
    ({"fault_scale": -0.1}, "fault_scale must be a finite number >= 0, got -0.1"),
    ({"fault_scale": float("nan")}, "fault_scale must be a finite number >= 0"),
    ({"fault_scale": float("inf")}, "fault_scale must be a finite number >= 0"),
    ({"drift_kind": "linear"}, "drift_kind must be one of walk, ramp, got 'linear'"),
    ({"drift_reset": "yes"}, "drift_reset must be True or False, got 'yes'"),
    ({"mask_visible": "no"}, "mask_visible must be True or False"),
    ({"failure": "paper+hodl"}, "unknown modifier 'hodl' in failure condition 'paper+hodl'; modifiers: hold"),
    ({"failure": "paper+hold+noise"}, "names 2 faults (hold, noise); give at most one"),
    ({"failure": "paper+hold+hold"}, "repeats a modifier"),
    ({"failure": "paper+"}, "unknown modifier ''"),
    ({"failure": "often+hold"}, "unknown failure preset 'often'; known presets: none, paper"),
    ({"failure": "paper+hold", "fault": "noise"}, "sets fault 'hold' but fault is 'noise'"),
    ({"failure": "paper+hidden", "append_mask": True}, "given both ways (append_mask=True, the condition's"),
    ({"mask_visible": False, "append_mask": True}, "given both ways (append_mask=True, mask_visible=False)"),
])
def test_every_new_value_is_validated(kwargs, message):
    with pytest.raises(ValueError) as err:
        TrainConfig(**kwargs)
    assert message in str(err.value)


def test_flat_twins_of_the_fault_and_visibility_fields():
    train = {f.name for f in dataclasses.fields(TrainConfig)}
    assert {*FAULT_NAMES, "mask_visible"} <= train
    cfg = TrainConfig(fault="drift", fault_scale=0.4, drift_kind="ramp", drift_reset=False, mask_visible=False)
    s = cfg.failure_settings
    assert (s.fault, s.fault_scale, s.drift_kind, s.drift_reset, s.mask_visible) == ("drift", 0.4, "ramp", False,
                                                                                    False)
    with pytest.raises(ValueError, match="trained with the mask visible"):
        TrainConfig().failure_settings.under("paper+hidden")


def test_cli_rejects_bad_values(capsys):
    assert main(["failure", "--fault-scale", "-1"]) == 2
    assert "fault_scale must be a finite number >= 0, got -1.0" in capsys.readouterr().err
    assert main(["failure", "--preset", "paper+hodl"]) == 2
    assert "unknown modifier 'hodl'" in capsys.readouterr().err
    assert main(["failure", "--fault", "bogus"]) == 2
    assert "--fault: invalid choice 'bogus'" in capsys.readouterr().err
    assert main(["failure", "--preset", "paper+drift", "--drift-kind", "ramp"]) == 0
    assert '"drift_kind": "ramp"' in capsys.readouterr().out


def test_grid_accepts_conditions_and_rejects_bad_ones(tmp_path):
    base = {"envs": ["Pendulum-v1"], "encoders": ["mlp"], "seeds": 1}
    good = ["paper", "paper+hold", "paper+drift", "paper+hidden", "iid-dropout", "flicker+noise"]
    jobs = expand_jobs(parse_spec({**base, "failures": good}), tmp_path / "out")
    assert [j.config["failure"] for j in jobs] == good
    for failures, message in ((["paper+hodl"], "failure condition 'paper+hodl': unknown modifier 'hodl'"),
                              (["velocity-only"], "is defined for Hopper-v4"),
                              (["sometimes+hold"], "unknown failure preset 'sometimes+hold'; known presets")):
        with pytest.raises(SpecError) as err:
            expand_jobs(parse_spec({**base, "failures": failures}), tmp_path / "out")
        assert message in str(err.value)
    hidden_eval = parse_spec({**base, "failures": ["paper"], "eval": {"failures": ["paper+hidden"]}})
    with pytest.raises(SpecError, match="trained with the mask visible"):
        expand_jobs(hidden_eval, tmp_path / "out")


def test_bound_refuses_faults_and_static_presets():
    with pytest.raises(ValueError, match="stated for failed features set to 0.*fault 'hold'"):
        run_failure(BoundArgs(), TrainConfig(failure="paper+hold"))
    with pytest.raises(ValueError, match="fault 'noise'"):
        run_failure(BoundArgs(), TrainConfig(fault="noise"))
    assert run_failure(BoundArgs(failure="paper"), TrainConfig(failure="paper+hold")).fault.is_zero
    with pytest.raises(ValueError, match="static preset 'velocity-only'"):
        run_failure(BoundArgs(), TrainConfig(failure="velocity-only"))
    with pytest.raises(ValueError, match="fault 'drift'"):
        failure_params(BoundArgs(failure="paper+drift"))
    assert failure_params(BoundArgs(failure="paper+hidden")) == get_preset("paper")

"""Failure conditions from a TOML file: named sensors, explicit groups, rates per sensor and per group,
fault modes per group; validation; the recorded content; every place a condition is accepted."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from sensorppo.failure import FailureParams, FailureSettings, SensorFailure, resolve_failure
from sensorppo.failure.condition_file import UNGROUPED, read_condition_file
from sensorppo.failure.plot import simulate_masks
from sensorppo.failure.process import MaskProcess, failure_rng
from sensorppo.failure.settings import parse_groups

EXAMPLE = Path(__file__).resolve().parents[1] / "docs" / "examples" / "hopper-robot.toml"

SMALL = """
sensors = ["a", "b", "c", "d", "e"]
p_fail = 0.1
p_recover = 0.5
[[groups]]
name = "left"
sensors = ["a", "c"]
p_group_fail = 0.2
p_group_recover = 0.4
fault = "hold"
[[groups]]
sensors = [1, 3]
p_group_fail = 0.05
p_group_recover = 0.9
[sensor.c]
p_fail = 0.3
[sensor.3]
p_recover = 0.25
"""


def _write(tmp_path: Path, text: str, name: str = "cond.toml") -> str:
    path = tmp_path / name
    path.write_text(text)
    return str(path)


def test_file_builds_named_noncontiguous_groups_with_their_own_rates(tmp_path):
    params = FailureSettings(preset=_write(tmp_path, SMALL)).resolve()
    assert params.names == ("a", "b", "c", "d", "e")
    assert params.groups == ((0, 2), (1, 3), (4,))  # "e" is in no group: the implicit group, last
    assert params.group_names == ("left", "group1", UNGROUPED)
    np.testing.assert_allclose(params.sensor_arrays(5)[0], [0.1, 0.1, 0.3, 0.1, 0.1])
    np.testing.assert_allclose(params.sensor_arrays(5)[1], [0.5, 0.5, 0.5, 0.25, 0.5])
    np.testing.assert_allclose(params.group_arrays()[0], [0.2, 0.05, 0.0])  # the implicit group never fails
    assert [r["fault"] for r in params.per_feature(5)] == ["hold", "zero", "hold", "zero", "zero"]
    # Per-feature closed forms are the paper's with each feature's own rates.
    row = params.per_feature(5)[2]
    assert row["pi_x"] == pytest.approx(0.5 / 0.8 * 0.4 / 0.6)
    assert row["p_fail_eff"] == pytest.approx(1 - 0.7 * 0.8)
    np.testing.assert_allclose(params.availability(5), [r["pi_x"] for r in params.per_feature(5)])
    assert params.pi_x == pytest.approx(params.availability(5).mean())


def test_simulated_masks_follow_each_sensors_availability(tmp_path):
    params = FailureSettings(preset=_write(tmp_path, SMALL)).resolve()
    masks = simulate_masks(params, 5, 60_000, failure_rng(1))
    np.testing.assert_allclose(masks.mean(axis=0), params.availability(5), atol=0.015)
    # Sensors of one group fail together: a and c are correlated, a and b (other groups) are not.
    corr = np.corrcoef(masks.T)
    assert corr[0, 2] > 0.2 and abs(corr[0, 1]) < 0.03


def test_shared_rates_give_the_same_masks_as_before():
    """Per-chain rate arrays must not change a single mask of the paper's model."""
    params = resolve_failure("paper")
    proc = MaskProcess(params, 11, failure_rng(7))
    rng = failure_rng(7)  # replays the same uniforms through the scalar update rule
    proc.reset()
    u = rng.random(14)
    zz, yy = u[:11] < params.pi_z, u[11:] < params.pi_y
    g = params.group_index(11)
    for _ in range(200):
        u = rng.random(14)
        zz = np.where(zz, u[:11] >= params.p_fail, u[:11] < params.p_recover)
        yy = np.where(yy, u[11:] >= params.p_group_fail, u[11:] < params.p_group_recover)
        np.testing.assert_array_equal(proc.step(), (zz & yy[g]).astype(np.float32))


@pytest.mark.parametrize(("text", "match"), [
    ("sensors = 3\np_fail = 1.5\n", r"cond.toml: p_fail: must be a probability, a number in \[0, 1\], got 1.5"),
    ("sensors = 3\nspeed = 1\n", r"cond.toml: top level: unknown key\(s\) \['speed'\]; allowed: name"),
    ("sensors = 3\n[[groups]]\nsensors = [0, 3]\n", r"groups\[0\].sensors: sensor index 3 is out of range"),
    ("sensors = [\"a\", \"b\"]\n[[groups]]\nsensors = [\"a\"]\n[[groups]]\nsensors = [\"b\", \"a\"]\n",
     r"groups\[1\].sensors: sensor a is already in groups\[0\]; every sensor is in at most one group"),
    ("sensors = [\"a\", \"b\"]\n[[groups]]\nsensors = [\"z\"]\n", r"unknown sensor 'z'; known names: a, b"),
    ("sensors = 2\n[[groups]]\nsensors = [0]\nspeed = 2\n", r"groups\[0\]: unknown key\(s\) \['speed'\]"),
    ("sensors = 2\n[[groups]]\nsensors = [0]\np_group_recover = -0.1\n", r"groups\[0\].p_group_recover: must be"),
    ("sensors = 2\n[[groups]]\nsensors = [0]\nfault = \"melt\"\n", r"groups\[0\].fault: must be one of zero"),
    ("sensors = 2\n[sensor.x]\np_fail = 0.1\n", r"sensor.x: unknown sensor 'x'"),
    ("sensors = 2\n[sensor.1]\np_fial = 0.1\n", r"sensor.1: unknown key\(s\) \['p_fial'\]; allowed: p_fail"),
    ("p_fail = 0.1\n", r"sensors: missing"),
    ("sensors = 2\np_group_fail = 0.1\n", r"group rates need groups"),
    ("sensors = [\n", r"not valid TOML"),
])
def test_bad_files_are_refused_naming_the_file_and_key(tmp_path, text, match):
    with pytest.raises(ValueError, match=match):
        FailureSettings(preset=_write(tmp_path, text))


def test_a_missing_file_and_overrides_of_a_file_are_refused(tmp_path):
    with pytest.raises(ValueError, match="nothere.toml does not exist"):
        FailureSettings(preset=str(tmp_path / "nothere.toml"))
    with pytest.raises(ValueError, match="edit the file instead of overriding p_fail"):
        FailureSettings(preset=_write(tmp_path, SMALL), p_fail=0.2)
    with pytest.raises(ValueError, match="would not reach them"):
        resolve_failure(FailureSettings(preset=_write(tmp_path, SMALL)).resolve(), p_fail=0.2)


def test_observation_size_must_match_the_files_sensors(tmp_path):
    params = FailureSettings(preset=_write(tmp_path, SMALL)).resolve()
    with pytest.raises(ValueError, match=r"cond.toml describes 5 sensors \(a, b, c, d, e\), but the observation "
                                         r"has 11"):
        MaskProcess(params, 11, failure_rng(0))


def test_groups_as_explicit_lists():
    assert parse_groups("0,1,2;3,4,5") == ((0, 1, 2), (3, 4, 5))
    assert parse_groups("3") == 3 and parse_groups(2) == 2
    params = FailureSettings(preset="paper", groups="0,2,4;1,3,5,6,7,8,9,10").resolve()
    assert list(params.group_index(11)[:6]) == [0, 1, 0, 1, 0, 1]
    with pytest.raises(ValueError, match="appears in more than one group"):
        parse_groups("0,1;1,2")
    with pytest.raises(ValueError, match="not a count or index lists"):
        FailureSettings(groups="a,b;c")


def test_modifiers_and_the_fault_of_each_group(tmp_path):
    path = _write(tmp_path, SMALL)
    s = FailureSettings(preset=f"{path}+noise+hidden")
    assert s.preset == path and not s.mask_visible
    assert s.resolve().zeroes_faults is False and s.resolve().group_faults == ()  # +noise replaces the file's
    assert {r["fault"] for r in s.resolve().per_feature(5)} == {"noise"}


def test_group_faults_in_the_wrapper(tmp_path):
    """hold in group 'left' (a, c), zero elsewhere, on a 5-feature env."""
    path = _write(tmp_path, SMALL)
    env = SensorFailure(gym.make("Pendulum-v1"), preset=FailureParams(0.0, 1.0, 0.0, 1.0, groups=1))
    assert env.faults is None  # zeroing everywhere keeps no fault state
    params = FailureSettings(preset=path).resolve()
    from sensorppo.failure.group_faults import GroupFaultModel, make_fault_model

    model = make_fault_model(params, 1, 5, [failure_rng(0)])
    assert isinstance(model, GroupFaultModel)
    f1, f2 = np.arange(5.0)[None] + 1, np.arange(5.0)[None] + 10
    model.readings(f1, np.ones((1, 5)))
    out = model.readings(f2, np.zeros((1, 5)))
    np.testing.assert_array_equal(out, [[1.0, 0.0, 3.0, 0.0, 0.0]])  # a, c hold their last reading


def test_recorded_content_is_used_not_the_file(tmp_path):
    from sensorppo.config import TrainConfig

    path = _write(tmp_path, SMALL.replace('"a", "b", "c", "d", "e"', ", ".join(f'"s{i}"' for i in range(11)))
                  .replace('"a", "c"', '"s0", "s2"').replace("[sensor.c]", "[sensor.s2]"))
    cfg = TrainConfig(env="Hopper-v4", failure=path)
    record = cfg.to_dict()
    assert record["failure_file"]["source"] == path and record["failure_file"]["content"]["p_fail"] == 0.1
    params = cfg.failure_settings.resolve()
    Path(path).write_text("sensors = 11\np_fail = 0.9\n")  # edited afterwards: the record wins
    again = TrainConfig.from_dict(json.loads(json.dumps(record)))
    assert again.failure_settings.resolve() == params
    Path(path).unlink()  # and gone: evaluation conditions still resolve from the record
    from sensorppo.analysis.conditions import matrix_conditions, named_condition

    assert named_condition(again.failure_settings, path).params == params
    assert named_condition(again.failure_settings, f"{path}+hold").params.fault.kind == "hold"
    assert named_condition(again.failure_settings, "paper").params == resolve_failure("paper")
    assert matrix_conditions(again.failure_settings)[1] == f"{path}+hold"
    with pytest.raises(ValueError, match="does not exist"):
        TrainConfig(env="Hopper-v4", failure=path)  # a new config does need the file


def test_the_example_file_trains_and_evaluates_without_the_file(tmp_path):
    from sensorppo.analysis.evaluate import evaluate_run
    from sensorppo.config import TrainConfig
    from sensorppo.train import train

    cond = tmp_path / "robot.toml"
    shutil.copy(EXAMPLE, cond)
    cfg = TrainConfig(env="Hopper-v4", encoder="mlp", failure=str(cond), seed=1, num_seeds=1, total_steps=256,
                      num_steps=128, num_minibatches=2, update_epochs=1, run_dir=str(tmp_path / "run"),
                      progress=False, tensorboard=False)
    run = train(cfg)
    assert json.loads((Path(run) / "config.json").read_text())["failure_file"]["content"]["name"] == "hopper-robot"
    cond.unlink()
    table = evaluate_run(run, [str(cond), f"{cond}+hold", "none"], episodes=1)
    assert set(table["eval_failure"]) == {str(cond), f"{cond}+hold", "none"}


def test_grid_spec_accepts_a_condition_file(tmp_path):
    from sensorppo.grid.spec import expand_jobs, parse_spec

    cond = tmp_path / "robot.toml"
    shutil.copy(EXAMPLE, cond)
    spec = parse_spec({"envs": ["Hopper-v4"], "encoders": ["mlp"], "failures": [str(cond)], "seeds": 1,
                       "eval": {"failures": ["none", str(cond)]}})
    (job,) = expand_jobs(spec, tmp_path / "grid")
    assert job.config["failure_file"]["content"]["name"] == "hopper-robot"
    assert "/" not in job.name.split("/")[2] and job.name.count("/") == 3


def test_failure_command_prints_closed_forms_per_sensor(capsys):
    from sensorppo.cli import main

    assert main(["failure", "--preset", str(EXAMPLE)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["obs_dim"] == 11 and len(info["per_feature"]) == 11
    assert info["per_feature"][4]["name"] == "foot_angle" and info["per_feature"][4]["p_fail"] == 0.02
    assert info["per_feature"][1]["group"] == "imu" and info["per_feature"][1]["fault"] == "hold"


def test_bound_takes_per_sensor_availability_from_the_file(tmp_path, capsys):
    from sensorppo.bound.args import BoundArgs
    from sensorppo.bound.cli import run_bound

    zeroing = _write(tmp_path, SMALL.replace('fault = "hold"\n', ""))
    out = run_bound(BoundArgs(failure=zeroing, B=[1.0], h=[1.0], L_pi=1.0, L_Q=1.0))
    expected = FailureSettings(preset=zeroing).resolve().availability(5)
    np.testing.assert_allclose(out["inputs"]["pi_x"], expected)
    with pytest.raises(ValueError, match="fault other than zero"):
        run_bound(BoundArgs(failure=_write(tmp_path, SMALL, "hold.toml"), B=[1.0], h=[1.0], L_pi=1.0, L_Q=1.0))


def test_heterogeneous_mixing_is_exact_against_brute_force(tmp_path):
    from functools import reduce

    params = FailureSettings(preset=_write(tmp_path, "sensors = 3\np_fail = 0.2\np_recover = 0.3\n"
                                           "[[groups]]\nsensors = [0, 1]\np_group_fail = 0.6\np_group_recover = 0.7\n"
                                           "[sensor.2]\np_fail = 0.4\n")).resolve()
    pf, pr = params.sensor_arrays(3)
    gf, gr = params.group_arrays()

    def kernel(a: float, b: float) -> np.ndarray:
        return np.array([[1 - b, b], [a, 1 - a]])

    full = reduce(np.kron, [kernel(a, b) for a, b in zip([*pf, *gf], [*pr, *gr], strict=True)])
    w, v = np.linalg.eig(full.T)
    pi = np.real(v[:, np.argmin(abs(w - 1))])
    pi /= pi.sum()
    assert params.mixing_is_exact(3)
    starts = np.arange(len(pi)) % 2 == 1  # the implicit group (last factor) starts up: it cannot fail
    for t in range(12):
        brute = 0.5 * np.abs(np.linalg.matrix_power(full, t) - pi).sum(axis=1)[starts].max()
        assert params.mask_chain_tv(3, t) == pytest.approx(brute, abs=1e-10)


def test_read_condition_file_records_its_content(tmp_path):
    path = _write(tmp_path, SMALL)
    record = read_condition_file(path).to_record()
    assert record["content"]["groups"][0]["name"] == "left"
    from sensorppo.failure.condition_file import ConditionFile

    assert ConditionFile.from_record(record).params() == read_condition_file(path).params()


def test_bound_on_a_run_takes_its_recorded_condition(tmp_path):
    from sensorppo.bound.args import BoundArgs
    from sensorppo.bound.run_session import run_failure
    from sensorppo.config import TrainConfig

    names = ", ".join(f'"s{i}"' for i in range(11))
    text = SMALL.replace('fault = "hold"\n', "").replace('"a", "b", "c", "d", "e"', names)
    text = text.replace('"a", "c"', '"s0", "s2"').replace("[sensor.c]", "[sensor.s2]")
    path = _write(tmp_path, text)
    cfg = TrainConfig(env="Hopper-v4", failure=path)
    expected = cfg.failure_settings.resolve()
    Path(path).unlink()
    assert run_failure(BoundArgs(), cfg) == expected  # the record, not the (gone) file
    with pytest.raises(ValueError, match="would not reach them"):
        run_failure(BoundArgs(p_fail=0.1), cfg)
    hold = text.replace('name = "left"', 'name = "left"\nfault = "hold"')
    held = TrainConfig(env="Hopper-v4", failure=_write(tmp_path, hold, "hold.toml"))
    with pytest.raises(ValueError, match="fault other than zero"):
        run_failure(BoundArgs(), held)


# ---------------------------------------------------------------- hostile or careless files


@pytest.mark.parametrize(("text", "match"), [
    ("sensors = 1000000000\n", r"cond.toml: sensors: must be the number of sensors, 1 to 10000, got 1000000000$"),
    ("sensors = 1e9\n", r"cond.toml: sensors: must be a whole number of sensors, 1 to 10000, or a list of their"),
    ("sensors = 3\nsensor = 5\n", r"cond.toml: sensor: must be tables, one per sensor \(\[sensor.NAME\] or "),
    ("sensors = 3\n[sensor.\"²\"]\np_fail = 0.1\n", r"cond.toml: sensor.²: unknown sensor '²'; the sensors have no "),
    ("sensors = [\"a\", \"b\"]\n[sensor.\"²\"]\np_fail = 0.1\n", r"sensor.²: unknown sensor '²'; known names: a, b"),
    ("sensors = 3\ndelay = 1e9\n", r"cond.toml: delay: must be a whole number of steps in \[0, 1000\], got 1000000000"),
    ("sensors = 3\n[sensor.0]\ndelay = 100000\n", r"sensor.0.delay: must be a whole number of steps in \[0, 1000\]"),
    ("sensors = 3\n[sensor.1]\nperiod = 0\n", r"sensor.1.period: must be a whole number of steps in \[1, 1000\]"),
    ("sensors = 3\n[sensor.1]\nperiod = 2\nphase = 2\n", r"sensor.1: phase must be in \[0, period\) = \[0, 2\)"),
    ("sensors = 3\n[[groups]]\nsensors = [0, 1]\ndelay = 3\n[sensor.0]\ndelay_max = 2\n",
     r"cond.toml: sensor.0: delay_max must be >= delay \(3\), got 2"),
    ("sensors = 3\n[[groups]]\nsensors = [0, 1]\nperiod = 2\nphase = 5\n",
     r"groups\[0\]: sensor 0: phase must be in \[0, period\) = \[0, 2\), got 5"),
    ("sensors = 3\nstale_mask = 1\n", r"cond.toml: stale_mask: must be true or false, got 1"),
])
def test_bad_counts_tables_and_timings_are_one_line_errors(tmp_path, text, match):
    with pytest.raises(ValueError, match=match) as err:
        FailureSettings(preset=_write(tmp_path, text))
    assert "\n" not in str(err.value) and str(err.value).startswith("failure condition ")


def test_every_mistake_of_a_file_is_reported_at_once(tmp_path):
    text = ("sensors = 3\np_fail = 2\nspeed = 1\n[[groups]]\nsensors = [0, 7]\nfault = \"melt\"\ndelay = -1\n"
            "[sensor.1]\nperiod = 2\nphase = 3\n")
    with pytest.raises(ValueError) as err:
        FailureSettings(preset=_write(tmp_path, text))
    message = str(err.value)
    assert message.startswith(f"failure condition {tmp_path / 'cond.toml'}: 6 mistakes: ") and "\n" not in message
    for part in ("top level: unknown key(s) ['speed']", "p_fail: must be a probability",
                 "groups[0].sensors: sensor index 7 is out of range", "groups[0].fault: must be one of zero",
                 "groups[0].delay: must be a whole number", "sensor.1: phase must be in [0, period)"):
        assert part in message


def test_a_byte_order_mark_is_read(tmp_path):
    path = tmp_path / "bom.toml"
    path.write_bytes("\ufeffsensors = [\"a\", \"b\"]\np_fail = 0.1\n".encode())
    assert FailureSettings(preset=str(path)).resolve().names == ("a", "b")


def test_timing_per_sensor_and_group_with_the_closed_forms(tmp_path, capsys):
    from sensorppo.cli import main
    from sensorppo.failure.timing import SensorTiming

    text = SMALL + "delay = 1\n[sensor.e]\nperiod = 4\nphase = 1\nstale_mask = true\n"
    text = text.replace('fault = "hold"\n', 'fault = "hold"\ndelay_max = 3\n')  # group "left": delay 0..3
    text = text.replace("[sensor.c]\np_fail = 0.3\n", "[sensor.c]\np_fail = 0.3\nperiod = 2\n")  # c's own key
    path = _write(tmp_path, text)
    params = FailureSettings(preset=path).resolve()
    timings = params.sensor_timings(5)
    assert timings[0] == SensorTiming(delay=0, delay_max=3)  # the group's keys
    assert timings[2] == SensorTiming(delay=0, delay_max=3, period=2)  # the sensor's own keys over its group's
    assert timings[3] == SensorTiming(delay=1) and timings[1].instant  # "delay = 1" lands in [sensor.3]
    assert timings[4] == SensorTiming(period=4, phase=1, stale_mask=True)
    assert main(["failure", "--preset", path]) == 0
    out = json.loads(capsys.readouterr().out)
    rows = out["per_feature"]
    assert [r["period"] for r in rows] == [1, 1, 2, 1, 4] and rows[4]["mean_age"] == 1.5
    assert rows[0]["max_age"] == 3 and rows[0]["delay_max"] == 3 and "timing_note" in out
    # the chains' closed forms do not move with the timing
    no_time = FailureSettings(preset=_write(tmp_path, SMALL, "plain.toml")).resolve()
    assert params.availability(5).tolist() == no_time.availability(5).tolist()
    assert params.exact_mixing_time(5) == no_time.exact_mixing_time(5)


def test_failure_preset_file_checks_the_envs_observation_size(tmp_path, capsys):
    from sensorppo.cli import main

    path = _write(tmp_path, SMALL)
    assert main(["failure", "--preset", path, "--env", "Hopper-v4"]) == 2
    err = capsys.readouterr().err
    assert f"failure condition {path} describes 5 sensors, but Hopper-v4's observation has 11 features" in err
    assert main(["failure", "--preset", str(EXAMPLE), "--env", "Hopper-v4"]) == 0

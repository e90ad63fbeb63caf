"""Inputs that would silently give garbage are refused before any work, naming the flag or spec key."""

from __future__ import annotations

import time

import pytest

from sensorppo.cli import main
from sensorppo.config import TrainConfig
from sensorppo.grid import GridArgs, run_grid
from sensorppo.grid.spec import SpecError, parse_spec, with_overrides

NAN, INF = float("nan"), float("inf")


@pytest.mark.parametrize(("field", "value"), [
    ("reward_clip", -1.0), ("reward_clip", NAN), ("obs_clip", NAN), ("obs_clip", 0.0), ("init_log_std", NAN),
    ("init_log_std", 50.0), ("ent_coef", NAN), ("ent_coef", -0.1), ("vf_coef", -1.0), ("vf_coef", INF),
    ("learning_rate", INF), ("learning_rate", NAN), ("gamma", NAN), ("gae_lambda", NAN), ("clip_coef", INF),
    ("max_grad_norm", NAN), ("adam_eps", 0.0), ("target_kl", NAN), ("seed", -3),
])
def test_numeric_settings_are_checked_and_named_by_flag(field, value):
    flag = "--" + field.replace("_", "-")
    with pytest.raises(ValueError, match=rf"{field} \({flag}\) must be"):
        TrainConfig(**{field: value})


@pytest.mark.parametrize(("flag", "value"), [("--reward-clip", "-1"), ("--obs-clip", "nan"),
                                             ("--learning-rate", "inf"), ("--init-log-std", "nan")])
def test_the_train_command_names_the_flag(tmp_path, capsys, flag, value):
    assert main(["train", "--run-dir", str(tmp_path / "r"), flag, value]) == 2
    err = capsys.readouterr().err
    assert flag in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "r").exists()


def test_a_non_finite_encoder_setting_is_named():
    from sensorppo.encoders import EncoderConfig

    with pytest.raises(ValueError, match=r"arch.dropout \(--dropout\) must be a finite number"):
        TrainConfig(encoder="transformer", arch=EncoderConfig(dropout=NAN))


BASE = {"envs": ["Pendulum-v1"], "encoders": ["mlp"], "failures": ["none"], "seeds": 1}


@pytest.mark.parametrize(("change", "message"), [
    ({"name": "../../X"}, "name must be one path component"),
    ({"name": "a/b"}, "name must be one path component"),
    ({"name": ".."}, "name must be one path component"),
    ({"name": ""}, "name must be one path component"),
    ({"seeds": [-3]}, "seeds must be integers >= 0"),
    ({"seeds": [2, -1, 5]}, "seeds must be integers >= 0"),
    ({"seeds": 1_000_000_000}, "1,000,000,000 seeds is more than a grid takes (at most 10,000)"),
    ({"train": {"trust_checkpoint": True}}, "cannot set 'trust_checkpoint'"),
])
def test_grid_specs_are_checked_before_expanding(change, message):
    with pytest.raises(SpecError, match=message.replace("(", r"\(").replace(")", r"\)")):
        parse_spec({**BASE, **change})


def test_huge_seed_overrides_fail_at_once(tmp_path, capsys):
    spec = parse_spec(BASE)
    for seeds in ("1000000000", "1-1000000000", "-3,1"):
        with pytest.raises(SpecError):
            with_overrides(spec, seeds=seeds)
    path = tmp_path / "huge.toml"
    path.write_text('envs = ["Pendulum-v1"]\nencoders = ["mlp"]\nfailures = ["none"]\nseeds = 1000000000\n')
    t0 = time.monotonic()
    assert run_grid(GridArgs(spec=str(path), out=str(tmp_path / "g"), dry_run=True)) == 2
    assert time.monotonic() - t0 < 5
    assert "more than a grid takes" in capsys.readouterr().err and not (tmp_path / "g").exists()
    (tmp_path / "escape.toml").write_text('name = "../../X"\n' + path.read_text().replace("1000000000", "1"))
    assert run_grid(GridArgs(spec=str(tmp_path / "escape.toml"), dry_run=True)) == 2
    assert "one path component" in capsys.readouterr().err

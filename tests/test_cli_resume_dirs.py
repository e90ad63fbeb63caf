"""``train --resume`` from the run's own config, run directories sensorppo did not create, and errors that
keep their context: the env that failed, a condition file's mistakes at once, a NaN without a traceback."""

from __future__ import annotations

import json
import uuid
from pathlib import Path

import pytest

from sensorppo import rundir
from sensorppo.cli import main
from sensorppo.config import TrainConfig
from sensorppo.train import train

TINY = ["--total-steps", "256", "--num-steps", "64", "--num-minibatches", "2", "--update-epochs", "1",
        "--checkpoint-every", "1", "--hidden-size", "8", "--no-progress", "--no-tensorboard"]
CONDITION = 'sensors = 3\np_fail = 0.05\np_recover = 0.5\n'


def _stopped_run(tmp_path: Path, **kw) -> Path:
    """A run of Pendulum-v1 under a condition file, stopped after 2 of its 4 iterations."""
    (tmp_path / "robot.toml").write_text(CONDITION)
    base = dict(env="Pendulum-v1", failure=str(tmp_path / "robot.toml"), total_steps=256, num_steps=64,
                num_minibatches=2, update_epochs=1, checkpoint_every=1, run_dir=str(tmp_path / "run"),
                progress=False, tensorboard=False)
    return train(TrainConfig(**{**base, **kw}), max_iterations=2)


def _module(tmp_path: Path, monkeypatch, body: str) -> tuple[str, str]:
    """A fresh module registering ``Env{tag}-v0`` with ``body`` defining the class ``E``; (module, id)."""
    tag = uuid.uuid4().hex[:8]
    module, env_id = f"newcomer_{tag}", f"Env{tag}-v0"
    (tmp_path / f"{module}.py").write_text(f"import gymnasium as gym\nimport numpy as np\n{body}\n"
                                           f"gym.register({env_id!r}, entry_point=E, max_episode_steps=20)\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    return module, env_id


ARM = '''
class E(gym.Env):
    def __init__(self, length=1.0):
        self.length = float(length)
        self.observation_space = gym.spaces.Box(-5, 5, (3,))
        self.action_space = gym.spaces.Box(-1, 1, (1,))
    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        return self.np_random.normal(size=3).astype(np.float32), {}
    def step(self, a):
        return self.np_random.normal(size=3).astype(np.float32), -1.0, False, False, {}
'''


# ---------------------------------------------------------------- --resume alone


def test_resume_alone_continues_from_the_stored_config(tmp_path, capsys):
    run = _stopped_run(tmp_path)
    (tmp_path / "robot.toml").unlink()  # the run recorded the file's content; it is not read again
    assert main(["train", "--run-dir", str(run), "--resume"]) == 0
    assert rundir.read_status(run)["state"] == "done" and (run / "model.pt").exists()
    assert "resuming from" in capsys.readouterr().err


def test_flags_beside_resume_must_match_and_only_the_differences_are_listed(tmp_path, capsys):
    run = _stopped_run(tmp_path)
    before = (run / "config.json").read_text()
    assert main(["train", "--run-dir", str(run), "--resume", "--num-steps", "64", "--gamma", "0.9",
                 "--device", "cpu"]) == 2  # equal flags and where-it-runs flags are no difference
    err = capsys.readouterr().err
    assert "stored → given: gamma: 0.99 → 0.9)" in err and "--force" not in err and len(err.splitlines()) == 1
    assert (run / "config.json").read_text() == before
    # Without --resume, a resumable run is never pointed at --force either.
    assert main(["train", "--run-dir", str(run), "--env", "Pendulum-v1", *TINY]) == 2
    assert "--force" not in capsys.readouterr().err


def test_resume_from_the_record_imports_only_the_modules_named(tmp_path, monkeypatch, capsys):
    module, env_id = _module(tmp_path, monkeypatch, ARM)
    _stopped_run(tmp_path, env=env_id, env_imports=(module,))
    import sensorppo.envs.custom as custom

    monkeypatch.setattr(custom, "_ALLOWED_IMPORTS", set())  # a fresh process: nothing named yet
    run = tmp_path / "run"
    assert main(["train", "--run-dir", str(run), "--resume"]) == 2
    assert f"add --env-import {module}" in capsys.readouterr().err
    assert main(["train", "--run-dir", str(run), "--resume", "--env-import", module]) == 0
    assert rundir.read_status(run)["state"] == "done"


# ---------------------------------------------------------------- directories sensorppo did not create


def test_a_non_empty_directory_sensorppo_did_not_create_is_refused(tmp_path, capsys):
    mine = tmp_path / "thesis"
    mine.mkdir()
    (mine / "chapter1.tex").write_text("x")
    assert main(["train", "--run-dir", str(mine), "--env", "Pendulum-v1", *TINY]) == 2
    err = capsys.readouterr().err
    assert "is not empty and sensorppo did not create it (it holds chapter1.tex)" in err
    assert "use another --run-dir, or empty it" in err and len(err.splitlines()) == 1
    assert sorted(p.name for p in mine.iterdir()) == [rundir.LOCK, "chapter1.tex"]  # nothing else written
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["train", "--run-dir", str(empty), "--env", "Pendulum-v1", *TINY]) == 0
    assert (empty / rundir.MARKER).is_file()


def test_a_run_written_before_the_marker_gets_it_when_it_trains(tmp_path):
    run = _stopped_run(tmp_path)
    (run / rundir.MARKER).unlink()
    assert main(["train", "--run-dir", str(run), "--resume"]) == 0
    assert (run / rundir.MARKER).is_file()


# ---------------------------------------------------------------- errors with context


def test_an_env_constructor_error_names_the_env_the_kwargs_and_the_flag(tmp_path, monkeypatch, capsys):
    module, env_id = _module(tmp_path, monkeypatch, ARM)
    assert main(["train", "--run-dir", str(tmp_path / "r"), "--env", f"{module}:{env_id}", "--env-kwargs",
                 '{"length": "long"}', *TINY]) == 2
    err = capsys.readouterr().err
    assert (f"env {module}:{env_id}: its constructor raised ValueError with env_kwargs (--env-kwargs) "
            f'{{"length": "long"}}: could not convert string to float: \'long\'') in err
    assert "Traceback" not in err and not (tmp_path / "r").exists()


def test_a_condition_file_reports_every_mistake_at_once_without_a_usage_hint(tmp_path, capsys):
    (tmp_path / "bad.toml").write_text("sensors = 3\np_fail = 2.0\np_recover = -1\nbogus = 1\n")
    assert main(["train", "--run-dir", str(tmp_path / "r"), "--failure", str(tmp_path / "bad.toml"), *TINY]) == 2
    err = capsys.readouterr().err
    assert "3 mistakes" in err and "p_fail" in err and "p_recover" in err and "bogus" in err
    assert "--help" not in err  # the file's own messages say what is allowed
    assert main(["train", "--bogus-flag"]) == 2
    assert "`sensorppo train --help` lists the options" in capsys.readouterr().err  # a usage error keeps it


def test_a_nan_observation_is_one_line_without_a_traceback(tmp_path, monkeypatch, capsys):
    body = ARM.replace("return self.np_random.normal(size=3).astype(np.float32), -1.0",
                       "return np.array([np.nan, 0, 0], np.float32), -1.0")
    module, env_id = _module(tmp_path, monkeypatch, body)
    run = tmp_path / "r"
    assert main(["train", "--run-dir", str(run), "--env", f"{module}:{env_id}", "--failure", "none", *TINY]) == 1
    err = capsys.readouterr().err
    assert "not finite" in err or "non-finite" in err or "NaN" in err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert "Traceback" in json.loads((run / "status.json").read_text())["traceback"]  # kept where it belongs


def test_a_dict_observation_is_refused_with_the_flatten_hint(tmp_path, monkeypatch):
    body = ARM.replace("gym.spaces.Box(-5, 5, (3,))", "gym.spaces.Dict({'q': gym.spaces.Box(-5, 5, (3,))})")
    module, env_id = _module(tmp_path, monkeypatch, body)
    from sensorppo.envs.custom import allow_env_imports
    from sensorppo.envs.pipeline import make_env

    allow_env_imports([module])
    with pytest.raises(ValueError, match=r"observation space must be a flat Box, got a Dict .*"
                                         r"gymnasium\.wrappers\.FlattenObservation"):
        make_env(f"{module}:{env_id}")

"""Envs of the user's own: MODULE:ENV_ID, --env-import, --env-kwargs, recorded in config.json and re-applied
by every command that makes the run's env again (evaluate in a fresh process, the policy API, export, grid).

The env is docs/examples/my_robot_env.py, imported from docs/examples (put on sys.path here, and on
PYTHONPATH for subprocesses). Modules the tests must see imported for the first time are written to tmp_path
under fresh names, since gymnasium's registry lives as long as the process.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import uuid
from pathlib import Path

import pandas as pd
import pytest
import torch

from sensorppo.cli import main
from sensorppo.config import TrainConfig
from sensorppo.envs.custom import EnvImportRefused, EnvSpec, allow_env_imports, allow_spec
from sensorppo.envs.pipeline import make_env
from sensorppo.train import train

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "docs" / "examples"
TINY = ["--num-steps", "128", "--total-steps", "256", "--num-minibatches", "2", "--update-epochs", "1",
        "--hidden-size", "8", "--no-progress", "--no-tensorboard"]


@pytest.fixture(autouse=True)
def examples_on_path(monkeypatch):
    monkeypatch.syspath_prepend(str(EXAMPLES))


def _fresh_module(tmp_path: Path, monkeypatch, body: str | None = None) -> tuple[str, str]:
    """A module never imported before that registers a fresh env id (or runs ``body``); (module, env id)."""
    tag = uuid.uuid4().hex[:8]
    module, env_id = f"robot_{tag}", f"Robot{tag}-v0"
    body = body if body is not None else (
        "import gymnasium as gym\nfrom my_robot_env import MyRobotEnv\n"
        f"gym.register({env_id!r}, entry_point=MyRobotEnv, max_episode_steps=50)\n")
    (tmp_path / f"{module}.py").write_text(body)
    monkeypatch.syspath_prepend(str(tmp_path))
    return module, env_id


def _train_cli(run_dir: Path, *args: str) -> int:
    return main(["train", "--run-dir", str(run_dir), *TINY, *args])


def test_module_colon_env_id_imports_the_module(tmp_path, monkeypatch):
    module, env_id = _fresh_module(tmp_path, monkeypatch)
    assert module not in sys.modules
    with pytest.raises(EnvImportRefused, match=f"--env-import {module}"):
        make_env(f"{module}:{env_id}")  # a name alone (as a record holds it) imports nothing
    assert module not in sys.modules
    allow_spec(f"{module}:{env_id}")  # the user names it
    env = make_env(f"{module}:{env_id}")
    assert module in sys.modules and env.spec.id == env_id and env.observation_space.shape == (6,)
    assert _train_cli(tmp_path / "run", "--env", f"{module}:{env_id}", "--failure", "none") == 0
    saved = json.loads((tmp_path / "run" / "config.json").read_text())
    assert saved["env"] == f"{module}:{env_id}" and "env_imports" not in saved


def test_env_import_registers_before_the_env_is_made(tmp_path, monkeypatch):
    module, env_id = _fresh_module(tmp_path, monkeypatch)
    with pytest.raises(ValueError, match="unknown env"):
        make_env(env_id)  # not registered until its module is imported
    allow_env_imports([module])
    assert make_env(EnvSpec(env_id, (module,))).spec.id == env_id


def test_env_kwargs_reach_the_constructor_and_are_recorded(tmp_path):
    import sensorppo
    from sensorppo.analysis.evaluate import make_eval_pipeline
    from sensorppo.checkpoint import load_run

    run = tmp_path / "run"
    assert _train_cli(run, "--env", "MyRobot-v0", "--env-import", "my_robot_env",
                      "--env-kwargs", '{"mass": 2.5, "friction": 0.25}', "--num-seeds", "2") == 0
    saved = json.loads((run / "config.json").read_text())
    assert saved["env_imports"] == ["my_robot_env"] and saved["env_kwargs"] == {"mass": 2.5, "friction": 0.25}
    pipe = make_eval_pipeline(load_run(run), "none", 7)
    assert [(e.unwrapped.mass, e.unwrapped.friction) for e in pipe.envs] == [(2.5, 0.25)] * 2
    policy = sensorppo.load(run)
    made = policy.make_env()
    assert (made.unwrapped.mass, made.unwrapped.friction) == (2.5, 0.25)
    obs, _ = made.reset(seed=0)
    action, _ = policy.act(obs[None], episode_start=[True])
    assert action.shape == (1, 2)
    # Export records how the env is made (TorchScript's extra file; ONNX writes the same metadata).
    from sensorppo.deploy.export import export_policy

    path = export_policy(policy, tmp_path / "policy.pt", "torchscript")
    extra = {"sensorppo.json": ""}
    torch.jit.load(str(path), _extra_files=extra)
    meta = json.loads(extra["sensorppo.json"])
    assert json.loads(meta["env_imports"]) == ["my_robot_env"]
    assert json.loads(meta["env_kwargs"]) == {"mass": 2.5, "friction": 0.25}


def test_info_and_bound_make_the_run_s_env(tmp_path, capsys):
    run = tmp_path / "run"
    assert _train_cli(run, "--env", "MyRobot-v0", "--env-import", "my_robot_env", "--env-kwargs", '{"mass": 2.5}',
                      "--failure", "none") == 0
    capsys.readouterr()
    assert main(["info", str(run), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["env_imports"] == ["my_robot_env"] and info["env_kwargs"] == {"mass": 2.5}
    # The bound makes the env (imports and kwargs applied), then says why its run estimate needs MuJoCo.
    assert main(["bound", "--run", str(run), "--episodes", "2"]) == 2
    err = capsys.readouterr().err.strip()
    assert "MyRobot-v0 (MyRobotEnv) is not a MuJoCo env; give the constants instead" in err and "\n" not in err


def test_config_without_the_new_fields_loads_and_writes_none():
    cfg = TrainConfig(env="Hopper-v4")
    recorded = cfg.to_dict()
    assert "env_imports" not in recorded and "env_kwargs" not in recorded  # old readers load it
    old = TrainConfig.from_record(recorded)  # a config.json from before the fields existed
    assert old.env_imports == () and old.env_kwargs is None and old.env_spec == EnvSpec("Hopper-v4")
    again = TrainConfig.from_record(json.loads(json.dumps(
        TrainConfig(env="MyRobot-v0", env_imports=("my_robot_env",), env_kwargs={"mass": 2.0}).to_dict())))
    assert again.env_imports == ("my_robot_env",) and again.env_kwargs == {"mass": 2.0}  # list -> tuple


# Rejected when the config is made (tyro shows the message in its error box, exit 2) ...
BAD_CONFIG = [
    (["--env-kwargs", "{mass: 2}"], "--env-kwargs must be a JSON object, e.g."),
    (["--env-kwargs", "[1, 2]"], "--env-kwargs must be a JSON object of the env constructor's keyword arguments"),
    (["--env-kwargs", '{"mass": NaN}'], "NaN is not a JSON number"),
    (["--env", ":MyRobot-v0"], "the MODULE:ENV_ID form needs a module name"),
    (["--env-import", "my robot"], "'my robot' is not a module name"),
]
# ... or when the env is made, before any work (one line on stderr, exit 2).
BAD_ENV = [
    (["--env-kwargs", '{"weight": 3}'], "its constructor refused env_kwargs (--env-kwargs) {\"weight\": 3}: "),
    (["--env-import", "no_such_module_zz9"], "could not import env module 'no_such_module_zz9' (--env-import "
                                             "no_such_module_zz9): ModuleNotFoundError: No module named"),
    (["--env", "no_such_module_zz9:MyRobot-v0"], "could not import env module 'no_such_module_zz9' (from env "
                                                 "no_such_module_zz9:MyRobot-v0): ModuleNotFoundError"),
]


def _with_env(args: list[str]) -> list[str]:
    return args if "--env" in args else ["--env", "MyRobot-v0", "--env-import", "my_robot_env", *args]


@pytest.mark.parametrize(("args", "message"), BAD_CONFIG)
def test_bad_config_input_is_one_clear_message(tmp_path, capsys, args, message):
    assert _train_cli(tmp_path / "run", *_with_env(args)) == 2
    shown = capsys.readouterr().err.strip()
    assert message in shown and "\n" not in shown, shown  # one line, in the CLI's error style
    flags = dict(zip(args[::2], args[1::2], strict=True))
    values = {"env": flags.get("--env", "MyRobot-v0"), "env_kwargs": flags.get("--env-kwargs"),
              "env_imports": (flags.get("--env-import", "my_robot_env"),)}
    with pytest.raises(ValueError) as err:
        TrainConfig(**values)
    assert message in str(err.value) and "\n" not in str(err.value)
    assert not (tmp_path / "run").exists()  # rejected before any work


@pytest.mark.parametrize(("args", "message"), BAD_ENV)
def test_bad_env_input_is_one_clear_line(tmp_path, capsys, args, message):
    assert _train_cli(tmp_path / "run", *_with_env(args)) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err, err
    assert not (tmp_path / "run").exists()  # rejected before any work


def test_a_module_that_fails_to_import_is_named_with_the_first_line(tmp_path, monkeypatch, capsys):
    module, _ = _fresh_module(tmp_path, monkeypatch, body="raise RuntimeError('no robot attached\\nsecond line')\n")
    assert _train_cli(tmp_path / "run", "--env", "MyRobot-v0", "--env-import", module) == 2
    err = capsys.readouterr().err.strip()
    assert f"could not import env module '{module}'" in err and "RuntimeError: no robot attached" in err
    assert "second line" not in err and "\n" not in err


def test_unknown_id_after_the_imports_lists_close_matches(tmp_path, capsys):
    assert _train_cli(tmp_path / "run", "--env", "MyRobt-v0", "--env-import", "my_robot_env") == 2
    err = capsys.readouterr().err.strip()
    assert "unknown env 'MyRobt-v0' (did you mean 'MyRobot-v0'?)" in err and "after importing my_robot_env" in err
    assert "--env-import MODULE" in err and "MODULE:ENV_ID" in err and "\n" not in err


def test_evaluate_in_a_fresh_process_reimports_the_recorded_module(tmp_path):
    run = train(TrainConfig(env="MyRobot-v0", env_imports=("my_robot_env",), env_kwargs={"mass": 2.0},
                            failure="paper", num_seeds=2, total_steps=256, num_steps=128, num_minibatches=2,
                            update_epochs=1, run_dir=str(tmp_path / "run"), progress=False, tensorboard=False))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(EXAMPLES)]), "SENSORPPO_THREADS": "1"}
    cmd = [sys.executable, "-m", "sensorppo.cli", "evaluate", str(run), "--episodes", "2"]
    # The record alone imports nothing: the refusal names the flag to add, and no episode is played.
    refused = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert refused.returncode == 2 and "--env-import my_robot_env" in refused.stderr, refused.stderr
    assert not (run / "eval.csv").exists()
    done = subprocess.run([*cmd, "--env-import", "my_robot_env"], env=env, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr
    table = pd.read_csv(run / "eval.csv")
    assert set(table.env) == {"MyRobot-v0"} and len(table) == 2 * 2 * 2  # 2 conditions x 2 seeds x 2 episodes
    # The record (config.json and model.pt) is what made it work: the same fresh process without it does not
    # know the env.
    probe = "from sensorppo.envs.pipeline import make_env; make_env('MyRobot-v0')"
    bare = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True, timeout=300)
    assert bare.returncode != 0 and "unknown env 'MyRobot-v0'" in bare.stderr, bare.stderr


def _spec(**train) -> dict:
    return {"name": "custom", "envs": ["MyRobot-v0"], "encoders": ["mlp"], "failures": ["none"], "seeds": [1],
            "total_steps": 256, "train": {"num_steps": 128, **train}}


def test_grid_spec_with_a_custom_env_validates(tmp_path):
    from sensorppo.grid.spec import expand_jobs, parse_spec

    jobs = expand_jobs(parse_spec(_spec(env_imports=["my_robot_env"], env_kwargs={"mass": 2.0})), tmp_path)
    made = [(list(j.config["env_imports"]), j.config["env_kwargs"]) for j in jobs]
    assert made == [(["my_robot_env"], {"mass": 2.0})]
    colon = parse_spec({**_spec(), "envs": ["my_robot_env:MyRobot-v0"]})
    assert expand_jobs(colon, tmp_path)[0].config["env"] == "my_robot_env:MyRobot-v0"


@pytest.mark.parametrize(("changes", "message"), [
    ({"train": {"env_imports": ["no_such_module_zz9"]}},
     "could not import env module 'no_such_module_zz9' ([train] env_imports = no_such_module_zz9): "
     "ModuleNotFoundError"),
    ({"envs": ["no_such_module_zz9:MyRobot-v0"]}, "could not import env module 'no_such_module_zz9'"),
    ({"envs": ["NotMyRobot-v0"], "train": {"env_imports": ["my_robot_env"]}},
     "unknown env 'NotMyRobot-v0' (did you mean 'MyRobot-v0'?)"),
    ({"train": {"env_imports": "my_robot_env"}}, "train.env_imports = 'my_robot_env' is not a list of module names"),
])
def test_grid_spec_with_a_bad_custom_env_fails_clearly(tmp_path, changes, message):
    from sensorppo.grid.spec import SpecError, expand_jobs, parse_spec

    with pytest.raises(SpecError) as err:
        expand_jobs(parse_spec({**_spec(), **changes}), tmp_path)
    assert message in str(err.value) and "\n" not in str(err.value), str(err.value)


def test_failure_command_takes_a_custom_env(capsys):
    assert main(["failure", "--env", "my_robot_env:MyRobot-v0", "--groups", "3"]) == 0
    assert json.loads(capsys.readouterr().out)["obs_dim"] == 6


def test_example_env_passes_gymnasiums_checker():
    import gymnasium as gym
    import my_robot_env  # docs/examples, on sys.path
    from gymnasium.utils.env_checker import check_env

    check_env(gym.make(my_robot_env.ENV_ID, mass=2.0).unwrapped, skip_render_check=True)
    assert len(my_robot_env.SENSORS) == gym.make(my_robot_env.ENV_ID).observation_space.shape[0]


def test_grid_job_in_a_worker_process_makes_the_custom_env(tmp_path, monkeypatch):
    from sensorppo.grid import GridArgs, read_record, run_grid

    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(ROOT), str(EXAMPLES)]))  # what the worker imports
    spec = tmp_path / "custom.toml"
    spec.write_text('envs = ["MyRobot-v0"]\nencoders = ["mlp"]\nfailures = ["none"]\nseeds = 1\n'
                    'total_steps = 128\n[train]\nnum_steps = 64\nnum_minibatches = 2\nupdate_epochs = 1\n'
                    'tensorboard = false\nenv_imports = ["my_robot_env"]\n[train.env_kwargs]\nmass = 3.0\n'
                    '[train.arch]\nhidden_size = 8\n[eval]\nepisodes = 1\nfailures = ["none"]\n')
    out = tmp_path / "grid"
    assert run_grid(GridArgs(spec=str(spec), out=str(out), report=False, poll=0.2)) == 0
    job = out / "MyRobot-v0/mlp/none/seeds-1-1"
    record = read_record(job)
    assert record["state"] == "done" and record["pid"] != os.getpid()  # trained and evaluated in a worker
    assert json.loads((job / "config.json").read_text())["env_kwargs"] == {"mass": 3.0}
    assert set(pd.read_csv(job / "eval.csv").env) == {"MyRobot-v0"}


def test_report_groups_one_env_however_it_was_named(tmp_path):
    # `my_robot_env:MyRobot-v0` and `--env-import my_robot_env --env MyRobot-v0` make the same env: one
    # report row; the same id with other constructor kwargs is another env.
    from sensorppo.analysis.report import collect_runs

    configs = {
        "a": {"env": "my_robot_env:MyRobot-v0"},
        "b": {"env": "MyRobot-v0", "env_imports": ["my_robot_env"]},
        "c": {"env": "MyRobot-v0", "env_imports": ["my_robot_env"], "env_kwargs": {"mass": 2.0}},
    }
    for name, cfg in configs.items():
        (tmp_path / name).mkdir()
        (tmp_path / name / "config.json").write_text(json.dumps({"encoder": "mlp", "failure": "none", **cfg}))
    envs = {rec.name: rec.env for rec in collect_runs(tmp_path)}
    assert envs == {"a": "MyRobot-v0", "b": "MyRobot-v0", "c": 'MyRobot-v0 {"mass": 2.0}'}

"""Training runs: resume equals straight, run-directory rules, clear errors, the CLI smoke run."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pandas as pd
import pytest
import torch

from sensorppo.checkpoint import load_checkpoint
from sensorppo.cli import main
from sensorppo.config import TrainConfig
from sensorppo.train import train


def _cfg(tmp_path, name="run", **kw):
    base = dict(env="Hopper-v4", encoder="mlp", failure="paper", seed=3, num_seeds=2, total_steps=1024,
                num_steps=256, num_minibatches=4, update_epochs=2, checkpoint_every=1,
                run_dir=str(tmp_path / name), progress=False, tensorboard=False)
    base.update(kw)
    return TrainConfig(**base)


@pytest.mark.parametrize("encoder", ["mlp", "gru"])
def test_resume_equals_straight(tmp_path, encoder):
    arch = dataclasses.replace(TrainConfig().arch, hidden_size=16, num_layers=1)
    straight = train(_cfg(tmp_path, "straight", encoder=encoder, arch=arch))
    cfg = _cfg(tmp_path, "resumed", encoder=encoder, arch=arch)
    train(cfg, max_iterations=2)
    assert json.loads((tmp_path / "resumed" / "status.json").read_text())["state"] == "stopped"
    train(dataclasses.replace(cfg, resume=True))
    a = load_checkpoint(straight / "model.pt")["agent"]
    b = load_checkpoint(tmp_path / "resumed" / "model.pt")["agent"]
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=1e-5, atol=1e-6)
    ma, mb = pd.read_csv(straight / "metrics.csv"), pd.read_csv(tmp_path / "resumed" / "metrics.csv")
    assert len(ma) == len(mb) == 8
    cols = ["global_step", "policy_loss", "value_loss", "approx_kl", "episodic_return"]
    np.testing.assert_allclose(ma[cols].to_numpy(), mb[cols].to_numpy(), rtol=1e-5, atol=1e-6)


def test_run_dir_holds_everything(tmp_path):
    run = train(_cfg(tmp_path, tensorboard=True, total_steps=512))
    for name in ("config.json", "status.json", "metrics.csv", "episodes.csv", "model.pt", "checkpoints/last.pt"):
        assert (run / name).exists(), name
    assert list((run / "tb").glob("events.out.tfevents.*"))
    m = pd.read_csv(run / "metrics.csv")
    assert set(m.seed) == {3, 4} and m.iteration.max() == 2
    assert json.loads((run / "status.json").read_text())["state"] == "done"
    assert TrainConfig.load(run / "config.json") == _cfg(tmp_path, tensorboard=True, total_steps=512)
    ckpt = load_checkpoint(run / "model.pt")
    assert ckpt["pipeline"]["obs_rms"]["mean"].shape == (2, 11)


def test_different_config_in_run_dir_is_rejected(tmp_path):
    train(_cfg(tmp_path, total_steps=256))
    with pytest.raises(ValueError, match="different config"):
        train(_cfg(tmp_path, total_steps=256, gamma=0.9))
    with pytest.raises(ValueError, match="already holds this run, finished"):  # nothing to resume: no --resume hint
        train(_cfg(tmp_path, total_steps=256))
    train(_cfg(tmp_path, total_steps=256, gamma=0.9, force=True))  # --force overwrites


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (dict(encoder="nope"), "known encoders: .*mlp"),
        (dict(env="NoSuchEnv-v9"), "unknown env"),
        (dict(p_fail=1.5), r"p_fail must be in \[0, 1\], got 1.5"),
        (dict(p_group_recover=-0.1), r"p_group_recover must be in \[0, 1\]"),
        (dict(groups=12), "12 groups but the observation has 11 features"),
        (dict(total_steps=100), "at least one rollout"),
        (dict(failure="sometimes"), "sometimes"),
    ],
)
def test_bad_input_rejected_before_work(tmp_path, kwargs, message):
    with pytest.raises(ValueError, match=message):
        train(_cfg(tmp_path, **kwargs))
    assert not (tmp_path / "run" / "metrics.csv").exists()


def test_non_finite_loss_stops_with_statistics(tmp_path, monkeypatch):
    import sensorppo.ppo.update as upd

    real = upd.ppo_loss

    def poisoned(*args, **kwargs):
        terms = real(*args, **kwargs)
        return dataclasses.replace(terms, loss=terms.loss * float("nan"))

    cfg = _cfg(tmp_path, total_steps=512)
    monkeypatch.setattr(upd, "ppo_loss", poisoned)
    with pytest.raises(upd.NonFiniteLossError, match="iteration 1, epoch 0"):
        train(cfg)
    status = json.loads((tmp_path / "run" / "status.json").read_text())
    assert status["state"] == "failed" and "NonFiniteLossError" in status["error"]


def test_cli_smoke(tmp_path, capsys):
    rc = main(["train", "--env", "Hopper-v4", "--encoder", "mlp", "--failure", "paper", "--num-seeds", "2",
               "--total-steps", "2048", "--num-steps", "1024", "--run-dir", str(tmp_path / "cli"),
               "--no-progress"])
    assert rc == 0
    assert "results in" in capsys.readouterr().out
    assert len(pd.read_csv(tmp_path / "cli" / "metrics.csv")) == 4
    assert main(["train", "--encoder", "nope", "--run-dir", str(tmp_path / "bad")]) == 2


def test_small_observation_without_failures_trains(tmp_path):
    # The `none` preset's 3 groups are irrelevant when nothing can fail, even with 2 features.
    from sensorppo.envs import PENDULUM_NO_VEL

    run = train(_cfg(tmp_path, env=PENDULUM_NO_VEL, failure="none", total_steps=256, num_steps=128,
                     num_minibatches=2, update_epochs=1, num_seeds=1))
    assert json.loads((run / "status.json").read_text())["state"] == "done"
    with pytest.raises(ValueError, match="3 groups but the observation has 2 features"):
        train(_cfg(tmp_path, name="paper", env=PENDULUM_NO_VEL, failure="paper", total_steps=256, num_steps=128))


def test_bootstrap_truncated_adds_the_discounted_value_of_the_final_observation(tmp_path):
    """Pendulum truncates at step 200: only that step's reward changes, by gamma * V(final observation)."""
    from sensorppo.envs.memory_tasks import register_memory_tasks
    from sensorppo.failure import get_preset
    from sensorppo.train import Trainer

    register_memory_tasks()
    finals = []
    buffers = {}
    for boot in (False, True):
        cfg = _cfg(tmp_path, f"boot{boot}", env="Pendulum-v1", failure="none", num_steps=256,
                   total_steps=256, bootstrap_truncated=boot)
        trainer = Trainer(cfg, tmp_path, get_preset("none"))
        step = trainer.pipeline.step

        def recording(actions, step=step):
            res = step(actions)
            if res.truncated.any():
                finals.append(torch.as_tensor(res.final_obs).clone())
            return res

        trainer.pipeline.step = recording
        trainer.rollout()
        buffers[boot] = trainer.buffer.rewards.clone()
        agent = trainer.agent
    diff = buffers[True] - buffers[False]
    changed = torch.nonzero(diff.abs() > 0)
    assert changed[:, 0].unique().tolist() == [199]  # the truncation step, both seeds
    with torch.no_grad():
        v, _ = agent.value(finals[-1].view(1, 2, 1, -1), {}, torch.zeros(1, 2, 1, dtype=torch.bool))
    torch.testing.assert_close(diff[199], 0.99 * v.view(2))


def test_cli_keeps_the_traceback_of_an_unexpected_error(tmp_path, monkeypatch):
    import sensorppo.train as train_module

    def broken(cfg, max_iterations=None, **kwargs):
        raise TypeError("deep inside training")

    monkeypatch.setattr(train_module, "train", broken)
    with pytest.raises(TypeError, match="deep inside training"):
        main(["train", "--run-dir", str(tmp_path / "x"), "--total-steps", "2048", "--no-progress"])
    monkeypatch.undo()  # bad input still gets one line and exit code 2
    assert main(["train", "--run-dir", str(tmp_path / "y"), "--encoder", "nope"]) == 2

"""Models kept along training (--keep-models-at): written at the right step, exact under resume, weights
only, and read back by evaluate/load/export with --at; a grid spec evaluates them."""

from __future__ import annotations

import dataclasses

import pandas as pd
import pytest
import torch

import sensorppo
from sensorppo.analysis.evaluate import evaluate_run
from sensorppo.checkpoint import RunFileMissing, kept_snapshots, load_checkpoint, load_run
from sensorppo.cli import main
from sensorppo.config import TrainConfig
from sensorppo.grid.spec import SpecError, expand_jobs, parse_spec
from sensorppo.train import train


def _cfg(tmp_path, name="run", **kw):
    base = dict(env="Hopper-v4", encoder="mlp", failure="paper", seed=3, num_seeds=2, total_steps=1280,
                num_steps=256, num_minibatches=4, update_epochs=1, checkpoint_every=1,
                run_dir=str(tmp_path / name), progress=False, tensorboard=False, keep_models_at=(300, 768))
    base.update(kw)
    return TrainConfig(**base)


def _same_agent(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key


def test_snapshot_is_the_model_at_the_first_iteration_reaching_its_step(tmp_path):
    run = train(_cfg(tmp_path))
    assert kept_snapshots(run) == [300, 768]
    # 300 is reached by the second rollout (512 steps), 768 exactly by the third.
    early = load_checkpoint(run / "snapshots" / "model-300.pt")
    assert early["global_step"] == 512 and early["iteration"] == 2
    assert load_checkpoint(run / "snapshots" / "model-768.pt")["global_step"] == 768
    # The same weights as a run stopped after two iterations.
    stopped = _cfg(tmp_path, "stopped")
    train(stopped, max_iterations=2)
    _same_agent(early["agent"], load_checkpoint(tmp_path / "stopped" / "checkpoints" / "last.pt")["agent"])


def test_models_are_weights_only(tmp_path):
    run = train(_cfg(tmp_path))
    for path in (run / "model.pt", run / "snapshots" / "model-768.pt"):
        data = load_checkpoint(path)
        assert "optimizer" not in data and "noise_gens" not in data, path
        assert {"agent", "pipeline", "config", "global_step"} <= data.keys()
    assert "optimizer" in load_checkpoint(run / "checkpoints" / "last.pt")
    assert (run / "model.pt").stat().st_size < 0.6 * (run / "checkpoints" / "last.pt").stat().st_size


def test_resume_rewrites_snapshots_exactly(tmp_path):
    straight = train(_cfg(tmp_path, "straight"))
    cfg = _cfg(tmp_path, "resumed")
    train(cfg, max_iterations=3)
    # As if killed after iteration 3's snapshot but before its checkpoint: the newest checkpoint is
    # iteration 2's (prev.pt), and the snapshot of iteration 3 is lost (or torn).
    ckpt = tmp_path / "resumed" / "checkpoints"
    (ckpt / "prev.pt").replace(ckpt / "last.pt")
    (tmp_path / "resumed" / "snapshots" / "model-768.pt").unlink()
    train(dataclasses.replace(cfg, resume=True))
    for step in (300, 768):
        _same_agent(load_checkpoint(straight / "snapshots" / f"model-{step}.pt")["agent"],
                    load_checkpoint(tmp_path / "resumed" / "snapshots" / f"model-{step}.pt")["agent"])


@pytest.mark.parametrize("steps, message", [((2000,), "total_steps"), ((768, 300), "increasing"),
                                            ((0,), "in \\[1"), ((300, 300), "once")])
def test_bad_snapshot_steps_are_named(tmp_path, steps, message):
    with pytest.raises(ValueError, match=message):
        _cfg(tmp_path, keep_models_at=steps)


def test_comma_separated_steps(tmp_path):
    assert _cfg(tmp_path, keep_models_at="300,768").keep_models_at == (300, 768)


def test_evaluate_load_and_export_at_a_step(tmp_path, capsys):
    run = train(_cfg(tmp_path))
    table = evaluate_run(run, ["none"], episodes=1, at=300)
    assert (run / "eval-at-300.csv").exists() and not (run / "eval.csv").exists()
    assert len(table) == 2
    assert load_run(run, at=300).global_step == 512
    policy = sensorppo.load(run, at=768)
    _same_agent({k: v for k, v in policy.agent.state_dict().items()},
                {k: v for k, v in sensorppo.load(run, at=768).agent.state_dict().items()})
    with pytest.raises(RunFileMissing, match="kept models at 300, 768"):
        load_run(run, at=400)
    assert main(["export", str(run), "--format", "torchscript", "--out", str(tmp_path / "p.pt"), "--at", "300"]) == 0
    assert main(["evaluate", str(run), "--at", "768", "--failure", "paper", "--episodes", "1"]) == 0
    out = capsys.readouterr().out
    assert "eval-at-768.csv" in out
    assert set(pd.read_csv(run / "eval-at-768.csv").eval_failure) == {"paper"}


def test_force_removes_snapshots_and_their_evaluations(tmp_path, capsys):
    run = train(_cfg(tmp_path))
    evaluate_run(run, ["none"], episodes=1, at=300)
    (run / "notes.md").write_text("mine")
    train(dataclasses.replace(_cfg(tmp_path), force=True, total_steps=512, keep_models_at=()))
    assert not (run / "snapshots").exists() and not (run / "eval-at-300.csv").exists()
    assert (run / "notes.md").read_text() == "mine"


def _spec(**eval_table):
    return {"name": "s", "envs": ["Hopper-v4"], "encoders": ["mlp", "gru"], "failures": ["none", "paper"],
            "seeds": 2, "total_steps": 1024, "order": "failure", "train": {"keep_models_at": [512], "num_steps": 256},
            "eval": {"episodes": 1, "sweep_availability": [0.9], "at_steps": [512], **eval_table}}


def test_grid_spec_orders_by_failure_and_carries_snapshot_evaluations(tmp_path):
    spec = parse_spec(_spec())
    jobs = expand_jobs(spec, tmp_path)
    assert [j.name.split("/")[2] for j in jobs] == ["none"] * 4 + ["paper"] * 4
    assert jobs[0].eval_at_steps == (512,) and jobs[0].eval_sweep == (0.9,)
    assert TrainConfig.from_dict(jobs[0].config).keep_models_at == (512,)
    with pytest.raises(SpecError, match="not kept"):
        parse_spec(_spec(at_steps=[256]))
    with pytest.raises(SpecError, match="order"):
        parse_spec({**_spec(), "order": "encoder"})

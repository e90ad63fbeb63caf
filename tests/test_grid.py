"""Experiment grids: spec validation, the three backends on tiny grids, fault isolation and resume.

Every training job here is tiny (Pendulum-v1, 64-step rollouts, hidden size 16, one eval episode) and
runs the real sensorppo.train.train / sensorppo.evaluate.evaluate_run.
"""

from __future__ import annotations

import csv
import importlib.util
import json
import os
import re
import warnings
from pathlib import Path

import pytest

from sensorppo.grid import GridArgs, SpecError, expand_jobs, load_spec, read_record, run_grid, with_overrides
from sensorppo.grid.jobs import FAIL_HOOK, KILL_HOOK, Job, classify
from sensorppo.grid.runner import plan_jobs
from sensorppo.grid.spec import parse_seeds, parse_set, parse_spec, seed_chunks

TINY = """
envs = ["Pendulum-v1"]
encoders = {encoders}
failures = {failures}
seeds = 1
total_steps = {total_steps}

[train]
num_steps = 64
num_minibatches = 2
update_epochs = 1
checkpoint_every = 1
tensorboard = false

[train.arch]
hidden_size = 16

[eval]
episodes = 1
failures = ["none"]
"""


def tiny_spec(tmp_path: Path, encoders=("mlp",), failures=("none",), total_steps=128, extra="") -> str:
    path = tmp_path / "tiny.toml"
    path.write_text(TINY.format(encoders=json.dumps(list(encoders)), failures=json.dumps(list(failures)),
                                total_steps=total_steps) + extra)
    return str(path)


def grid_args(spec: str, out: Path, **kw) -> GridArgs:
    kw.setdefault("report", False)
    kw.setdefault("poll", 0.2)
    return GridArgs(spec=spec, out=str(out), **kw)


def assert_job_done(out: Path, name: str) -> dict:
    run_dir = out / name
    record = read_record(run_dir)
    assert record["state"] == "done", record
    assert (run_dir / "model.pt").exists() and (run_dir / "eval.csv").exists()
    assert json.loads((run_dir / "status.json").read_text())["state"] == "done"
    with open(run_dir / "eval.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert rows and {r["eval_failure"] for r in rows} == {"none"}
    return record


# ---------------------------------------------------------------- spec parsing and validation


BASE = {"envs": ["Pendulum-v1"], "encoders": ["mlp"], "failures": ["none"], "seeds": 1}


@pytest.mark.parametrize(("change", "message"), [
    ({"epochs": 3}, "unknown key(s) ['epochs']; known top-level keys"),
    ({"train": {"learnin_rate": 1e-3}}, "unknown [train] key 'learnin_rate' (did you mean 'learning_rate'?)"),
    ({"train": {"arch": {"hiden_size": 8}}}, "unknown [train.arch] key 'hiden_size'"),
    ({"train": {"env": "Hopper-v4"}}, "cannot set 'env'"),
    ({"train": {"num_steps": "many"}}, "train.num_steps = 'many' is not int"),
    ({"eval": {"episode": 3}}, "unknown [eval] key(s) ['episode']"),
    ({"envs": []}, "axis envs is empty"),
    ({"encoders": []}, "axis encoders is empty"),
    ({"seeds": 0}, "axis seeds is empty"),
    ({"seeds": []}, "axis seeds is empty"),
])
def test_parse_spec_rejects_bad_keys_and_empty_axes(change, message):
    with pytest.raises(SpecError) as err:
        parse_spec({**BASE, **change}, source="t.toml")
    assert message in str(err.value)


@pytest.mark.parametrize(("change", "message"), [
    ({"envs": ["Hoper-v4"]}, "unknown env 'Hoper-v4' (did you mean 'Hopper-v4'?)"),
    ({"encoders": ["rnn"]}, "unknown encoder 'rnn'; known encoders:"),
    ({"failures": ["sometimes"]}, "unknown failure preset 'sometimes'; known presets: none, paper"),
    ({"eval": {"failures": ["never"]}}, "unknown eval failure preset 'never'"),
    ({"train": {"num_steps": 64, "num_minibatches": 3}, "total_steps": 128}, "divisible by num_minibatches"),
    ({"total_steps": 128}, "total_steps (128) must be at least one rollout"),
])
def test_expand_rejects_unknown_names_and_bad_configs(tmp_path, change, message):
    spec = parse_spec({**BASE, **change})
    with pytest.raises(SpecError) as err:
        expand_jobs(spec, tmp_path / "out")
    assert message in str(err.value)


def test_invalid_spec_fails_before_anything_runs(tmp_path, capsys):
    spec = tmp_path / "bad.toml"
    spec.write_text('envs = ["Pendulum-v1", "NoSuchEnv-v0"]\nencoders = ["mlp"]\nfailures = ["none"]\n'
                    "seeds = 1\n")
    out = tmp_path / "out"
    assert run_grid(grid_args(str(spec), out)) == 2
    assert "unknown env 'NoSuchEnv-v0'" in capsys.readouterr().err
    assert not out.exists()  # nothing was created, let alone run
    assert run_grid(grid_args(str(spec), out, envs=("Pendulum-v1",), set_=("lr=1",))) == 2
    assert "unknown [train] key 'lr'" in capsys.readouterr().err
    assert not out.exists()


def test_overrides_seeds_and_chunks(tmp_path):
    assert parse_seeds(3, start=5) == (5, 6, 7)
    assert parse_seeds("1-4") == (1, 2, 3, 4)
    assert parse_seeds("7,2,3") == (2, 3, 7)
    assert seed_chunks([1, 2, 3, 4, 5], 2) == [(1, 2), (3, 2), (5, 1)]
    assert seed_chunks([1, 2, 5, 6], 8) == [(1, 2), (5, 2)]  # a job trains a contiguous seed range
    assert parse_set("arch.hidden_size=32") == (["arch", "hidden_size"], 32)
    assert parse_set("train.failure_start=all_up") == (["failure_start"], "all_up")
    assert parse_set("anneal_lr=false") == (["anneal_lr"], False)

    spec = with_overrides(load_spec("smoke"), envs=["Pendulum-v1"], encoders=["mlp,gru"], seeds="1-3",
                          seeds_per_job=2, total_steps=256,
                          sets=["learning_rate=1e-4", "arch.hidden_size=32", "eval.episodes=3"])
    jobs = expand_jobs(spec, tmp_path)
    assert [j.name for j in jobs][:3] == ["Pendulum-v1/mlp/none/seeds-1-2", "Pendulum-v1/mlp/none/seeds-3-3",
                                          "Pendulum-v1/mlp/paper/seeds-1-2"]
    assert len(jobs) == 2 * 2 * 2
    cfg = jobs[0].config
    assert (cfg["seed"], cfg["num_seeds"], cfg["total_steps"]) == (1, 2, 256)
    assert cfg["learning_rate"] == 1e-4 and cfg["arch"]["hidden_size"] == 32 and cfg["num_steps"] == 256
    assert jobs[0].run_dir == str(tmp_path / "Pendulum-v1/mlp/none/seeds-1-2")
    assert jobs[0].eval_episodes == 3
    with pytest.raises(SpecError, match="expected key=value"):
        with_overrides(spec, sets=["learning_rate"])


def test_shipped_specs():
    smoke, paper, laptop = load_spec("smoke"), load_spec("paper"), load_spec("laptop")
    assert len(expand_jobs(smoke, "x")) == 4  # mlp and gru exist, so the smoke spec validates fully
    assert smoke.total_steps == 512 and smoke.train["num_steps"] == 256 and smoke.eval_episodes == 2
    paper_jobs = expand_jobs(paper, "x", check=False)  # some paper encoders may be optional extras
    assert len(paper_jobs) == 4 * 6 * 2
    assert paper.seeds == tuple(range(1, 9)) and {j.num_seeds for j in paper_jobs} == {8}
    assert paper.total_steps == 1_000_000 and paper.eval_episodes == 100
    assert paper.eval_failures == ("none", "paper")
    assert {j.config["num_steps"] for j in paper_jobs} == {2048}
    assert len(expand_jobs(laptop, "x", check=False)) == 6
    with pytest.raises(SpecError, match="neither a shipped spec"):
        load_spec("no-such-spec")


# ---------------------------------------------------------------- backends on tiny grids


def test_local_grid_isolates_failures_and_resumes_interrupted_jobs(tmp_path, monkeypatch, capsys):
    """One job raises, one is SIGKILLed mid-run; the other finishes. Reruns resume, never redo."""
    spec = tiny_spec(tmp_path, encoders=("mlp",), failures=("none", "paper", "fast-group"), total_steps=256)
    out = tmp_path / "grid"
    ok, bad, killed = (f"Pendulum-v1/mlp/{f}/seeds-1-1" for f in ("none", "paper", "fast-group"))
    monkeypatch.setenv(FAIL_HOOK, bad)
    monkeypatch.setenv(KILL_HOOK, killed)
    assert run_grid(grid_args(spec, out, workers=2)) == 1
    text = capsys.readouterr().out
    assert "1 done, 2 failed" in text and f"FAILED {bad}: RuntimeError: injected failure" in text
    assert_job_done(out, ok)
    rec_bad = read_record(out / bad)
    assert rec_bad["state"] == "failed" and "injected failure" in rec_bad["traceback"]
    rec_killed = read_record(out / killed)
    assert rec_killed["state"] == "failed" and rec_killed["signal"] == "SIGKILL"
    assert not (out / killed / "model.pt").exists()
    from sensorppo.checkpoint import load_checkpoint

    ckpt_step = load_checkpoint(out / killed / "checkpoints" / "last.pt")["global_step"]
    assert 64 <= ckpt_step < 256  # killed after its first checkpoint, before the end
    log = (out / "grid.log").read_text()
    assert f"done    {ok}" in log and f"failed  {killed}: killed by SIGKILL" in log

    monkeypatch.delenv(FAIL_HOOK)
    monkeypatch.delenv(KILL_HOOK)
    stamps = {p: p.stat().st_mtime_ns for p in (out / ok).rglob("*") if p.is_file() and p.suffix != ".lock"}

    # Rerun without --retry-failed: the failed jobs stay failed, the done job is skipped.
    assert run_grid(grid_args(spec, out)) == 1
    assert "0 done, 2 failed, 1 skipped" in capsys.readouterr().out
    assert read_record(out / killed)["attempts"] == 1

    # The grid process itself was killed mid-way: the job's record still says running.
    record = read_record(out / killed)
    (out / killed / "job.json").write_text(json.dumps({**record, "state": "running"}))
    assert classify(Job(killed, str(out / killed), {})) == "interrupted"
    assert run_grid(grid_args(spec, out)) == 1  # the injected failure is still failed
    assert "1 done, 1 failed, 1 skipped" in capsys.readouterr().out
    rec = assert_job_done(out, killed)
    assert rec["attempts"] == 2 and rec["resumed_from_step"] == ckpt_step
    assert load_checkpoint(out / killed / "model.pt")["global_step"] == 256
    # The second attempt trained only the iterations after the checkpoint.
    attempt2 = (out / killed / "job.log").read_text().split("=== attempt 2")[1]
    assert f"resume from step {rec['resumed_from_step']}" in attempt2
    iterations = [int(m) for m in re.findall(r"\[\s*(\d+)/4\]", attempt2)]
    assert iterations == list(range(rec["resumed_from_step"] // 64 + 1, 5))
    with open(out / killed / "metrics.csv", newline="") as f:
        assert [int(r["iteration"]) for r in csv.DictReader(f)] == [1, 2, 3, 4]

    # --retry-failed reruns the failed job; the finished job's files are untouched throughout.
    assert run_grid(grid_args(spec, out, retry_failed=True)) == 0
    assert "1 done, 0 failed, 2 skipped" in capsys.readouterr().out
    rec_bad = assert_job_done(out, bad)
    assert rec_bad["attempts"] == 2 and rec_bad["history"][-1]["state"] == "failed"
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    assert [classify(j) for j in expand_jobs(load_spec(spec), out)] == ["done"] * 3


@pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="ray is not installed")
def test_ray_backend_runs_grid_on_local_instance(tmp_path, monkeypatch):
    import ray

    assert not ray.is_initialized()
    monkeypatch.setenv("PYTHONPATH", os.environ.get("PYTHONPATH", ""))  # the backend may extend it
    out = tmp_path / "grid"
    spec = tiny_spec(tmp_path, encoders=("mlp",), failures=("none", "paper"))
    monkeypatch.setenv(FAIL_HOOK, "Pendulum-v1/mlp/paper/seeds-1-1")
    # No address: the backend starts a local instance, ray.init(num_cpus=2, include_dashboard=False).
    assert run_grid(grid_args(spec, out, backend="ray", workers=2)) == 1
    assert not ray.is_initialized()  # the instance it started is shut down
    record = assert_job_done(out, "Pendulum-v1/mlp/none/seeds-1-1")
    assert record["backend"] == "ray"
    failed = read_record(out / "Pendulum-v1/mlp/paper/seeds-1-1")
    assert failed["state"] == "failed" and failed["backend"] == "ray" and "injected" in failed["error"]


def test_slurm_backend_through_submitit_local_executor(tmp_path, monkeypatch):
    monkeypatch.setenv("PYTHONPATH", os.environ.get("PYTHONPATH", ""))  # the backend may extend it
    out = tmp_path / "grid"
    spec = tiny_spec(tmp_path, encoders=("mlp",), failures=("none",))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        code = run_grid(grid_args(spec, out, backend="slurm", slurm_cluster="local", slurm_time=10,
                                  report=True))
    assert code == 0
    record = assert_job_done(out, "Pendulum-v1/mlp/none/seeds-1-1")
    assert record["backend"] == "slurm" and record["pid"] != os.getpid()  # ran in a submitit subprocess
    assert any((out / "_submitit").iterdir())
    # The report runs at the end, or is skipped with a warning.
    assert (out / "report.html").exists() or any("report over" in str(w.message) for w in caught)
    # Rerun: nothing to do.
    assert run_grid(grid_args(spec, out, backend="slurm", slurm_cluster="local")) == 0
    assert read_record(out / "Pendulum-v1/mlp/none/seeds-1-1")["attempts"] == 1


def test_dry_run_lists_jobs_and_extrapolates(tmp_path, capsys):
    out = tmp_path / "grid"
    spec = tiny_spec(tmp_path, encoders=("mlp",), failures=("none", "paper"), total_steps=6400)
    assert run_grid(grid_args(spec, out, dry_run=True, workers=2)) == 0
    text = capsys.readouterr().out
    assert "pending     Pendulum-v1/mlp/none/seeds-1-1" in text and "Pendulum-v1/mlp/paper/seeds-1-1" in text
    assert "EXTRAPOLATED" in text
    hours = float(re.search(r"total ~([\d.,]+) core-hours", text).group(1).replace(",", ""))
    assert hours > 0
    assert not out.exists()
    assert plan_jobs(expand_jobs(load_spec(spec), out)).kinds == {
        "Pendulum-v1/mlp/none/seeds-1-1": "pending", "Pendulum-v1/mlp/paper/seeds-1-1": "pending"}

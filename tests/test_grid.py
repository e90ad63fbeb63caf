"""Experiment grids: spec validation, the three backends on tiny grids, fault isolation and resume, and
GPU flags (validation, per-process assignment, Ray/Slurm requests, the dry run's device) on CPU only.

Every training job here is tiny (Pendulum-v1, 64-step rollouts, hidden size 16, one eval episode) and
runs the real sensorppo.train.train / sensorppo.analysis.evaluate.evaluate_run.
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
    ({"seeds_per_job_by_encoder": 2}, "seeds_per_job_by_encoder must be a table of encoder = integer"),
    ({"seeds_per_job_by_encoder": {"gru": 0}}, "seeds_per_job_by_encoder.gru must be an integer >= 1"),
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
    ({"seeds_per_job_by_encoder": {"transfomer": 1}}, "unknown encoder 'transfomer'; known encoders:"),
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


def test_seeds_per_job_by_encoder_splits_only_that_encoder(tmp_path):
    by = parse_spec({**BASE, "encoders": ["mlp", "gru"], "seeds": 4, "seeds_per_job": 4,
                     "seeds_per_job_by_encoder": {"gru": 1}})
    names = [j.name for j in expand_jobs(by, tmp_path)]
    assert [n for n in names if "/mlp/" in n] == ["Pendulum-v1/mlp/none/seeds-1-4"]
    assert [n for n in names if "/gru/" in n] == [f"Pendulum-v1/gru/none/seeds-{s}-{s}" for s in range(1, 5)]
    cleared = with_overrides(by, seeds_per_job=4)  # --seeds-per-job sets one size for every encoder
    assert cleared.seeds_per_job_by_encoder == {}
    assert all(j.name.endswith("seeds-1-4") for j in expand_jobs(cleared, tmp_path))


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


# ---------------------------------------------------------------- devices and GPUs


def test_train_device_keys_validate_and_reach_every_job(tmp_path):
    spec = parse_spec({**BASE, "failures": ["none", "paper"], "total_steps": 128,
                       "train": {"num_steps": 64, "device": "cuda", "rollout_device": "cpu",
                                 "precision": "bf16"}})
    jobs = expand_jobs(spec, tmp_path / "out")
    assert len(jobs) == 2
    assert {(j.config["device"], j.config["rollout_device"], j.config["precision"]) for j in jobs} == {
        ("cuda", "cpu", "bf16")}
    jobs = expand_jobs(with_overrides(spec, sets=["device=cuda:1", "rollout_device=device"]), tmp_path / "o")
    assert {(j.config["device"], j.config["rollout_device"]) for j in jobs} == {("cuda:1", "device")}
    for train, message in [({"device": "gpu"}, "device must be cpu, cuda, cuda:N or auto, got 'gpu'"),
                           ({"rollout_device": "gpu"}, "rollout_device must be auto, cpu or device"),
                           ({"precision": "fp16"}, "train.precision = 'fp16' is not 'fp32' | 'bf16'"),
                           ({"device": 0}, "train.device = 0 is not str")]:
        with pytest.raises(SpecError) as err:
            expand_jobs(parse_spec({**BASE, "total_steps": 128, "train": {"num_steps": 64, **train}}), "x")
        assert message in str(err.value)


def test_resources_table_and_command_line_overrides(tmp_path):
    loaded = load_spec(tiny_spec(tmp_path, extra="\n[resources]\ncpus_per_job = 2\ngpus_per_job = 0.5\n"))
    assert (loaded.cpus_per_job, loaded.gpus_per_job) == (2, 0.5)
    spec = parse_spec({**BASE, "resources": {"cpus_per_job": 4, "gpus_per_job": 0.25}})
    assert (spec.cpus_per_job, spec.gpus_per_job) == (4, 0.25)
    assert (parse_spec(BASE).cpus_per_job, parse_spec(BASE).gpus_per_job) == (1, 0.0)
    over = with_overrides(spec, cpus_per_job=2, gpus_per_job=1)
    assert (over.cpus_per_job, over.gpus_per_job) == (2, 1.0)  # the command line wins
    assert with_overrides(spec).gpus_per_job == 0.25  # no flag: the spec's value stays
    for res, message in [({"gpus_per_job": -1}, "resources.gpus_per_job must be a number >= 0"),
                         ({"gpus_per_job": "two"}, "got 'two'"),
                         ({"gpus_per_job": True}, "got True"),
                         ({"gpus_per_job": float("nan")}, "got nan"),
                         ({"cpus_per_job": 0}, "resources.cpus_per_job must be an integer >= 1, got 0"),
                         ({"gpu_per_job": 1}, "unknown [resources] key(s) ['gpu_per_job']; known: cpus_per_job"),
                         (3, "[resources] must be a table")]:
        with pytest.raises(SpecError) as err:
            parse_spec({**BASE, "resources": res}, source="t.toml")
        assert message in str(err.value)
    with pytest.raises(SpecError, match=r"--gpus-per-job must be a number >= 0 .*got -0.5"):
        with_overrides(spec, gpus_per_job=-0.5)


@pytest.mark.parametrize(("kw", "message"), [
    ({"gpus": ("0,x",)}, "--gpus '0,x': 'x' is not a GPU id; expected a comma-separated list of GPU ids"),
    ({"gpus": ("0", "1;2")}, "--gpus '0,1;2': '1;2' is not a GPU id"),
    ({"gpus": ("",)}, "--gpus '' is empty"),
    ({"gpus": "0,,1"}, "'' is not a GPU id"),
    ({"gpus": "1,1"}, "--gpus '1,1' lists GPU 1 twice"),
    ({"gpus": ("0,1",), "backend": "ray"}, "--gpus '0,1' applies to the local backend only"),
    ({"gpus": ("0",), "backend": "slurm"}, "with --backend slurm use --gpus-per-job N"),
    ({"gpus_per_job": -1.0, "backend": "ray"}, "--gpus-per-job must be a number >= 0"),
    ({"gpus_per_job": "abc", "backend": "ray"}, "--gpus-per-job must be a number >= 0 (0: no GPU; 1: one GPU "
                                                "per job; 0.25: four jobs share a GPU on Ray), got 'abc'"),
    ({"gpus_per_job": float("inf"), "backend": "ray"}, "got inf"),
    ({"gpus_per_job": 0.5}, "--gpus-per-job 0.5 applies to the ray and slurm backends"),
    ({"gpus_per_job": 0.5, "backend": "slurm"}, "Slurm allocates whole GPUs"),
    ({"gpus_per_job": 1.5, "backend": "ray"}, "Ray takes fractions below 1 (0.5, 0.25: jobs share a GPU)"),
    ({"backend": "slurm", "set_": ("device=cuda",)}, "no GPU is requested from Slurm"),
    ({"gpus": "0,1", "set_": ("device=cuda:1",)}, "each job sees only the 1 GPU(s) its backend gave it"),
    ({"backend": "ray", "gpus_per_job": 2.0, "set_": ("device=cuda:2",)}, "as cuda:0..cuda:1"),
    ({"slurm_gres": "gpu:1"}, "--slurm-gres 'gpu:1': expected a Slurm GRES"),
])
def test_gpu_flags_are_validated_before_anything_runs(tmp_path, capsys, kw, message):
    out = tmp_path / "grid"
    assert run_grid(grid_args(tiny_spec(tmp_path), out, **kw)) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_gpu_flags_on_the_command_line(capsys):
    import tyro

    args = tyro.cli(GridArgs, args=["--gpus", "0,1", "--gpus-per-job", "0.25", "--slurm-gres", "gpu:1"])
    assert (args.gpus, args.gpus_per_job, args.slurm_gres) == (("0,1",), 0.25, "gpu:1")
    assert tyro.cli(GridArgs, args=["--gpus", "0", "1"]).gpus == ("0", "1")
    with pytest.raises(SystemExit) as exc:
        tyro.cli(GridArgs, args=["--gpus-per-job", "two"])
    assert exc.value.code == 2
    assert "--gpus-per-job" in capsys.readouterr().err


def test_gpu_slots_go_round_robin_and_refill_freed_gpus():
    from sensorppo.grid.gpus import GpuSlots, gres_gpu_count, parse_gpu_list

    assert parse_gpu_list("0, 2") == ("0", "2") and parse_gpu_list(("1", "GPU-8a1b-22")) == ("1", "GPU-8a1b-22")
    slots = GpuSlots(("0", "1"))
    assert [slots.acquire() for _ in range(3)] == ["0", "1", "0"]
    slots.release("1")
    assert slots.acquire() == "1"  # the GPU a finished job freed, not the next in turn
    slots.release("0")
    slots.release("0")
    assert [slots.acquire() for _ in range(2)] == ["0", "0"]
    assert (gres_gpu_count("gpu:a100:2"), gres_gpu_count("gpu"), gres_gpu_count("shard:1,gpu:3"),
            gres_gpu_count("shard:1")) == (2, 1, 3, None)


def test_local_backend_gives_each_job_process_one_gpu(tmp_path, monkeypatch, capsys):
    """3 jobs on 3 workers over GPUs 3,5: each process sees exactly one id; GPU 3 takes two jobs."""
    monkeypatch.delenv("CUDA_VISIBLE_DEVICES", raising=False)
    failures = ("none", "paper", "mixed")
    names = [f"Pendulum-v1/mlp/{f}/seeds-1-1" for f in failures]
    monkeypatch.setenv(FAIL_HOOK, ",".join(names))  # the jobs stop right after recording their start
    out = tmp_path / "grid"
    assert run_grid(grid_args(tiny_spec(tmp_path, failures=failures), out, workers=3, gpus=("3,5",))) == 1
    assert "up to 2 job(s) per GPU" in capsys.readouterr().out
    seen = [read_record(out / n)["cuda_visible_devices"] for n in names]
    assert seen == ["3", "5", "3"]  # queue order, round-robin
    assert "CUDA_VISIBLE_DEVICES" not in os.environ  # the grid process itself is left alone
    log = (out / "grid.log").read_text()
    assert all(f"{n} attempt 1" in log for n in names) and " gpu 3 (local)" in log and " gpu 5 (local)" in log
    assert json.loads((out / "grid.json").read_text())["gpus"] == ["3", "5"]


class _FakeRay:
    """Just enough of ``ray`` to see what RayBackend declares."""

    def __init__(self, gpus: float, initialized: bool):
        self.gpus, self.initialized, self.options, self.shut = gpus, initialized, None, False

    def is_initialized(self):
        return self.initialized

    def init(self, **kw):
        self.initialized = True

    def shutdown(self):
        self.shut = True

    def cluster_resources(self):
        return {"CPU": 2.0, "GPU": self.gpus} if self.gpus else {"CPU": 2.0}

    def remote(self, fn):
        fake = self

        class Remote:
            def options(self, **kw):
                fake.options = kw
                return self

        return Remote()


def test_ray_backend_declares_gpus_per_job(monkeypatch, capsys):
    import sys

    from sensorppo.grid.backends import RayBackend

    fake = _FakeRay(gpus=1.0, initialized=True)
    monkeypatch.setitem(sys.modules, "ray", fake)
    RayBackend(cpus_per_job=2, gpus_per_job=0.25)
    assert fake.options == {"num_cpus": 2, "num_gpus": 0.25, "max_retries": 2, "retry_exceptions": False}
    RayBackend()
    assert fake.options["num_gpus"] == 0.0  # default: no GPU
    fake = _FakeRay(gpus=0, initialized=False)  # a local instance on a machine without GPUs
    monkeypatch.setitem(sys.modules, "ray", fake)
    monkeypatch.setenv("PYTHONPATH", os.environ.get("PYTHONPATH", ""))
    with pytest.raises(RuntimeError, match=r"--gpus-per-job 0.5: the Ray cluster has 0 GPU\(s\)"):
        RayBackend(gpus_per_job=0.5)
    assert fake.shut  # the instance it started is shut down again
    fake = _FakeRay(gpus=0, initialized=False)  # a joined cluster may add GPU nodes later: a warning only
    monkeypatch.setitem(sys.modules, "ray", fake)
    RayBackend("auto", gpus_per_job=0.5)
    assert not fake.shut and fake.options["num_gpus"] == 0.5
    assert "the Ray cluster has 0 GPU(s), so no job could start until GPU nodes join" in capsys.readouterr().err


@pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="ray is not installed")
def test_ray_tasks_get_their_fraction_of_a_gpu(tmp_path, monkeypatch):
    """Ray with one declared GPU: two jobs at num_gpus=0.5 each run on it, CUDA_VISIBLE_DEVICES=0."""
    import ray

    monkeypatch.setenv("PYTHONPATH", os.environ.get("PYTHONPATH", ""))
    monkeypatch.delenv("CUDA_VISIBLE_DEVICES", raising=False)
    spec = tiny_spec(tmp_path, failures=("none", "paper"))
    names = [f"Pendulum-v1/mlp/{f}/seeds-1-1" for f in ("none", "paper")]
    monkeypatch.setenv(FAIL_HOOK, ",".join(names))
    ray.init(num_cpus=2, num_gpus=1, include_dashboard=False)  # a declared GPU; the jobs never touch it
    try:
        assert run_grid(grid_args(spec, tmp_path / "grid", backend="ray", gpus_per_job=0.5)) == 1
    finally:
        ray.shutdown()
    assert [read_record(tmp_path / "grid" / n)["cuda_visible_devices"] for n in names] == ["0", "0"]


def test_slurm_jobs_ask_for_gpus_and_cpus(tmp_path, monkeypatch):
    from sensorppo.grid.backends import SlurmBackend, slurm_parameters

    bin_dir = tmp_path / "bin"  # submitit's Slurm executor only checks that srun exists
    bin_dir.mkdir()
    (bin_dir / "srun").write_text("#!/bin/sh\nexit 1\n")
    (bin_dir / "srun").chmod(0o755)
    monkeypatch.setenv("PATH", f"{bin_dir}{os.pathsep}{os.environ['PATH']}")
    monkeypatch.setenv("PYTHONPATH", os.environ.get("PYTHONPATH", ""))

    def sbatch(**kw) -> list[str]:
        backend = SlurmBackend(tmp_path / "sub", cluster="slurm", partition="gpu", **kw)
        return backend.executor._executor._make_submission_file_text("true", "uid").splitlines()

    lines = sbatch(cpus_per_job=4, gpus_per_job=2)
    assert "#SBATCH --gpus-per-task=2" in lines and "#SBATCH --cpus-per-task=4" in lines
    assert "#SBATCH --partition=gpu" in lines and not any("--gres" in x for x in lines)
    lines = sbatch(gpus_per_job=1, gres="gpu:a100:1")  # the raw GRES replaces the GPU count
    assert "#SBATCH --gres=gpu:a100:1" in lines and not any("--gpus-per-task" in x for x in lines)
    lines = sbatch()
    assert not any(x.startswith(("#SBATCH --gpus", "#SBATCH --gres")) for x in lines)  # CPU jobs: no GPU
    assert slurm_parameters("local", gpus_per_job=1)["gpus_per_node"] == 1  # submitit's local executor
    with pytest.raises(ValueError, match="--gpus-per-job 0.5: Slurm allocates whole GPUs"):
        slurm_parameters(gpus_per_job=0.5)


def test_measure_device_follows_the_jobs():
    from sensorppo.grid.gpus import measure_device

    assert measure_device("cpu", 0.5, False, cuda_available=True).device == "cpu"
    on_gpu = measure_device("cuda", 0.25, False, cuda_available=True)
    assert (on_gpu.device, on_gpu.jobs_on_cuda, on_gpu.note) == ("cuda", True, None)
    stand_in = measure_device("cuda:0", 0, False, cuda_available=False)
    assert stand_in.device == "cpu" and stand_in.jobs_on_cuda and "NOT for the GPU" in stand_in.note
    assert measure_device("auto", 1, False, cuda_available=False).note  # auto with a GPU given trains on it
    assert measure_device("auto", 0, False, cuda_available=True).device == "cpu"  # Ray/Slurm without a GPU
    assert measure_device("auto", 0, True, cuda_available=True).device == "cuda"  # local: as this machine
    assert measure_device("auto", 0, True, cuda_available=False).note is None


def test_dry_run_says_when_cuda_jobs_were_measured_on_the_cpu(tmp_path, monkeypatch, capsys):
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    spec = tiny_spec(tmp_path, total_steps=6400)
    args = grid_args(spec, tmp_path / "grid", dry_run=True, backend="ray", gpus_per_job=0.25,
                     set_=("device=cuda",))
    assert run_grid(args) == 0
    text = capsys.readouterr().out
    assert "GPUs: 0.25 per job (Ray num_gpus); device cuda" in text
    assert "NOTE: the jobs train on CUDA (device = 'cuda') but this machine has no CUDA device" in text
    assert "the estimate below is for cpu (" in text and "NOT for the GPU" in text
    assert re.search(r"EXTRAPOLATED .* measured on cpu \(", text)
    assert "GPU-hours not estimated (0.25 GPU(s) per job, but the probe ran on the CPU)" in text
    assert float(re.search(r"total ~([\d.,]+) core-hours", text).group(1).replace(",", "")) > 0


def test_dry_run_measures_on_cuda_and_prints_gpu_hours(tmp_path, monkeypatch, capsys):
    import torch

    from sensorppo.grid import runner

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "get_device_name", lambda index=0: "Test GPU")
    measured = []

    def fake_measure(job, steps, device="cpu"):
        measured.append((job.config["device"], device))
        return 1000.0, 2000.0  # steps/s of the process, of the rollout alone

    monkeypatch.setattr(runner, "_measure", fake_measure)
    spec = tiny_spec(tmp_path, failures=("none", "paper"), total_steps=6400)
    args = grid_args(spec, tmp_path / "grid", dry_run=True, workers=4, gpus="0,1", set_=("device=cuda",))
    assert run_grid(args) == 0
    text = capsys.readouterr().out
    assert measured == [("cuda", "cuda")] and "NOTE" not in text
    assert re.search(r"EXTRAPOLATED .* measured on cuda:0 \(Test GPU\)", text)
    # 2 jobs x 6400 steps at 1000 steps/s + 2 x 200 eval steps at 2000 steps/s = 13 s per core; 4 workers
    # on 2 GPUs hold half a GPU each.
    hours = float(re.search(r"~([\d.]+) GPU-hours at 0.5 GPU\(s\) per job", text).group(1))
    assert hours == pytest.approx(13 * 0.5 / 3600, rel=0.01)
    core = float(re.search(r"total ~([\d.]+) core-hours", text).group(1))
    assert core == pytest.approx(13 / 3600, rel=0.01)
    measured.clear()
    assert run_grid(grid_args(spec, tmp_path / "grid", dry_run=True)) == 0  # device cpu: measured on cpu
    assert measured == [("cpu", "cpu")] and "GPU-hours" not in capsys.readouterr().out


def test_a_job_stays_done_when_its_weights_are_pruned(tmp_path, capsys):
    """Results committed without model.pt and checkpoints are skipped on rerun, not trained again."""
    import shutil

    spec = tiny_spec(tmp_path, encoders=("mlp",), failures=("none",), total_steps=128)
    out = tmp_path / "grid"
    assert run_grid(grid_args(spec, out)) == 0
    job = out / "Pendulum-v1/mlp/none/seeds-1-1"
    (job / "model.pt").unlink()
    shutil.rmtree(job / "checkpoints")
    capsys.readouterr()
    assert run_grid(grid_args(spec, out)) == 0
    assert "1 skipped" in capsys.readouterr().out
    assert not (job / "model.pt").exists()
    # Without its evaluation too it is not done and trains again: tests/test_grid_rundir.py.


def test_gpu_ids_index_into_an_inherited_cuda_visible_devices():
    from sensorppo.grid.gpus import GpuError, within_inherited_mask

    assert within_inherited_mask(("0", "1"), None) == ("0", "1")
    assert within_inherited_mask(("0", "1"), "4,5") == ("4", "5")  # a Slurm allocation of GPUs 4 and 5
    assert within_inherited_mask(("1",), "GPU-aaa,GPU-bbb") == ("GPU-bbb",)
    assert within_inherited_mask(("GPU-bbb",), "GPU-aaa,GPU-bbb") == ("GPU-bbb",)
    with pytest.raises(GpuError, match=r"GPU 2 does not exist under the inherited CUDA_VISIBLE_DEVICES=4,5"):
        within_inherited_mask(("2",), "4,5")
    with pytest.raises(GpuError, match="sees no GPU"):
        within_inherited_mask(("0",), "")


def test_local_jobs_inside_an_allocation_get_the_allocated_gpus(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "6,7")
    names = ["Pendulum-v1/mlp/none/seeds-1-1", "Pendulum-v1/mlp/paper/seeds-1-1"]
    monkeypatch.setenv(FAIL_HOOK, ",".join(names))
    out = tmp_path / "grid"
    run_grid(grid_args(tiny_spec(tmp_path, failures=("none", "paper")), out, workers=2, gpus=("0,1",)))
    assert [read_record(out / n)["cuda_visible_devices"] for n in names] == ["6", "7"]


def test_a_ray_task_without_a_gpu_refuses_a_cuda_job():
    from sensorppo.grid.gpus import GpuError, check_ray_task_gpus

    with pytest.raises(GpuError, match="num_gpus=0"):
        check_ray_task_gpus("cuda", {"CUDA_VISIBLE_DEVICES": ""})
    check_ray_task_gpus("cpu", {"CUDA_VISIBLE_DEVICES": ""})
    check_ray_task_gpus("cuda", {"CUDA_VISIBLE_DEVICES": "0"})
    check_ray_task_gpus("auto", {"CUDA_VISIBLE_DEVICES": ""})  # auto trains on the CPU there

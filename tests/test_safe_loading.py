"""Loading a run never runs code from it: every model and checkpoint is read with
``torch.load(weights_only=True)``, files of the earlier format 2 included, and a file asking for any other
type is refused with one line naming it (``--trust-checkpoint`` / ``trust=True`` is the explicit opt-in)."""

from __future__ import annotations

import dataclasses
import hashlib
import io
import shutil
import struct
from pathlib import Path

import numpy as np
import pytest
import torch

import sensorppo
from sensorppo.checkpoint import CheckpointError, load_checkpoint, load_run
from sensorppo.cli import main
from sensorppo.config import TrainConfig
from sensorppo.devices import to_cpu
from sensorppo.grid.jobs import Job, run_job
from sensorppo.train import train

_MAGIC, _HEADER = b"SENSORPPO-CKPT\n", struct.Struct("<IQ32s")


def write_format2(path: Path, payload: dict) -> None:
    """A checkpoint exactly as sensorppo wrote it before format 3: numpy values pickled as numpy objects."""
    buffer = io.BytesIO()
    torch.save({**to_cpu(payload), "format_version": 2}, buffer)
    body = buffer.getvalue()
    path.write_bytes(_MAGIC + _HEADER.pack(2, len(body), hashlib.sha256(body).digest()) + body)


def as_format2(path: Path) -> None:
    """Rewrite a checkpoint in format 2 (same content)."""
    write_format2(path, load_checkpoint(path))


def pickled_globals(path: Path) -> set[str]:
    body = path.read_bytes()[len(_MAGIC) + _HEADER.size:]
    return set(torch.serialization.get_unsafe_globals_in_checkpoint(io.BytesIO(body)))


class Payload:
    """Unpickling this object writes ``marker``: what a malicious model file would do."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return exec, (f"open({str(self.marker)!r}, 'w').write('ran')",)


def plant(path: Path, marker: Path) -> None:
    """Replace the checkpoint at ``path`` by a format-2 file with every real key plus the payload (its
    header and SHA-256 recomputed, as anyone can)."""
    write_format2(path, {**load_checkpoint(path), "note": Payload(marker)})


def _cfg(run_dir: Path, **kw) -> TrainConfig:
    base = dict(env="Hopper-v4", encoder="mlp", failure="paper", seed=1, num_seeds=2, total_steps=384,
                num_steps=128, num_minibatches=2, update_epochs=1, checkpoint_every=1, run_dir=str(run_dir),
                progress=False, tensorboard=False)
    base.update(kw)
    return TrainConfig(**base)


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> Path:
    return train(_cfg(tmp_path_factory.mktemp("safe") / "finished"))


@pytest.fixture(scope="module")
def unfinished(tmp_path_factory) -> Path:
    """Two of three iterations: checkpoints/last.pt (iteration 2) and prev.pt (iteration 1), no model.pt."""
    run = tmp_path_factory.mktemp("safe") / "unfinished"
    train(_cfg(run), max_iterations=2)
    return run


def _copy(run: Path, tmp_path: Path) -> Path:
    dst = tmp_path / run.name
    shutil.copytree(run, dst)
    return dst


# ---------------------------------------------------------------- formats


def test_new_files_need_nothing_beyond_torch_default_allow_list(finished):
    for name in ("model.pt", "checkpoints/last.pt"):
        assert pickled_globals(finished / name) == set(), name
    data = load_checkpoint(finished / "model.pt")
    assert data["format_version"] == 3
    assert isinstance(data["pipeline"]["obs_rms"]["mean"], np.ndarray)
    assert data["pipeline"]["obs_rms"]["mean"].dtype == np.float64
    assert isinstance(data["pipeline"]["envs"][0]["mujoco"], np.ndarray)


@pytest.mark.parametrize("env", ["Hopper-v4", "Pendulum-v1"])
def test_files_of_the_earlier_writer_load_without_opt_in(tmp_path, env):
    """Format 2 pickles numpy arrays, dtypes and (non-MuJoCo envs' attributes) numpy scalars."""
    run = train(_cfg(tmp_path / env, env=env, total_steps=128, num_steps=64))
    new = load_checkpoint(run / "checkpoints" / "last.pt")
    as_format2(run / "checkpoints" / "last.pt")
    found = pickled_globals(run / "checkpoints" / "last.pt")
    assert {"numpy.ndarray", "numpy.dtype", "numpy._core.multiarray._reconstruct"} <= found
    if env == "Pendulum-v1":
        assert "numpy._core.multiarray.scalar" in found
    old = load_checkpoint(run / "checkpoints" / "last.pt")
    assert old["format_version"] == 2
    for key in ("mean", "var", "count"):
        np.testing.assert_array_equal(old["pipeline"]["obs_rms"][key], new["pipeline"]["obs_rms"][key])
    assert old["pipeline"]["envs"][0] .keys() == new["pipeline"]["envs"][0].keys()


def test_resume_from_earlier_format_checkpoints_equals_the_straight_run(tmp_path, finished):
    run = tmp_path / "resumed"
    cfg = _cfg(run)
    train(cfg, max_iterations=2)
    for name in ("last.pt", "prev.pt"):
        as_format2(run / "checkpoints" / name)
    train(dataclasses.replace(cfg, resume=True))
    a, b = load_checkpoint(finished / "model.pt")["agent"], load_checkpoint(run / "model.pt")["agent"]
    for key in a:
        assert torch.equal(a[key], b[key]), key


def test_an_earlier_format_model_is_evaluated_and_loaded(tmp_path, finished):
    run = _copy(finished, tmp_path)
    as_format2(run / "model.pt")
    assert main(["evaluate", str(run), "--failure", "none", "--episodes", "1"]) == 0
    assert (run / "eval.csv").exists()
    policy = sensorppo.load(run)
    ref = sensorppo.load(finished)
    obs = np.zeros((1, policy.obs_dim))
    np.testing.assert_array_equal(policy.act(obs)[0], ref.act(obs)[0])


def test_a_checkpoint_without_a_key_names_it(tmp_path, finished):
    run = _copy(finished, tmp_path)
    data = load_checkpoint(run / "model.pt")
    del data["pipeline"]["obs_rms"]
    write_format2(run / "model.pt", data)
    with pytest.raises(CheckpointError, match=r"model.pt lacks the key 'pipeline.obs_rms'"):
        load_run(run)


# ---------------------------------------------------------------- malicious files


def _refused(capsys, marker: Path) -> str:
    err = capsys.readouterr().err
    assert not marker.exists(), "the payload ran"
    assert "builtins.exec" in err and "weights_only=True" in err, err
    assert len(err.strip().splitlines()) == 1, err
    return err


def test_a_malicious_model_runs_nothing(tmp_path, finished, capsys):
    run = _copy(finished, tmp_path)
    marker = tmp_path / "ran"
    plant(run / "model.pt", marker)
    assert main(["evaluate", str(run), "--failure", "none", "--episodes", "1"]) == 2
    _refused(capsys, marker)
    assert main(["export", str(run), "--format", "torchscript", "--out", str(tmp_path / "p.pt")]) == 2
    _refused(capsys, marker)
    assert main(["bound", "--run", str(run), "--episodes", "2", "--max-steps", "5"]) == 2
    _refused(capsys, marker)
    with pytest.raises(CheckpointError, match=r"asks for builtins.exec.*weights_only=True"):
        sensorppo.load(run)
    assert not marker.exists()
    # Not even the opt-in runs it: no path reads a checkpoint with the full unpickler.
    with pytest.raises(CheckpointError, match=r"asks for builtins.exec"):
        sensorppo.load(run, trust=True)
    assert not marker.exists()


def test_a_malicious_last_checkpoint_runs_nothing(tmp_path, unfinished, capsys):
    run = _copy(unfinished, tmp_path)
    marker = tmp_path / "ran"
    plant(run / "checkpoints" / "last.pt", marker)
    assert main(["evaluate", str(run), "--which", "last", "--failure", "none", "--episodes", "1"]) == 2
    _refused(capsys, marker)
    assert main(["export", str(run), "--which", "last", "--format", "torchscript", "--out",
                 str(tmp_path / "p.pt")]) == 2
    _refused(capsys, marker)
    assert main(["bound", "--run", str(run), "--which", "last", "--episodes", "2", "--max-steps", "5"]) == 2
    _refused(capsys, marker)
    with pytest.raises(CheckpointError, match="asks for builtins.exec"):
        sensorppo.load(run, which="last")
    # Resume refuses last.pt and falls back to prev.pt, naming why; nothing runs.
    cfg = _cfg(run)
    train(dataclasses.replace(cfg, resume=True), max_iterations=1)
    err = capsys.readouterr().err
    assert "asks for builtins.exec" in err and "falling back to" in err and not marker.exists()
    # With both checkpoints planted, resume is one refusal naming both files (the refused last.pt was
    # kept as prev.pt by the checkpoint written after the fallback).
    plant(run / "checkpoints" / "last.pt", marker)
    assert "builtins.exec" in pickled_globals(run / "checkpoints" / "prev.pt")
    flags = ["--env", "Hopper-v4", "--seed", "1", "--num-seeds", "2", "--total-steps", "384", "--num-steps", "128",
             "--num-minibatches", "2", "--update-epochs", "1", "--checkpoint-every", "1", "--no-progress",
             "--no-tensorboard"]
    assert main(["train", "--run-dir", str(run), "--resume", *flags]) == 2
    err = capsys.readouterr().err
    assert "no usable checkpoint" in err and err.count("builtins.exec") == 2 and not marker.exists()


def test_a_grid_job_on_a_malicious_checkpoint_runs_nothing(tmp_path, unfinished):
    run = _copy(unfinished, tmp_path)
    marker = tmp_path / "ran"
    for name in ("last.pt", "prev.pt"):
        plant(run / "checkpoints" / name, marker)
    cfg = dataclasses.replace(TrainConfig.load(run / "config.json"), run_dir=str(run))
    job = Job(name="Hopper-v4/mlp/paper/seeds-1-2", run_dir=str(run), config=cfg.to_dict(), eval_episodes=1,
              eval_failures=("none",))
    record = run_job(job)
    assert record["state"] == "failed" and "builtins.exec" in record["error"]
    assert not marker.exists()

"""A run directory from someone else is data, never code: each attack a shared run directory could carry.

Every test plants what an attacker would ship in a run (or grid, or report) directory and checks that the
victim's command refuses it with one line and that nothing outside the directory changed: no write through
a planted link, no module imported because a record names it, no local file read because a record names
it, no forged numpy value built, no allocation sized by a file, no torn row kept as a number.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import io
import json
import os
import shutil
import struct
import subprocess
import sys
import uuid
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from sensorppo.analysis.evaluate import evaluate_run
from sensorppo.checkpoint import CheckpointError, load_checkpoint, load_run, save_checkpoint
from sensorppo.cli import main
from sensorppo.config import TrainConfig
from sensorppo.deploy.info import format_info, run_info
from sensorppo.devices import to_cpu
from sensorppo.rundir import RunDirError, publish
from sensorppo.train import train
from sensorppo.util import atomic_write_text

# Looked up by name so that this file also runs against a version without them (to show each attack there).
EnvImportRefused = getattr(importlib.import_module("sensorppo.envs.custom"), "EnvImportRefused", ValueError)
UnsafePathError = getattr(importlib.import_module("sensorppo.util"), "UnsafePathError", OSError)
remove_stale_staging = getattr(importlib.import_module("sensorppo.rundir.records"), "remove_stale_staging", None)

_MAGIC, _HEADER = b"SENSORPPO-CKPT\n", struct.Struct("<IQ32s")
ROOT = Path(__file__).resolve().parents[1]


def _cfg(run_dir: Path, **kw) -> TrainConfig:
    base = dict(env="Pendulum-v1", encoder="mlp", failure="paper", seed=1, num_seeds=1, total_steps=128,
                num_steps=64, num_minibatches=2, update_epochs=1, run_dir=str(run_dir), progress=False,
                tensorboard=False)
    return TrainConfig(**{**base, **kw})


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> Path:
    """A finished, evaluated run to copy into each test."""
    run = train(_cfg(tmp_path_factory.mktemp("hostile") / "run"))
    evaluate_run(run, ["none"], episodes=1)
    return run


@pytest.fixture
def run(tmp_path, finished) -> Path:
    shutil.copytree(finished, tmp_path / "run", symlinks=True)
    return tmp_path / "run"


@pytest.fixture
def victim(tmp_path) -> Path:
    path = tmp_path / "home" / ".bashrc"
    path.parent.mkdir()
    path.write_text("# the victim's own file\n")
    return path


def _same(victim: Path) -> bool:
    return victim.read_text() == "# the victim's own file\n"


# ------------------------------------------------------------------ writes never follow a planted link


@pytest.mark.parametrize("name", ["eval.csv.tmp", "eval.csv", "eval.csv.1234.tmp"])
def test_evaluate_never_writes_through_a_planted_link(run, victim, name):
    (run / name).unlink(missing_ok=True)
    os.symlink(victim, run / name)
    with pytest.raises(RunDirError, match="symbolic links"):
        evaluate_run(run, ["none"], episodes=1)
    assert _same(victim)


def test_a_link_to_a_missing_path_creates_nothing(run, tmp_path):
    target = tmp_path / "site-packages" / "evil.pth"  # would run at the next Python start
    target.parent.mkdir()
    os.symlink(target, run / "eval.csv.tmp")
    assert main(["evaluate", str(run), "--failure", "none", "--episodes", "1"]) == 2
    assert not target.exists()


def test_a_linked_lock_is_never_truncated(run, victim):
    (run / ".sensorppo.lock").unlink(missing_ok=True)
    os.symlink(victim, run / ".sensorppo.lock")
    cfg = dataclasses.replace(load_run(run).config, run_dir=str(run), resume=True, progress=False)
    with pytest.raises(RunDirError, match=r"\.sensorppo\.lock"):
        train(cfg)
    with pytest.raises(RunDirError):
        evaluate_run(run, ["none"], episodes=1)
    assert _same(victim)


def test_a_linked_checkpoints_folder_does_not_replace_another_runs_checkpoint(tmp_path, finished):
    other = tmp_path / "other"
    shutil.copytree(finished, other)
    before = (other / "checkpoints" / "last.pt").read_bytes()
    run = tmp_path / "run"
    shutil.copytree(finished, run)
    shutil.rmtree(run / "checkpoints")
    os.symlink(other / "checkpoints", run / "checkpoints")
    cfg = _cfg(run, total_steps=192, resume=True)
    with pytest.raises(RunDirError, match="checkpoints"):
        train(cfg)
    with pytest.raises(RunDirError, match="checkpoints"):
        train(dataclasses.replace(cfg, resume=False, force=True))
    assert (other / "checkpoints" / "last.pt").read_bytes() == before


def test_force_refuses_a_directory_with_links(run, victim):
    os.symlink(victim, run / "metrics.csv.tmp")
    with pytest.raises(RunDirError, match="symbolic links"):
        train(_cfg(run, force=True))
    assert _same(victim) and (run / "model.pt").exists()


def test_atomic_write_refuses_a_linked_target_or_folder(tmp_path, victim):
    os.symlink(victim, tmp_path / "status.json")
    with pytest.raises(UnsafePathError):
        atomic_write_text(tmp_path / "status.json", "{}")
    os.symlink(victim.parent, tmp_path / "linked")
    with pytest.raises(UnsafePathError):
        atomic_write_text(tmp_path / "linked" / "x.json", "{}")
    assert _same(victim) and not (victim.parent / "x.json").exists()


def test_a_grid_directory_with_linked_logs_is_refused(tmp_path, victim):
    spec = tmp_path / "spec.toml"
    spec.write_text('name = "g"\nenvs = ["Pendulum-v1"]\nencoders = ["mlp"]\nfailures = ["none"]\nseeds = 1\n'
                    'total_steps = 64\n[train]\nnum_steps = 64\nnum_minibatches = 2\nupdate_epochs = 1\n'
                    '[eval]\nepisodes = 1\n')
    out = tmp_path / "grid"
    out.mkdir()
    os.symlink(victim, out / "grid.log")
    from sensorppo.grid.cli import GridArgs, run_grid

    assert run_grid(GridArgs(spec=str(spec), out=str(out), workers=1)) == 2
    assert _same(victim)


def test_one_job_with_a_linked_log_is_reported_and_the_grid_goes_on(tmp_path, victim, capsys):
    spec = tmp_path / "spec.toml"
    spec.write_text('name = "g"\nenvs = ["Pendulum-v1"]\nencoders = ["mlp"]\nfailures = ["none", "paper"]\n'
                    'seeds = 1\ntotal_steps = 64\n[train]\nnum_steps = 64\nnum_minibatches = 2\n'
                    'update_epochs = 1\ntensorboard = false\n[eval]\nepisodes = 1\n')
    out = tmp_path / "grid"
    bad = out / "Pendulum-v1" / "mlp" / "paper" / "seeds-1-1"
    bad.mkdir(parents=True)
    os.symlink(victim, bad / "job.log")
    (out / "Pendulum-v1" / "mlp" / "none").mkdir(parents=True)
    damaged_json = out / "Pendulum-v1" / "mlp" / "none" / "seeds-1-1"
    damaged_json.mkdir()
    (damaged_json / "job.json").write_text("[1, 2, 3]")
    from sensorppo.grid.cli import GridArgs, run_grid

    assert run_grid(GridArgs(spec=str(spec), out=str(out), workers=1)) == 1
    text = capsys.readouterr().out
    assert "damaged" in text and "job.log" in text and "job.json" in text
    assert _same(victim)


def test_report_never_moves_its_figures_into_a_linked_folder(tmp_path):
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    target = tmp_path / "report"
    target.mkdir()
    os.symlink(elsewhere, target / "figures")

    def build(staging: Path) -> None:
        (staging / "figures").mkdir()
        (staging / "figures" / "a.png").write_bytes(b"png")

    with pytest.raises(UnsafePathError):
        publish(target, ["figures"], build)
    assert list(elsewhere.iterdir()) == []


def test_a_killed_reports_staging_directories_are_cleaned(tmp_path):
    import socket

    stale = tmp_path / f".staging-{socket.gethostname()}-999999999-abc"
    stale.mkdir()
    (stale / ".sensorppo-staging").write_text("")  # what publish writes first
    (stale / "report.md").write_text("half")
    unmarked = tmp_path / f".staging-{socket.gethostname()}-999999998-xyz"  # same shape, not sensorppo's
    unmarked.mkdir()
    (unmarked / "notes.md").write_text("mine")
    live = tmp_path / f".staging-{socket.gethostname()}-{os.getpid()}-def"
    live.mkdir()
    foreign = tmp_path / ".staging-notes"
    foreign.mkdir()
    assert remove_stale_staging is not None
    assert remove_stale_staging(tmp_path) == [stale.name]
    assert live.exists() and foreign.exists() and not stale.exists()
    assert (unmarked / "notes.md").read_text() == "mine"


# ------------------------------------------------------------------ a record never chooses what to import or read


def _marker_module(tmp_path: Path, monkeypatch) -> tuple[str, Path]:
    """A module on sys.path whose import writes a marker file (what a shipped .py would do)."""
    name = f"evil_{uuid.uuid4().hex[:8]}"
    marker = tmp_path / f"{name}.ran"
    (tmp_path / f"{name}.py").write_text(f"open({str(marker)!r}, 'w').write('imported')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    return name, marker


def _with_config(run: Path, **changes) -> None:
    """Rewrite the run's records (model.pt and config.json) with ``changes``, as an attacker can."""
    data = load_checkpoint(run / "model.pt")
    data["config"] = {**data["config"], **changes}
    save_checkpoint(run / "model.pt", {k: v for k, v in data.items() if k != "format_version"})
    (run / "config.json").write_text(json.dumps(data["config"]))


@pytest.mark.parametrize("how", ["env_imports", "module_colon"])
def test_a_record_never_makes_evaluate_import_a_module(run, tmp_path, monkeypatch, how):
    name, marker = _marker_module(tmp_path, monkeypatch)
    change = {"env_imports": [name]} if how == "env_imports" else {"env": f"{name}:Pendulum-v1"}
    _with_config(run, **change)
    with pytest.raises(EnvImportRefused, match=f"--env-import {name}"):
        evaluate_run(run, ["none"], episodes=1)
    assert not marker.exists() and name not in sys.modules
    import sensorppo

    with pytest.raises(EnvImportRefused):
        sensorppo.load(run).make_env()
    assert main(["evaluate", str(run), "--failure", "none", "--episodes", "1"]) == 2
    assert not marker.exists()


def test_a_record_never_makes_bound_import_a_module(run, tmp_path, monkeypatch, capsys):
    name, marker = _marker_module(tmp_path, monkeypatch)
    _with_config(run, env_imports=[name])
    assert main(["bound", "--run", str(run), "--episodes", "2"]) == 2
    assert f"--env-import {name}" in capsys.readouterr().err
    assert not marker.exists()


def test_a_record_naming_a_condition_file_reads_nothing(run, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "x.toml").write_text("this is not toml [[[")  # read, it would fail with a parse error
    data = load_checkpoint(run / "model.pt")
    data["config"] = {**data["config"], "failure": "x.toml"}
    data["config"].pop("failure_file", None)
    save_checkpoint(run / "model.pt", {k: v for k, v in data.items() if k != "format_version"})
    with pytest.raises(CheckpointError, match="holds no failure_file content"):
        load_run(run)


@pytest.mark.parametrize("failure", ["x; touch pwned.toml", "paper\x1b]52;c;aGk=\x07", "$(id).toml"])
def test_condition_names_from_a_record_are_checked_like_input(run, failure):
    data = load_checkpoint(run / "model.pt")
    data["config"] = {**data["config"], "failure": failure}
    save_checkpoint(run / "model.pt", {k: v for k, v in data.items() if k != "format_version"})
    with pytest.raises(CheckpointError, match="characters a condition name never has"):
        load_run(run)


def test_evaluate_refuses_a_checkpoint_whose_config_differs_from_config_json(run):
    shown = json.loads((run / "config.json").read_text())
    (run / "config.json").write_text(json.dumps({**shown, "encoder": "gru"}))
    with pytest.raises(CheckpointError, match="describe different runs"):
        load_run(run)


# ------------------------------------------------------------------ checkpoints: numpy values and allocation


def _format2(path: Path, payload: dict) -> None:
    buffer = io.BytesIO()
    torch.save({**to_cpu(payload), "format_version": 2}, buffer)
    body = buffer.getvalue()
    path.write_bytes(_MAGIC + _HEADER.pack(2, len(body), hashlib.sha256(body).digest()) + body)


def _load_in_subprocess(path: Path) -> subprocess.CompletedProcess:
    """Load in a child: a forged dtype crashed the interpreter (SIGSEGV) before, which a test cannot catch."""
    code = ("import sys\nfrom sensorppo.checkpoint import load_checkpoint, CheckpointError\n"
            f"try:\n    load_checkpoint({str(path)!r})\nexcept CheckpointError as e:\n    print('REFUSED', e)\n"
            "    sys.exit(3)\nprint('LOADED')\n")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)


def _patched_pickle(path: Path, old: bytes, new: bytes) -> None:
    """Replace ``old`` by ``new`` (same length) in the pickle of a format-2 file, header recomputed."""
    import zipfile

    raw = path.read_bytes()
    src = zipfile.ZipFile(io.BytesIO(raw[len(_MAGIC) + _HEADER.size:]))
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_STORED) as dst:
        for info in src.infolist():
            data = src.read(info)
            if info.filename.endswith("data.pkl"):
                assert old in data
                data = data.replace(old, new)
            dst.writestr(info, data)
    body = out.getvalue()
    path.write_bytes(_MAGIC + _HEADER.pack(2, len(body), hashlib.sha256(body).digest()) + body)


class _ObjectDtype:
    def __reduce__(self):
        return np.dtype, ("O8", False, True)  # an object dtype, built without its class's BUILD


class _FloatWithHiddenObject:
    def __reduce__(self):  # a float64 dtype whose state adds a field of that object dtype
        return np.dtype, ("f8", False, True), (3, "|", None, ("x",), {"x": (_ObjectDtype(), 0)}, 8, 1, 0x3F)


class _ForgedArray:
    def __reduce__(self):
        from numpy._core.multiarray import _reconstruct

        return _reconstruct, (np.ndarray, (0,), b"b"), (1, (2,), _FloatWithHiddenObject(), False, b"A" * 16)


def test_a_float_dtype_given_a_hidden_object_field_is_refused(tmp_path, finished):
    """What an attacker writes by hand: allowed names only (numpy.dtype, _reconstruct), whose states make a
    float dtype carry an object field over raw bytes: read, those bytes are dereferenced as pointers."""
    path = tmp_path / "last.pt"
    payload = load_checkpoint(finished / "checkpoints" / "last.pt")
    _format2(path, {**payload, "forged": _ForgedArray()})
    done = _load_in_subprocess(path)
    assert done.returncode == 3 and "REFUSED" in done.stdout, (done.returncode, done.stdout, done.stderr)


def test_a_dtype_forged_with_a_hidden_object_field_is_refused(tmp_path, finished):
    """Raw bytes read as an object field are pointers: reading them crashed the interpreter before."""
    path = tmp_path / "last.pt"
    payload = load_checkpoint(finished / "checkpoints" / "last.pt")
    value = np.full(2, 0x4141414141414141, dtype=[("a", "f8"), ("zz", "i8")])
    _format2(path, {**payload, "forged": value})
    _patched_pickle(path, b"X\x02\x00\x00\x00i8", b"X\x02\x00\x00\x00O8")  # the field's dtype: i8 -> object
    done = _load_in_subprocess(path)
    assert done.returncode == 3 and "REFUSED" in done.stdout, (done.returncode, done.stdout, done.stderr)


@pytest.mark.parametrize("value", [
    np.array([object(), 1], dtype=object),  # an object array
    np.zeros(2, dtype=[("a", "f8"), ("b", "O")]),  # a structured dtype with an object field
    np.zeros(2, dtype=[("a", "f8"), ("b", "i8")]),  # any structured dtype
], ids=["object", "object-field", "structured"])
def test_earlier_formats_admit_plain_numeric_arrays_only(tmp_path, finished, value):
    path = tmp_path / "last.pt"
    payload = load_checkpoint(finished / "checkpoints" / "last.pt")
    _format2(path, {**payload, "forged": value})
    done = _load_in_subprocess(path)
    assert done.returncode == 3 and "REFUSED" in done.stdout, (done.returncode, done.stdout, done.stderr)


def test_a_forged_array_shape_is_checked_against_its_bytes(tmp_path, finished):
    path = tmp_path / "last.pt"
    payload = load_checkpoint(finished / "checkpoints" / "last.pt")
    _format2(path, {**payload, "forged": np.zeros(4, dtype="f8")})
    raw = path.read_bytes()
    # The pickle stores the shape as a tuple of ints: make it claim 2**40 elements for 32 bytes.
    body = raw[len(_MAGIC) + _HEADER.size:]
    import zipfile

    src = zipfile.ZipFile(io.BytesIO(body))
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_STORED) as dst:
        for info in src.infolist():
            data = src.read(info)
            if info.filename.endswith("data.pkl"):
                # K\x04 (BININT1 4) is the shape (4,) of the forged array: claim (2**40,) instead.
                i = data.rfind(b"K\x04\x85")
                assert i > 0
                data = data[:i] + b"\x8a\x06" + (2**40).to_bytes(6, "little") + data[i + 2:]
            dst.writestr(info, data)
    body = out.getvalue()
    path.write_bytes(_MAGIC + _HEADER.pack(2, len(body), hashlib.sha256(body).digest()) + body)
    done = _load_in_subprocess(path)
    assert done.returncode == 3 and "REFUSED" in done.stdout, (done.stdout, done.stderr)


class _Huge:
    def __reduce__(self):
        return bytearray, (3 * 2**30,)  # 3 GiB asked for by a 200 KB file


def test_a_small_file_cannot_ask_for_gigabytes(tmp_path, finished):
    data = load_checkpoint(finished / "model.pt")
    buffer = io.BytesIO()
    torch.save({**{k: v for k, v in data.items() if k != "format_version"}, "format_version": 3,
                "blob": _Huge()}, buffer)
    body = buffer.getvalue()
    path = tmp_path / "model.pt"
    path.write_bytes(_MAGIC + _HEADER.pack(3, len(body), hashlib.sha256(body).digest()) + body)
    assert path.stat().st_size < 2**20
    done = _load_in_subprocess(path)
    assert done.returncode == 3 and "builtins.bytearray" in done.stdout, (done.stdout, done.stderr)


def test_file_size_is_bounded_before_reading(tmp_path, finished, monkeypatch):
    from sensorppo.rundir import safe_pickle

    monkeypatch.setattr(safe_pickle, "MAX_FILE_BYTES", 1000)
    with pytest.raises(CheckpointError, match="over the bound"):
        load_checkpoint(finished / "model.pt")


def test_an_empty_model_is_one_line(run):
    (run / "model.pt").write_bytes(b"")
    with pytest.raises(CheckpointError, match="is empty"):
        load_run(run)


@pytest.mark.parametrize("change", ["nan-var", "negative-var", "no-var", "wrong-shape", "nan-weight"])
def test_statistics_and_weights_are_checked(run, change):
    data = load_checkpoint(run / "model.pt")
    obs = data["pipeline"]["obs_rms"]
    if change == "nan-var":
        obs["var"][0, 0] = np.nan
    elif change == "negative-var":
        obs["var"][0, 0] = -1.0
    elif change == "no-var":
        del obs["var"]
    elif change == "wrong-shape":
        obs["mean"] = obs["mean"][:, :1]
    else:
        key = next(k for k, v in data["agent"].items() if v.is_floating_point())
        data["agent"][key].view(-1)[0] = float("nan")
    save_checkpoint(run / "model.pt", {k: v for k, v in data.items() if k != "format_version"})
    with pytest.raises(CheckpointError):
        load_run(run)


# ------------------------------------------------------------------ records: bounds, torn rows, terminal output


def test_a_huge_seed_count_in_config_json_is_refused_at_once(run):
    shown = json.loads((run / "config.json").read_text())
    (run / "config.json").write_text(json.dumps({**shown, "num_seeds": 10**9}))
    with pytest.raises(RunDirError, match="num_seeds"):
        run_info(run)


def test_a_deeply_nested_config_json_is_one_line(run):
    (run / "config.json").write_text("[" * 200_000 + "]" * 200_000)
    with pytest.raises(RunDirError, match="nested too deeply"):
        run_info(run)


def test_info_never_prints_terminal_escapes(run):
    status = json.loads((run / "status.json").read_text())
    status["error"] = "boom \x1b]52;c;cm0gLXJmIH4=\x07 and \x1b[2J"
    (run / "status.json").write_text(json.dumps(status))
    text = format_info(run_info(run))
    assert "\x1b" not in text and "\x07" not in text and "boom" in text


@pytest.mark.parametrize("damage", ["short-row", "no-column"])
def test_info_names_a_damaged_csv(run, damage):
    path = run / "eval.csv"
    lines = path.read_text().splitlines()
    if damage == "short-row":
        lines[1] = ",".join(lines[1].split(",")[:3])
    else:
        lines = [",".join(c for c in lines[0].split(",") if c != "seed")] + lines[1:]
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(RunDirError, match="eval.csv"):
        run_info(run)


def test_a_torn_eval_row_is_damage_and_is_never_rewritten(run):
    path = run / "eval.csv"
    text = path.read_text()
    last = text.rstrip("\n").split("\n")[-1].split(",")
    # The last row cut inside its return ("-1234.5" -> "-1"), with no newline: what a killed write leaves.
    torn = text[: text.rstrip("\n").rfind(last[6])] + last[6][:2]
    path.write_text(torn)
    with pytest.warns(RuntimeWarning, match="does not end with a newline"):
        evaluate_run(run, ["paper"], episodes=1)
    assert path.read_text() == torn
    assert len(list(run.glob("eval.csv.new-*"))) == 1


def test_evaluate_keeps_each_finished_condition_when_killed(run, monkeypatch):
    import sensorppo.analysis.evaluate as ev

    real, calls = ev.run_episodes, []

    def dies_on_the_second_condition(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt  # as a SIGINT/SIGTERM would
        return real(*args, **kwargs)

    monkeypatch.setattr(ev, "run_episodes", dies_on_the_second_condition)
    with pytest.raises(KeyboardInterrupt):
        evaluate_run(run, ["paper", "paper+hold"], episodes=1)
    saved = pd.read_csv(run / "eval.csv")
    assert set(saved.eval_failure) == {"none", "paper"}  # the first condition is on disk


def test_report_markdown_shows_html_from_run_files_as_text():
    from sensorppo.analysis.report.render import Block, render_markdown

    evil = '<img src=x onerror="alert(1)"> \x1b[2J'
    md = render_markdown([Block("p", f"error: {evil}"), Block("table", pd.DataFrame({"error": [evil]}))], Path("."))
    assert "<img" not in md and "&lt;img" in md and "\x1b" not in md

"""The command line's rough edges: one-line errors with exit status 2 (tyro's parse errors included),
config differences shown key by key, the report on a directory without runs and on runs missing an
evaluation, usage lines and defaults in --help, counts in the right number, a closed pipe, the
not-finished hint and the --trust-checkpoint help."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from sensorppo.cli import COMMANDS, main
from sensorppo.config import TrainConfig

ROOT = Path(__file__).resolve().parents[1]
BOX = re.compile("[╭╮╰╯│─]")


def _help(capsys, args: list[str]) -> str:
    with pytest.raises(SystemExit) as exit_:
        main([*args, "--help"])
    assert exit_.value.code in (0, None)
    return capsys.readouterr().out


# ---------------------------------------------------------------- 1. one-line errors, exit status 2


@pytest.mark.parametrize(("args", "says"), [
    (["evaluate"], "missing required argument RUN_DIR"),
    (["evaluate", "run", "--bogus"], "unrecognized argument: --bogus"),
    (["evaluate", "run", "--episods", "3"], "--episods (did you mean --episodes?)"),
    (["evaluate", "run", "--episodes", "abc"], "--episodes expects an integer, got 'abc'"),
    (["grid", "--backend", "nope"], "--backend: invalid choice 'nope'; choose from local, ray, slurm"),
    (["train", "--total-steps"], "--total-steps expects a value"),
    (["train", "--reward-clip", "-1"], "reward_clip (--reward-clip) must be"),
    (["info"], "missing required argument RUN_DIR"),
    (["report"], "missing required argument DIR"),
    (["grid", "--workers", "0"], "--workers must be >= 1, got 0"),
    (["failure", "--fault", "bogus"], "--fault: invalid choice 'bogus'"),
])
def test_every_usage_error_is_one_line_in_the_projects_style(capsys, args, says):
    assert main(args) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith(f"sensorppo {args[0]}: error: "), lines[0]
    assert says in lines[0] and not BOX.search(lines[0])


def test_an_unknown_command_is_one_line_too(capsys):
    assert main(["trian"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("sensorppo: error: unknown command 'trian'; commands: train,") and "\n" not in err


def test_the_console_exits_with_status_2_on_a_parse_error():
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.run([sys.executable, "-m", "sensorppo.cli", "evaluate", "run", "--bogus"], env=env,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and not BOX.search(proc.stderr), proc.stderr


def test_help_is_tyros_as_before(capsys):
    text = _help(capsys, ["evaluate"])
    assert text.startswith("usage: sensorppo evaluate") and "show this help message" in text and "--episodes" in text


# ---------------------------------------------------------------- 2. a config mismatch names only what differs


def test_a_config_mismatch_lists_only_the_keys_that_differ(tmp_path, capsys):
    from sensorppo.rundir.training import prepare_training

    run = tmp_path / "run"
    prepare_training(TrainConfig(env="Pendulum-v1", total_steps=256, num_steps=64, num_minibatches=2,
                                 run_dir=str(run)))
    assert main(["train", "--env", "Pendulum-v1", "--total-steps", "512", "--num-steps", "64", "--num-minibatches",
                 "2", "--gamma", "0.9", "--hidden-size", "32", "--run-dir", str(run), "--resume"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err, err
    differ = err.split("stored → given: ")[1].split(");")[0]
    assert differ.split("; ") == ["arch.hidden_size: 128 → 32", "gamma: 0.99 → 0.9", "total_steps: 256 → 512"], err
    assert "learning_rate" not in err and "'env'" not in err  # the rest of the config is not printed


# ---------------------------------------------------------------- 3-4. the report


def _write_run(run_dir: Path, encoder: str, failure: str, evaluated: tuple[str, ...], env: str = "Hopper-v4") -> None:
    run_dir.mkdir(parents=True)
    cfg = TrainConfig(env=env, encoder=encoder, failure=failure, seed=1, num_seeds=2, total_steps=256,
                      num_steps=64, num_minibatches=4, run_dir=str(run_dir))
    (run_dir / "config.json").write_text(json.dumps(cfg.to_dict()))
    (run_dir / "status.json").write_text(json.dumps({"state": "done", "global_step": 256, "iteration": 4,
                                                     "num_iterations": 4}))
    rng = np.random.default_rng(len(str(run_dir)))
    rows = [{"env": env, "encoder": encoder, "train_failure": failure, "eval_failure": ev, "seed": s,
             "episode": ep, "return": 100 + rng.normal(0, 10), "length": 1000}
            for ev in evaluated for s in cfg.seeds for ep in range(5)]
    if rows:
        pd.DataFrame(rows).to_csv(run_dir / "eval.csv", index=False)


def test_report_on_a_directory_without_runs_is_a_one_line_error(tmp_path, capsys):
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "readme.txt").write_text("no runs here")
    assert main(["report", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and err.startswith("sensorppo report: error: ")
    assert str(tmp_path) in err and "holds no run directories" in err and "config.json" in err
    assert not (tmp_path / "report.md").exists() and not (tmp_path / "report.html").exists()
    missing = tmp_path / "nowhere"
    assert main(["report", str(missing)]) == 2
    assert "is not a directory" in capsys.readouterr().err and not missing.exists()


def test_report_says_which_run_lacks_which_evaluation_and_how_to_produce_it(tmp_path):
    from sensorppo.analysis.report import write_report

    _write_run(tmp_path / "mlp-none", "mlp", "none", ("none",))           # lacks paper
    _write_run(tmp_path / "mlp-paper", "mlp", "paper", ())                # lacks paper (no eval.csv)
    _write_run(tmp_path / "gru-paper", "gru", "paper", ("paper",))        # no gru run trained under none
    _write_run(tmp_path / "lstm-none", "lstm", "none", ("none", "paper"))  # complete
    write_report(tmp_path, n_resamples=20)
    md = (tmp_path / "report.md").read_text()
    section = md.split("## Retention (partial / full)")[1].split("\n## ")[0]
    assert f"sensorppo evaluate {tmp_path / 'mlp-none'} --failure paper" in section
    assert f"sensorppo evaluate {tmp_path / 'mlp-paper'} --failure paper" in section
    assert "| mlp-none | Hopper-v4 | mlp | none | evaluation under paper |" in section
    assert "| mlp-paper | Hopper-v4 | mlp | paper | evaluation under paper |" in section
    assert "a run trained under none" in section and "sensorppo train --env Hopper-v4 --encoder gru" in section
    assert "lstm-none" not in section.split("Method:")[0].split("| run |")[1]  # nothing missing there
    assert "2 finished runs lack the evaluations retention needs" in section
    assert "1 env x encoder lacks a run trained under none" in section


def test_report_with_every_evaluation_lists_nothing_missing(tmp_path):
    from sensorppo.analysis.report import collect_runs
    from sensorppo.analysis.report.missing import missing_evaluations

    _write_run(tmp_path / "mlp-none", "mlp", "none", ("none", "paper"))
    _write_run(tmp_path / "mlp-paper", "mlp", "paper", ("paper",))
    assert missing_evaluations(collect_runs(tmp_path)).empty


# ---------------------------------------------------------------- 5. usage lines and defaults in --help


HELPS = [[c] for c in COMMANDS] + [["failure", "--fit", "log.csv"]]


@pytest.mark.parametrize("args", HELPS, ids=lambda a: " ".join(a))
def test_usage_names_its_arguments_and_no_empty_default_is_printed(capsys, args):
    text = _help(capsys, args)
    usage = text.splitlines()[0]
    assert usage.startswith(f"usage: sensorppo {args[0]}"), usage
    # A positional shows by its name (RUN_DIR), never by its type; an option's value may (--env STR).
    bare = [t for t in re.sub(r"\[[^\]]*\]", "", usage).split()[3:] if t.isupper() and t != "OPTIONS"]
    assert not {"STR", "INT", "FLOAT", "PATH"} & set(bare), usage
    assert "(default: )" not in text


def test_positionals_are_named(capsys):
    assert _help(capsys, ["evaluate"]).splitlines()[0].endswith(" RUN_DIR")
    assert " DIR " in _help(capsys, ["report"]).splitlines()[0] + " "
    assert "RUN_DIR" in _help(capsys, ["info"]).splitlines()[0]
    assert "RUN_DIR" in _help(capsys, ["export"]).splitlines()[0]
    assert "(optional)" in _help(capsys, ["evaluate"])  # --failure, --sweep-availability: empty defaults


# ---------------------------------------------------------------- 6. one seed, several seeds


def test_counts_take_the_right_number():
    from sensorppo.util import counted

    assert (counted(1, "seed"), counted(0, "seed"), counted(4, "seed")) == ("1 seed", "0 seeds", "4 seeds")
    assert counted(1, "run directory", "run directories") == "1 run directory"
    assert counted(2_000, "episode") == "2,000 episodes"


def test_a_one_seed_run_says_one_seed(tmp_path, capsys):
    from sensorppo.runlog import RunLogger

    for seeds, says in (([3], "(1 seed)"), ([3, 4], "(all 2 seeds)")):
        (tmp_path / str(len(seeds))).mkdir()
        logger = RunLogger(tmp_path / str(len(seeds)), seeds, 1000, tensorboard=False, progress=True)
        logger._print_progress(1, 10, 100, [])
        logger.close()
        err = capsys.readouterr().err
        assert says in err and "1 seeds" not in err, err


def test_train_names_only_the_files_it_wrote(tmp_path, capsys):
    args = ["train", "--env", "Hopper-v4", "--encoder", "mlp", "--total-steps", "256", "--num-steps", "128",
            "--num-minibatches", "2", "--update-epochs", "1", "--no-progress"]
    assert main([*args, "--no-tensorboard", "--run-dir", str(tmp_path / "quiet")]) == 0
    said = capsys.readouterr().out.strip().splitlines()[-1]
    assert said.endswith("(config.json, metrics.csv, episodes.csv, model.pt)"), said
    assert main([*args, "--run-dir", str(tmp_path / "tb")]) == 0
    assert "episodes.csv, tb/, model.pt)" in capsys.readouterr().out


def test_no_message_writes_a_count_before_a_fixed_plural():
    # f-strings such as f"{n} seeds" print "1 seeds"; counted(n, "seed") gets both right.
    pattern = re.compile(r"\{(len\([^)]*\)|n_\w+|\w*num_seeds\w*|\w*\[['\"]num_seeds['\"]\]|dropped)(:[^}]*)?\} "
                         r"(seeds|jobs|envs|encoders|failures|runs|episodes)\b")
    found = [f"{p.relative_to(ROOT)}:{i}" for p in (ROOT / "sensorppo").rglob("*.py")
             for i, line in enumerate(p.read_text().splitlines(), 1) if pattern.search(line)]
    assert not found, found


# ---------------------------------------------------------------- 7. output piped into head


def _fake_run(run_dir: Path) -> Path:
    run_dir.mkdir(parents=True)
    cfg = TrainConfig(env="Hopper-v4", seed=1, num_seeds=2, total_steps=256, num_steps=64, num_minibatches=4,
                      run_dir=str(run_dir))
    (run_dir / "config.json").write_text(json.dumps(cfg.to_dict()))
    (run_dir / "status.json").write_text(json.dumps({"state": "running", "global_step": 128, "iteration": 2}))
    return run_dir


@pytest.mark.parametrize("args", [["info", "{run}", "--json"], ["info", "{run}"], ["--help"], ["report", "--help"]])
def test_a_closed_pipe_ends_the_command_quietly(tmp_path, args):
    run = _fake_run(tmp_path / "run")
    read, write = os.pipe()
    os.close(read)  # the reader is gone before the first line is written (`| head -0`, or head already done)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    try:
        proc = subprocess.run([sys.executable, "-m", "sensorppo.cli", *[a.format(run=run) for a in args]],
                              env=env, stdout=write, stderr=subprocess.PIPE, text=True, timeout=120)
    finally:
        os.close(write)
    assert "Traceback" not in proc.stderr and "BrokenPipeError" not in proc.stderr, proc.stderr
    assert proc.returncode == 141, proc.stderr  # 128 + SIGPIPE, as a shell tool ends


def test_head_reads_the_first_line_without_a_traceback(tmp_path):
    run = _fake_run(tmp_path / "run")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cmd = f"{sys.executable} -m sensorppo.cli info {run} --json | head -1"
    proc = subprocess.run(["bash", "-c", cmd], env=env, capture_output=True, text=True, timeout=120)
    assert proc.stdout.strip() == "{" and "Traceback" not in proc.stderr, proc.stderr


# ---------------------------------------------------------------- 8. the not-finished hint


def test_the_cli_says_which_last_as_a_flag(tmp_path, capsys):
    from sensorppo.checkpoint import load_run

    run = _fake_run(tmp_path / "run")
    assert main(["evaluate", str(run), "--episodes", "1"]) == 2
    err = capsys.readouterr().err
    assert "--which last" in err and "which=" not in err, err
    with pytest.raises(FileNotFoundError, match=r"which='last'"):  # Python callers get the keyword
        load_run(run)


# ---------------------------------------------------------------- 11. --trust-checkpoint says what it does


def _flag_help(text: str, flag: str) -> str:
    """The help text of ``flag``: from its line to the next flag's."""
    cleaned = re.sub(r"[│╭╮╰╯─]", " ", text)
    start = cleaned.index(flag)
    rest = cleaned[start + len(flag):]
    nxt = re.search(r"\n\s+--[a-z]", rest)
    return " ".join((rest[: nxt.start()] if nxt else rest).split())


def test_trust_checkpoint_help_never_claims_to_run_code(capsys):
    with_flag = []
    for args in HELPS:
        text = _help(capsys, args)
        if "--trust-checkpoint" in text:
            with_flag.append(args[0])
            said = _flag_help(text, "--trust-checkpoint").lower()
            assert "weights_only=true" in said.replace(" ", ""), (args, said)
            for claim in ("full unpickler", "runs any code", "whose origin you trust"):
                assert claim not in said, (args, said)
    assert {"train", "evaluate", "grid", "bound", "export"} <= set(with_flag)


def test_docs_do_not_say_the_flag_uses_the_full_unpickler():
    for path in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        text = " ".join(path.read_text().split())
        for claim in ("with the full unpickler, which runs", "needs the full unpickler (it runs"):
            assert claim not in text, (path, claim)

"""The ``sensorppo`` command: train, evaluate, report, grid, bound, failure.

Each subcommand is one dataclass parsed by tyro, so every setting is a documented flag
(``sensorppo train --help``). Bad input is reported in one line naming what was wrong, with exit code 2.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import tyro

from sensorppo.failure.settings import FailureSettings
from sensorppo.util import configure_threads

USAGE = """usage: sensorppo COMMAND [OPTIONS]

commands:
  train      train K seeds of PPO on one env/encoder/failure condition (writes a run directory)
  evaluate   deterministic evaluation of a run under failure conditions (writes RUN_DIR/eval.csv)
  report     collect every run under DIR into report.md / report.html with figures and claim checks
  grid       run an experiment grid (local process pool, Ray or Slurm), resumable
  bound      the robustness bound (Theorem 5.1) from constants or from a trained run
  failure    print a failure preset's closed forms (pi_x, effective rates, mixing times)

`sensorppo COMMAND --help` lists every option of a command.
"""


@dataclass(frozen=True)
class EvaluateArgs:
    """Evaluate a trained run: policy-mean actions, frozen training statistics."""

    run_dir: Annotated[str, tyro.conf.Positional]
    """The run directory to evaluate."""
    failure: tuple[str, ...] = ("none", "paper")
    """Failure conditions to evaluate under (presets), e.g. --failure none paper fast-group."""
    episodes: int = 100
    """Episodes per seed and condition."""
    eval_seed: int = 1_000_000
    """Base of the evaluation seeds (training seed s is evaluated on eval_seed + s)."""
    which: str = "final"
    """final (model.pt) or last (latest checkpoint, for unfinished runs)."""
    device: str = "cpu"
    """Where the policy runs: cpu, cuda, cuda:N or auto (CUDA when present); MuJoCo stays on the CPU."""


@dataclass(frozen=True)
class ReportArgs:
    """Write report.md, report.html and figures/ for every run under DIR."""

    dir: Annotated[str, tyro.conf.Positional]
    """Directory holding run directories (searched recursively)."""
    n_resamples: int = 2000
    """Bootstrap resamples of every interval in the report (at 2,000 a bound's Monte Carlo error is about
    1.5% of the interval's width; docs/statistics.md)."""


@dataclass(frozen=True)
class FailureArgs:
    """Print the closed forms of a failure preset (with optional overrides)."""

    settings: Annotated[FailureSettings, tyro.conf.arg(name="")] = FailureSettings()
    obs_dim: int = 11
    """Observation size, for the exact mixing time (Hopper-v4: 11)."""


def _train(args: list[str]) -> int:
    from sensorppo.config import TrainConfig
    from sensorppo.train import train

    cfg = tyro.cli(TrainConfig, args=args, prog="sensorppo train")
    run_dir = train(cfg)
    print(f"results in {Path(run_dir).resolve()}  (config.json, metrics.csv, episodes.csv, tb/, model.pt)")
    return 0


def _evaluate(args: list[str]) -> int:
    from sensorppo.analysis.evaluate import evaluate_run, summarize

    a = tyro.cli(EvaluateArgs, args=args, prog="sensorppo evaluate")
    table = evaluate_run(a.run_dir, list(a.failure), episodes=a.episodes, eval_seed=a.eval_seed, which=a.which,
                         device=a.device)
    print(summarize(table).to_string(index=False))
    print(f"per-episode returns in {(Path(a.run_dir) / 'eval.csv').resolve()}")
    return 0


def _report(args: list[str]) -> int:
    from sensorppo.analysis.report import write_report

    a = tyro.cli(ReportArgs, args=args, prog="sensorppo report")
    path = write_report(Path(a.dir), n_resamples=a.n_resamples)
    print(f"report: {Path(path).resolve()}")
    return 0


def _grid(args: list[str]) -> int:
    from sensorppo.grid.cli import GridArgs, run_grid

    return run_grid(tyro.cli(GridArgs, args=args, prog="sensorppo grid"))


def _bound(args: list[str]) -> int:
    from sensorppo.bound.cli import BoundArgs, main_bound

    return main_bound(tyro.cli(BoundArgs, args=args, prog="sensorppo bound"))


def _failure(args: list[str]) -> int:
    import json

    a = tyro.cli(FailureArgs, args=args, prog="sensorppo failure")
    print(json.dumps(a.settings.resolve().describe(a.obs_dim), indent=2, default=str))
    return 0


COMMANDS = {"train": _train, "evaluate": _evaluate, "report": _report, "grid": _grid, "bound": _bound,
            "failure": _failure}


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``sensorppo`` console script."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(USAGE)
        return 0
    command, rest = argv[0], argv[1:]
    if command not in COMMANDS:
        print(f"sensorppo: unknown command {command!r}; commands: {', '.join(COMMANDS)}", file=sys.stderr)
        return 2
    from sensorppo.signals import RunStopped

    try:
        configure_threads()  # SENSORPPO_THREADS, default 1 (docs/training.md)
        return COMMANDS[command](rest)
    except RunStopped as err:  # SIGTERM/SIGINT: checkpointed; exit 128 + signal number
        print(f"sensorppo {command}: {err}", file=sys.stderr)
        return err.exit_code
    except (ValueError, FileNotFoundError) as err:
        # Bad input (rejected before work starts, naming what was wrong) is one line; anything else, a
        # TypeError deep in training say, is a bug and keeps its traceback.
        print(f"sensorppo {command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

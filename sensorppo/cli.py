"""The ``sensorppo`` command: train, evaluate, report, grid, bound, failure.

Each subcommand is one dataclass parsed by tyro, so every setting is a documented flag
(``sensorppo train --help``). Bad input is reported in one line naming what was wrong, with exit code 2.
"""

from __future__ import annotations

import functools
import os
import signal
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import tyro

from sensorppo.cli_parse import EMPTY_DEFAULT, UsageError, flag_given, parse

USAGE = """usage: sensorppo COMMAND [OPTIONS]

commands:
  train      train K seeds of PPO on one env/encoder/failure condition (writes a run directory)
  evaluate   deterministic evaluation of a run under failure conditions (writes RUN_DIR/eval.csv)
  report     collect every run under DIR into report.md / report.html with figures and claim checks
  grid       run an experiment grid (local process pool, Ray or Slurm), resumable
  bound      the robustness bound (Theorem 5.1) from constants or from a trained run
  failure    print a failure condition's closed forms (pi_x, effective rates, mixing times); --plot draws it;
             --fit LOG.csv fits the failure process to sensor logs and writes a condition file
  export     export one seed of a run as a standalone ONNX or TorchScript model (normalization baked in)
  info       what a run is: env, encoder, failure, seeds, progress, recent returns, evaluation, failed seeds

`sensorppo COMMAND --help` lists every option of a command.
"""


@dataclass(frozen=True)
class EvaluateArgs:
    """Evaluate a trained run: policy-mean actions, frozen training statistics."""

    run_dir: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="RUN_DIR")]
    """The run directory to evaluate."""
    failure: Annotated[tuple[str, ...], EMPTY_DEFAULT] = ()
    """Failure conditions to evaluate under: presets (none, paper, fast-individual, fast-group, mixed,
    slow-recovery, iid-dropout, flicker, velocity-only, position-only) or condition files (PATH.toml,
    PATH.json), optionally with modifiers: +hold, +noise, +drift, +sample (what a failed sensor reports),
    +hidden (mask hidden, for a run trained so), +unannounced (mask bits fed as all ones), e.g. --failure none
    paper paper+hold robot.toml+unannounced. Default: none paper, unless --sweep-availability or
    --fault-matrix is given (then only those). A condition already in eval.csv is extended by more
    --episodes and kept as it is by fewer (--replace replaces it)."""
    sweep_availability: Annotated[tuple[float, ...], EMPTY_DEFAULT] = ()
    """Also evaluate under the training condition's chains (paper for a run trained under none) with p_fail
    and p_group_fail rescaled to each stationary availability pi_x in (0, 1], e.g. --sweep-availability 1.0
    0.9 0.8 0.7 0.6 0.5; rows labelled CONDITION@LEVEL, the level in eval.csv's availability column."""
    fault_matrix: bool = False
    """Also evaluate under the training preset (paper for none) with each fault mode (zero, hold, noise,
    drift), the mask shown and +unannounced (+hidden for a run trained with the mask hidden)."""
    trace: bool = False
    """Save the first evaluation episode of the first seed under each condition (masks, raw and seen
    observations, actions, rewards) to RUN_DIR/traces/CONDITION.npz."""
    video: bool = False
    """Also write each traced episode as RUN_DIR/traces/CONDITION.gif (.mp4 with an FFmpeg backend) where
    MuJoCo renders offscreen (MUJOCO_GL=egl or osmesa); skipped with the reason otherwise. Implies --trace."""
    episodes: int = 100
    """Episodes per seed and condition. A condition eval.csv already holds with fewer episodes is extended
    (its episodes are played again and must match, then the new ones are added: the first ones stay as they
    are); fewer than it holds is an error without --replace (with --trace/--video its rows are kept)."""
    replace: bool = False
    """Replace the rows of the conditions asked for that eval.csv already holds (says how many) instead of
    extending them; needed to evaluate an existing condition with fewer episodes or other settings."""
    quiet: bool = False
    """No progress line on stderr (it is shown only where stderr is a terminal)."""
    eval_seed: int = 1_000_000
    """Base of the evaluation seeds (training seed s is evaluated on eval_seed + s)."""
    which: str = "final"
    """final (model.pt) or last (latest checkpoint, for unfinished runs)."""
    at: int | None = None
    """Evaluate the model the run kept at this step (train --keep-models-at) instead of model.pt; rows go to
    RUN_DIR/eval-at-STEP.csv."""
    device: str = "cpu"
    """Where the policy runs: cpu, cuda, cuda:N or auto (CUDA when present); MuJoCo stays on the CPU."""
    trust_checkpoint: bool = False
    """Admit the earlier checkpoint formats' numpy types in a file of any format;
    loading stays torch.load(weights_only=True), so no setting runs code from a file (docs/security.md)."""
    nan_as_failure: bool = False
    """Count a non-finite reading from the env as that sensor failing at that step (mask 0, the fault's
    reading) instead of stopping with an error; always on for a run trained with --nan-as-failure."""
    env_imports: Annotated[tuple[str, ...], tyro.conf.arg(name="env_import", metavar="MODULE"),
                           tyro.conf.UseAppendAction] = ()
    """Module the run's env needs imported (one that registers it): a run directory never makes sensorppo
    import a module by itself, so name each one you trust (give the flag once per module)."""
    reference: str | None = None
    """Also evaluate a reference policy under each named condition, on the same episodes: random (a uniform
    random policy), rows in RUN_DIR/reference.csv; the report's normalized retention needs it when a
    full-observability median is not positive (docs/evaluation.md)."""


@dataclass(frozen=True)
class ReportArgs:
    """Write report.md, report.html and figures/ for every run under DIR."""

    dir: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="DIR")]
    """Directory holding run directories (searched recursively)."""
    n_resamples: int = 2000
    """Bootstrap resamples of every interval in the report (at 2,000 a bound's Monte Carlo error is about
    1.5% of the interval's width; docs/statistics.md)."""


@functools.cache
def _failure_args() -> type:
    """``FailureArgs``, defined on first use: its fields need the failure model (numpy, scipy), which
    ``sensorppo --help`` and the other commands must not pay for at startup."""
    from sensorppo.envs.custom import ENV_KWARGS_FLAG
    from sensorppo.failure.settings import FailureSettings

    # The annotations are strings (postponed evaluation): tyro resolves them in this module's namespace.
    globals().update(ENV_KWARGS_FLAG=ENV_KWARGS_FLAG, FailureSettings=FailureSettings)

    @dataclass(frozen=True)
    class FailureArgs:
        """Print the closed forms of a failure condition (with optional overrides; per sensor for a condition
        file, --preset PATH.toml); --plot draws its masks. `sensorppo failure --fit LOG.csv --help`: fitting."""

        settings: Annotated[FailureSettings, tyro.conf.arg(name="")] = FailureSettings()
        env_imports: Annotated[tuple[str, ...], tyro.conf.arg(name="env_import", metavar="MODULE"),
                               tyro.conf.UseAppendAction] = ()
        """Module to import before --env is made (one that registers it; give the flag once per module)."""
        env_kwargs: Annotated[dict[str, Any] | None, ENV_KWARGS_FLAG] = None
        """Keyword arguments of --env's constructor, a JSON object (they can change its observation size)."""
        obs_dim: int | None = None
        """Observation size, for the exact mixing time (default: the --env's, else 11 as for Hopper-v4)."""
        plot: str | None = None
        """Write a figure to this file (PNG, PDF, SVG by its suffix): one episode's mask as a sensors x time
        heatmap with the groups marked, and the outage-length histogram against the exact law and eq. 2's."""
        steps: int = 1000
        """With --plot: steps of the episode drawn."""
        hist_steps: int = 100_000
        """With --plot: steps simulated for the outage-length histogram."""
        seed: int = 0
        """With --plot: seed of the simulated masks."""

        def observation_size(self) -> int:
            """--obs-dim, else the env's observation size, else 11."""
            if self.obs_dim is not None:
                if self.obs_dim < 1:
                    raise ValueError(f"obs_dim must be >= 1, got {self.obs_dim}")
                return self.obs_dim
            if self.settings.file is not None:  # a condition file lists its sensors; --env must have as many
                from sensorppo.failure.commands import check_file_against_env

                return check_file_against_env(self.settings.file.params(), self.settings.env,
                                              self.env_observation_size)
            return 11 if self.settings.env is None else self.env_observation_size()

        def env_observation_size(self) -> int:
            """The observation size of --env (made with --env-kwargs; the four MuJoCo v4 tasks from their layout)."""
            env = self.settings.env
            from sensorppo.failure.layouts import LAYOUTS

            if env in LAYOUTS and not self.env_kwargs:
                return LAYOUTS[env].dim
            from sensorppo.envs.custom import EnvSpec, parse_env_kwargs
            from sensorppo.envs.pipeline import make_env

            kwargs = parse_env_kwargs(self.env_kwargs) if isinstance(self.env_kwargs, str) else self.env_kwargs
            made = make_env(EnvSpec(env, self.env_imports, kwargs or {}))
            made.close()
            return int(made.observation_space.shape[0])

    return FailureArgs


def __getattr__(name: str) -> Any:
    if name == "FailureArgs":  # ``from sensorppo.cli import FailureArgs`` still works
        return _failure_args()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _parsed(cls: type, args: list[str], prog: str) -> Any:
    """The command's flags, then the thread count: ``--help`` and usage errors stop before torch loads."""
    a = parse(cls, args, prog)
    from sensorppo.util import configure_threads

    configure_threads()  # SENSORPPO_THREADS, default 1 (docs/training.md)
    return a


def _train(args: list[str]) -> int:
    from sensorppo.train import train

    cfg, trusted = _train_config(args)
    run_dir = Path(train(cfg, trust_env_imports=trusted)).resolve()
    # Name what this run wrote: tb/ only with TensorBoard on, model.pt only once training finished.
    candidates = ("config.json", "metrics.csv", "episodes.csv", "tb", "model.pt")
    names = [f"{n}/" if (run_dir / n).is_dir() else n for n in candidates if (run_dir / n).exists()]
    print(f"results in {run_dir}  ({', '.join(names)})")
    return 0


def _train_config(args: list[str]) -> tuple[Any, bool]:
    """The config to train and whether its env's modules may be imported on its word.

    ``--resume`` into a directory holding a run starts from its config.json: a flag given beside it
    overrides the stored value (and must then match it, or the run directory refuses, listing what differs).
    A record never chooses what to import: only the modules named on this command line (``--env-import``,
    ``--env MODULE:ENV_ID``) are allowed, the record's own need ``--env-import``."""
    from sensorppo.config import TrainConfig

    prog = "sensorppo train"
    cfg = _parsed(TrainConfig, args, prog)
    if not cfg.resume or cfg.force or not (Path(cfg.run_dir) / "config.json").is_file():
        return cfg, True
    import dataclasses

    from sensorppo.envs.custom import allow_spec

    stored = TrainConfig.load(Path(cfg.run_dir))
    given = parse(TrainConfig, args, prog, default=stored)
    if flag_given(args, "--env-import"):  # repeated flags append to the stored list: take them as given
        given = dataclasses.replace(given, env_imports=cfg.env_imports)
    if flag_given(args, "--failure"):  # the named condition file is read again, not taken from the record
        given = dataclasses.replace(given, failure_file=cfg.failure_file)
    allow_spec(cfg.env_spec)  # what this command line names, and nothing the record names
    return given, False


def _evaluate(args: list[str]) -> int:
    a = _parsed(EvaluateArgs, args, "sensorppo evaluate")
    from sensorppo.analysis.evaluate import evaluate_run, summarize
    from sensorppo.envs.custom import allow_env_imports

    allow_env_imports(a.env_imports)  # the modules the user named; a run's record alone imports nothing
    video = a.video and _video_possible(a.run_dir)
    table = evaluate_run(a.run_dir, list(a.failure) or None, episodes=a.episodes, eval_seed=a.eval_seed,
                         which=a.which, device=a.device, sweep_availability=a.sweep_availability,
                         fault_matrix=a.fault_matrix, trace=a.trace or a.video, video=video,
                         trust=a.trust_checkpoint, at=a.at, nan_as_failure=a.nan_as_failure,
                         reference=a.reference, replace=a.replace,
                         progress=not a.quiet and sys.stderr.isatty())
    # The conditions just evaluated, not every one the table holds (evaluate_run returns the merged table).
    asked = table.attrs.get("evaluated")
    print(summarize(table if asked is None else table[table.eval_failure.isin(asked)]).to_string(index=False))
    from sensorppo.rundir import eval_name

    print(f"per-episode returns in {(Path(a.run_dir) / eval_name(a.at)).resolve()}")
    if a.trace or a.video:
        print(f"traces in {(Path(a.run_dir) / 'traces').resolve()}")
    return 0


def _video_possible(run_dir: str) -> bool:
    """Whether the run's env renders offscreen here; says why not on stderr (the evaluation goes on)."""
    from sensorppo.analysis.traces import render_unavailable
    from sensorppo.rundir import read_config

    reason = render_unavailable(read_config(run_dir).env_spec)
    if reason is not None:
        print(f"sensorppo evaluate: video skipped: {reason}", file=sys.stderr)
    return reason is None


def _report(args: list[str]) -> int:
    from sensorppo.analysis.report import write_report

    a = _parsed(ReportArgs, args, "sensorppo report")
    path = write_report(Path(a.dir), n_resamples=a.n_resamples)
    from sensorppo.analysis.report.claims import verdict_lines

    print("\n".join(verdict_lines(Path(path).parent)))  # the scale first: verdicts describe these runs
    print(f"report: {Path(path).resolve()}")
    return 0


def _grid(args: list[str]) -> int:
    from sensorppo.grid.cli import GridArgs, run_grid

    return run_grid(_parsed(GridArgs, args, "sensorppo grid"))


def _bound(args: list[str]) -> int:
    from sensorppo.bound.cli import BoundArgs, main_bound

    return main_bound(_parsed(BoundArgs, args, "sensorppo bound"))


def _failure(args: list[str]) -> int:
    from sensorppo.failure.commands import describe_json

    if "--fit" in args or any(a.startswith("--fit=") for a in args):
        from sensorppo.failure.fit.cli import FitArgs, main_fit

        return main_fit(_parsed(FitArgs, args, "sensorppo failure"))
    a = _parsed(_failure_args(), args, "sensorppo failure")
    obs_dim = a.observation_size()
    params = a.settings.resolve(obs_dim)
    info = params.describe(obs_dim)
    if a.settings.condition != a.settings.preset:
        info = {"condition": a.settings.condition, **info}
    print(describe_json(info))
    if a.plot is not None:
        from sensorppo.failure.plot import plot_failure
        from sensorppo.failure.settings import describe_settings

        for name in ("steps", "hist_steps"):
            if getattr(a, name) < 2:
                raise ValueError(f"{name} must be >= 2, got {getattr(a, name)}")
        where = f" on {a.settings.env}" if a.settings.env else ""
        path = plot_failure(params, obs_dim, a.plot, steps=a.steps, hist_steps=a.hist_steps, seed=a.seed,
                            start=a.settings.start, title=f"{describe_settings(a.settings)}{where}, d = {obs_dim}")
        print(f"figure: {path.resolve()}")
    return 0


def _export(args: list[str]) -> int:
    from sensorppo.deploy.cli import ExportArgs, main_export

    return main_export(_parsed(ExportArgs, args, "sensorppo export"))


def _info(args: list[str]) -> int:
    from sensorppo.deploy.cli import InfoArgs, main_info

    return main_info(parse(InfoArgs, args, "sensorppo info"))  # reads files only: no torch, no threads


COMMANDS = {"train": _train, "evaluate": _evaluate, "report": _report, "grid": _grid, "bound": _bound,
            "failure": _failure, "export": _export, "info": _info}


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``sensorppo`` console script; returns the exit status."""
    try:
        code = _main(sys.argv[1:] if argv is None else list(argv))
        sys.stdout.flush()  # a reader that went away (`| head`) shows here, not in the exit's flush
        return code
    except BrokenPipeError:
        # The reader closed the pipe: stop quietly, as a shell tool does. Point stdout at devnull so the
        # interpreter's last flush does not raise again.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 128 + signal.SIGPIPE


def _thread_environment() -> None:
    """``SENSORPPO_THREADS`` into OpenMP's and MKL's variables before any command loads torch (which reads
    them as it starts); torch's own count is set once the flags are parsed (:func:`_parsed`)."""
    from sensorppo.util import thread_count

    n = str(thread_count())
    for name in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[name] = n


def _main(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help"):
        print(USAGE)
        return 0
    command, rest = argv[0], argv[1:]
    if command not in COMMANDS:
        print(f"sensorppo: error: unknown command {command!r}; commands: {', '.join(COMMANDS)}", file=sys.stderr)
        return 2
    from sensorppo.signals import RunStopped

    try:
        _thread_environment()
        return COMMANDS[command](rest)
    except RunStopped as err:  # SIGTERM/SIGINT: checkpointed; exit 128 + signal number
        print(f"sensorppo {command}: {err}", file=sys.stderr)
        return err.exit_code
    except RuntimeError as err:
        # A non-finite reading (NaN from a driver) has a one-line diagnosis naming seed, step and feature;
        # its traceback adds nothing (train keeps it in status.json). Any other RuntimeError is a bug.
        pipeline = sys.modules.get("sensorppo.envs.pipeline")  # loaded where such an error can come from
        if pipeline is None or not isinstance(err, pipeline.NonFiniteError):
            raise
        where = " (traceback in RUN_DIR/status.json)" if command == "train" else ""
        print(f"sensorppo {command}: error: {err}{where}", file=sys.stderr)
        return 1
    except (UsageError, ValueError, FileNotFoundError) as err:
        # Bad input (a flag tyro could not parse, or a value rejected before work starts, naming what was
        # wrong) is one line; anything else, a TypeError deep in training say, is a bug and keeps its traceback.
        # An error may word itself for the command line (``--which last`` where Python says which='last').
        print(f"sensorppo {command}: error: {getattr(err, 'cli_message', err)}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

"""``sensorppo evaluate RUN_DIR``: deterministic evaluation under any set of failure conditions.

- Actions are the policy mean; the training normalization statistics are loaded and frozen.
- The encoder's memory is reset at each episode start (through the episode-start flags).
- Evaluation seeds are fixed and distinct from training seeds (:mod:`sensorppo.seeds`): training seed
  ``s`` is evaluated on env seed ``eval_seed + s``, and its k-th evaluation episode draws its failures
  from a stream of its own, keyed by ``(eval_seed, s, k)``, so the k-th episode of every encoder faces
  the same masks however long the earlier episodes lasted (common random numbers).
- Seeds that failed during training (``failed_seeds`` in status.json) are left out.
- Per-episode returns and lengths go to ``RUN_DIR/eval.csv``. A condition it already holds is extended by
  more episodes, kept by as many, and refused with fewer (``replace`` replaces it); a trace alone never
  touches its rows (:mod:`sensorppo.analysis.eval_update`).
  An existing eval.csv is checked before any episode is played; a damaged one (unreadable, empty, wrong
  columns, a cell that is not a number) is moved aside to ``eval.csv.damaged-<time>`` with a warning, so
  neither its rows nor the new episodes are lost. The run directory's lock is held throughout.
- Besides named conditions (``paper``, ``paper+hold``, ``paper+unannounced``), a run can be evaluated over
  an availability sweep and a fault-mode matrix (:mod:`sensorppo.analysis.conditions`), and one episode
  per condition saved as a trace (:mod:`sensorppo.analysis.traces`). docs/evaluation.md.
"""

from __future__ import annotations

import sys
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from sensorppo import rundir
from sensorppo.analysis.conditions import (
    EvalCondition,
    matrix_conditions,
    named_condition,
    split_unannounced,
    sweep_conditions,
)
from sensorppo.analysis.eval_update import EvalProgress, merge_condition, plan_conditions
from sensorppo.analysis.traces import (
    TraceRecorder,
    render_unavailable,
    save_trace,
    trace_path,
    video_suffix,
    write_video,
)
from sensorppo.checkpoint import LoadedRun, load_run
from sensorppo.envs.pipeline import EnvPipeline, NonFiniteError, StepResult
from sensorppo.rundir.logs import EVAL_COLUMNS, EVAL_ID_INTEGERS, EVAL_NUMERIC
from sensorppo.seeds import episode_failure_rng, eval_env_seed
from sensorppo.util import atomic_write, utc_timestamp

EVAL_REQUIRED = EVAL_COLUMNS[:-1]  # what evaluate itself writes always (availability: files before it lack it)
EVAL_INTEGERS = (*EVAL_ID_INTEGERS, "length")
DEFAULT_EVAL_FAILURES = ("none", "paper")


class EvalPipeline(EnvPipeline):
    """The training pipeline with two evaluation-side additions that change nothing else:

    - ``unannounced``: the mask bits of every observation it returns are set to 1 (the features still
      fail): the policy is told every sensor is healthy;
    - the last raw observation and raw reward of each env are kept (``last_raw``, ``last_reward``) for
      traces.
    """

    def __init__(self, *args, unannounced: bool = False, **kwargs):
        super().__init__(*args, **kwargs)
        if unannounced and not self.append_mask:
            raise ValueError("unannounced needs the mask appended to the observation (append_mask=True)")
        self.unannounced = unannounced
        self.last_raw = np.zeros((self.k, self.obs_dim))
        self.last_reward = np.zeros(self.k)

    def _announce(self, obs: np.ndarray) -> np.ndarray:
        if self.unannounced:
            obs[..., self.obs_dim:] = 1.0  # the mask bits are the last obs_dim columns
        return obs

    def reset(self) -> np.ndarray:
        return self._announce(super().reset())

    def step(self, actions: np.ndarray) -> StepResult:
        res = super().step(actions)
        self._announce(res.obs)
        if res.final_obs is not None:
            self._announce(res.final_obs)
        return res

    def _process(self, raw: np.ndarray, mask: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
        if rows is None:
            self.last_raw[:] = raw
        else:
            self.last_raw[rows] = raw
        return super()._process(raw, mask, rows)

    def _normalize_reward(self, rewards: np.ndarray, terminated: np.ndarray) -> np.ndarray:
        self.last_reward[:] = rewards
        return super()._normalize_reward(rewards, terminated)


def make_eval_pipeline(run: LoadedRun, eval_failure: str | EvalCondition, eval_seed: int,
                       nan_as_failure: bool = False) -> EvalPipeline:
    """Envs for evaluating ``run`` under ``eval_failure`` (a condition name or an :class:`EvalCondition`),
    with its training statistics frozen; a non-finite reading is a failed sensor with ``nan_as_failure`` or
    when the run trained so."""
    cfg = run.config
    cond = (eval_failure if isinstance(eval_failure, EvalCondition)
            else named_condition(cfg.failure_settings, eval_failure))  # the trained group layout carries over
    seeds = [eval_env_seed(eval_seed, s) for s in cfg.seeds]

    def episode_rng(k: int, episode: int) -> np.random.Generator:
        return episode_failure_rng(eval_seed, cfg.seeds[k], episode)

    pipe = EvalPipeline(cfg.env_spec, seeds, cond.params, gamma=cfg.gamma, obs_clip=cfg.obs_clip,
                        reward_clip=cfg.reward_clip, append_mask=cfg.mask_appended,
                        failure_start=cond.settings.start, fast_env=cfg.fast_env,
                        episode_failure_rng=episode_rng, unannounced=cond.unannounced,
                        nan_as_failure=nan_as_failure or cfg.nan_as_failure)
    pipe.obs_rms.load_state_dict(run.obs_rms)
    pipe.frozen = True
    return pipe


def run_episodes(run: LoadedRun, pipe: EnvPipeline, episodes: int, max_steps: int | None = None,
                 skip: set[int] | frozenset[int] = frozenset(),
                 trace: TraceRecorder | None = None,
                 on_episode: Callable[[int], None] | None = None) -> list[list[tuple[float, int]]]:
    """Play ``episodes`` deterministic episodes per seed; returns per-seed lists of (return, length).

    Seed indices in ``skip`` (failed in training) act with zeros and their episodes are not counted.
    ``trace`` (on an :class:`EvalPipeline`) records the first episode of its env index. ``on_episode(n)``
    is called with the episodes counted so far (all seeds) whenever one ends (progress).
    """
    agent, k = run.agent, pipe.k
    dev = agent.device
    idle = torch.tensor([i in skip for i in range(k)], device=dev)
    agent.eval()
    results: list[list[tuple[float, int]]] = [[] for _ in range(k)]
    first = pipe.reset()
    if trace is not None:
        trace.begin(pipe, first)
    obs = torch.as_tensor(first, device=dev)
    start = torch.ones(k, dtype=torch.bool, device=dev)
    state = agent.initial_state(1)
    steps = 0
    with torch.no_grad():
        while min(len(r) for i, r in enumerate(results) if i not in skip) < episodes:
            mean, state = agent.policy_mean(obs.view(1, k, 1, -1), state, start.view(1, k, 1))
            # The mean, or the argmax of the logits for a Discrete action space ([K] integers).
            action = agent.deterministic(mean.view(k, -1))
            action = action.masked_fill(idle.view(k, *([1] * (action.dim() - 1))), 0).cpu().numpy()
            res = pipe.step(action)
            bad = [why for i, why in res.nonfinite.items() if i not in skip]
            if bad:  # no junk rows: the reading is named (or counted as a failed sensor with nan_as_failure)
                raise NonFiniteError(f"{bad[0]}; evaluate with --nan-as-failure to count non-finite readings "
                                     "as failed sensors")
            if trace is not None:
                trace.step(pipe, action, res)
            for i, ret, length in res.episodes:
                if len(results[i]) < episodes:
                    results[i].append((ret, length))
            if on_episode is not None and res.episodes:
                on_episode(sum(len(r) for i, r in enumerate(results) if i not in skip))
            obs = torch.as_tensor(res.obs, device=dev)
            start = torch.as_tensor(res.done, device=dev)
            steps += 1
            if max_steps is not None and steps >= max_steps:
                break
    return results


def evaluate_run(
    run_dir: str | Path,
    eval_failures: list[str] | None = None,
    episodes: int = 100,
    eval_seed: int = 1_000_000,
    which: str = "final",
    device: str = "cpu",
    sweep_availability: Sequence[float] = (),
    fault_matrix: bool = False,
    trace: bool = False,
    video: bool = False,
    trust: bool = False,
    at: int | None = None,
    env_imports: Sequence[str] = (),
    nan_as_failure: bool = False,
    reference: str | None = None,
    replace: bool = False,
    progress: bool = False,
) -> pd.DataFrame:
    """Evaluate a trained run under each failure condition; writes and returns the tidy eval table.

    ``device`` (cpu, cuda, cuda:N, auto) is where the policy runs; the results do not depend on where the
    run was trained. Without ``eval_failures`` the conditions are none and paper, unless a sweep or the
    matrix is asked for (then only those):

    - ``sweep_availability``: the training chains (paper for a run trained under none) rescaled to each
      stationary availability pi_x, rows labelled ``CONDITION@LEVEL`` with the level in ``availability``;
    - ``fault_matrix``: the training preset (paper for none) with each fault mode, the mask shown and
      ``+unannounced`` (``+hidden`` for a run trained with the mask hidden);
    - ``trace``: the first episode of the first evaluated seed under each condition, saved to
      ``RUN_DIR/traces/<condition>.npz``; ``video`` (implies ``trace``) also writes it as a GIF/MP4 where
      MuJoCo can render offscreen, and warns with the reason where it cannot;
    - ``trust``: admit the earlier formats' numpy types in a file of any format (never the full
      unpickler; docs/security.md);
    - ``at``: evaluate the model the run kept at that step (``--keep-models-at``) instead of model.pt; its
      rows go to ``RUN_DIR/eval-at-STEP.csv`` (eval.csv's columns);
    - ``env_imports``: modules the run's env needs imported, named by the caller: a run directory's record
      alone never makes sensorppo import a module (docs/security.md);
    - ``nan_as_failure``: a non-finite reading from the env counts as that sensor failing (always so for a
      run trained with it); without it such a reading stops the evaluation with an error;
    - ``reference``: ``"random"`` also plays a uniform random policy under each named condition and writes
      its rows to ``RUN_DIR/reference.csv`` (:mod:`sensorppo.analysis.reference`);
    - a condition the table holds already is extended by more ``episodes`` (the stored episodes are played
      again, must match and stay as they are), kept by as many and refused with fewer unless ``replace``; a
      ``trace`` never changes its rows (:mod:`sensorppo.analysis.eval_update`; what is done is said on stderr);
    - ``progress``: a progress line on stderr (episodes per condition, time left).

    The returned table is the whole file; ``table.attrs["evaluated"]`` lists the conditions asked for here.
    """
    from sensorppo.envs.custom import allow_env_imports, check_imports_named

    allow_env_imports(list(env_imports))
    run_dir = Path(run_dir)
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    extra = bool(sweep_availability) or fault_matrix
    names = list(eval_failures or ([] if extra else DEFAULT_EVAL_FAILURES))
    for name in names:
        split_unannounced(name)  # rejects unknown presets and modifiers before any work
    from sensorppo.analysis import reference as reference_policy

    reference_policy.check_reference(reference)
    if not run_dir.is_dir():
        raise FileNotFoundError(f"{run_dir} is not a directory (a run directory written by sensorppo train)")
    with rundir.writing(run_dir, "evaluate", create=False):
        target = run_dir / rundir.eval_name(at)
        old, target = existing_eval(target)  # checked before any episode is played
        run = load_run(run_dir, which, device=device, trust=trust, at=at)
        check_imports_named(run.config.env_spec)  # refused before any plan, even one that plays nothing
        labels = [c.label for c in _conditions(run, names, sweep_availability, fault_matrix)]
        failed = failed_seeds(run_dir)
        plans = plan_conditions(old, labels, episodes, [s for s in run.config.seeds if s not in failed], replace,
                                trace or video, target.name)  # before any episode: nothing stored is dropped
        for plan in plans.values():
            if plan.note is not None:
                print(f"sensorppo evaluate: {plan.note}", file=sys.stderr, flush=True)
        done: list[pd.DataFrame] = []
        merged = old

        def write(label: str, rows: pd.DataFrame) -> None:
            # Each finished condition is on disk at once: a kill loses at most the condition in progress.
            nonlocal merged
            if not plans[label].writes:  # kept as stored (the episodes played were for a trace)
                return
            done.append(merge_condition(plans[label], old, rows))
            merged = pd.concat(done, ignore_index=True)
            if old is not None:
                merged = pd.concat([old[~old.eval_failure.isin(merged.eval_failure.unique())], merged],
                                   ignore_index=True)
            table = merged
            atomic_write(target, lambda tmp: table.to_csv(tmp, index=False))

        _evaluate(run, names, {label: plan.play for label, plan in plans.items()}, eval_seed, sweep_availability,
                  fault_matrix, trace, video, on_condition=write, nan_as_failure=nan_as_failure, progress=progress)
        if reference is not None:  # the named conditions (and the matrix), not the sweep's levels
            skip = {i for i, s in enumerate(run.config.seeds) if s in failed_seeds(run_dir)}
            reference_policy.evaluate_reference(run, _conditions(run, names, (), fault_matrix), episodes, eval_seed,
                                                skip, nan_as_failure, make_pipeline=make_eval_pipeline,
                                                columns=EVAL_COLUMNS, read_existing=existing_eval)
    merged = merged if merged is not None else pd.DataFrame(columns=EVAL_COLUMNS)
    merged.attrs["evaluated"] = labels
    return merged


def existing_eval(path: Path) -> tuple[pd.DataFrame | None, Path]:
    """The rows of an existing evaluation table (or None) and the file this evaluation writes to.

    Damaged: unreadable (binary, torn), empty, lacking a column, a missing cell, a non-integer seed, episode
    or length, a non-finite return, or no final newline (a write cut short). A damaged file is never
    rewritten: it stays as it is, this evaluation's rows go to ``<name>.new-<UTC time>`` beside it, and a
    warning says so (repair or remove the damaged file, then rename the new one).
    """
    if not path.exists():
        return None, path
    table, problem = read_eval_table(path)
    if problem is None:
        return table, path
    fresh = path.with_name(f"{path.name}.new-{utc_timestamp().replace(':', '')}")
    warnings.warn(f"{problem}; left it as it is (a damaged file is never rewritten); this evaluation's rows go "
                  f"to {fresh.name} beside it", RuntimeWarning, stacklevel=3)
    return None, fresh


def read_eval_table(path: Path) -> tuple[pd.DataFrame | None, str | None]:
    """An evaluation table (eval.csv, eval-at-STEP.csv) checked cell by cell: ``(table, None)`` or
    ``(None, why)`` naming the file, row and column of the damage."""
    return rundir.read_table(path, EVAL_REQUIRED, EVAL_NUMERIC, allow_empty=("availability",),
                             integers=EVAL_INTEGERS, nan_ok=())


def _evaluate(run: LoadedRun, names: list[str], episodes: int | dict[str, int], eval_seed: int,
              sweep_availability: Sequence[float], fault_matrix: bool, trace: bool, video: bool,
              on_condition: Callable[[str, pd.DataFrame], None] | None = None,
              nan_as_failure: bool = False, progress: bool = False) -> tuple[pd.DataFrame, list[str]]:
    """Play every condition's episodes; the tidy table of this evaluation's rows and the conditions' labels.

    ``episodes``: per seed, for every condition or per label (0: the condition is skipped).
    ``on_condition(label, rows)`` is called as each condition finishes (evaluate writes it at once)."""
    run_dir = run.run_dir
    cfg = run.config
    conditions = _conditions(run, names, sweep_availability, fault_matrix)
    failed = failed_seeds(run_dir)
    skip = {i for i, s in enumerate(cfg.seeds) if s in failed}
    if len(skip) == len(cfg.seeds):
        raise ValueError(f"{run_dir}: every seed failed in training ({failed}); nothing to evaluate")
    trace = trace or video  # the video replays the traced episode
    if video and (reason := render_unavailable(cfg.env_spec)) is not None:
        warnings.warn(f"video skipped: {reason}", RuntimeWarning, stacklevel=2)
        video = False
    traced = next(i for i in range(len(cfg.seeds)) if i not in skip)
    count = {c.label: episodes if isinstance(episodes, int) else episodes.get(c.label, 0) for c in conditions}
    conditions = [c for c in conditions if count[c.label] > 0]
    seeds_played = len(cfg.seeds) - len(skip)
    bar = (EvalProgress(sum(count[c.label] for c in conditions) * seeds_played, len(conditions))
           if progress and conditions else None)
    rows = []
    for cond in conditions:
        recorder = TraceRecorder(traced) if trace else None
        pipe = make_eval_pipeline(run, cond, eval_seed, nan_as_failure)
        if bar is not None:
            bar.begin(cond.label, count[cond.label], seeds_played)
        try:
            per_seed = run_episodes(run, pipe, count[cond.label], skip=skip, trace=recorder,
                                    on_episode=None if bar is None else bar.update)
            groups = pipe.group_index
        finally:
            pipe.close()
            if bar is not None:
                bar.end_condition()
        if recorder is not None:
            _save_trace(run, cond, recorder, groups, eval_seed, video)
        mine = []
        for i, (seed, eps) in enumerate(zip(cfg.seeds, per_seed, strict=True)):
            if i in skip:
                continue
            for j, (ret, length) in enumerate(eps):
                mine.append({"env": cfg.env, "encoder": cfg.encoder, "train_failure": cfg.failure,
                             "eval_failure": cond.label, "seed": seed, "episode": j, "return": ret,
                             "length": length, "availability": cond.availability})
        rows += mine
        if on_condition is not None:
            on_condition(cond.label, pd.DataFrame(mine, columns=EVAL_COLUMNS))
    if bar is not None:
        bar.close()
    return pd.DataFrame(rows, columns=EVAL_COLUMNS), [c.label for c in conditions]


def _conditions(run: LoadedRun, names: list[str], levels: Sequence[float], matrix: bool) -> list[EvalCondition]:
    """Every condition to evaluate, resolved (and so validated) before any episode; a label once."""
    trained = run.config.failure_settings
    if matrix:
        names = names + [n for n in matrix_conditions(trained) if n not in names]
    out = [named_condition(trained, n) for n in dict.fromkeys(names)]
    if levels:
        out += sweep_conditions(trained, levels)
    return out


def _save_trace(run: LoadedRun, cond: EvalCondition, recorder: TraceRecorder, groups: np.ndarray,
                eval_seed: int, video: bool) -> None:
    """Write the recorded episode (and its video) under RUN_DIR/traces/."""
    cfg = run.config
    seed = cfg.seeds[recorder.index]
    arrays = recorder.arrays(groups)
    meta = {"condition": cond.label, "env": cfg.env, "encoder": cfg.encoder, "train_failure": cfg.failure,
            "seed": seed, "episode": 0, "eval_seed": eval_seed, "return": recorder.episode_return,
            "length": len(arrays["rewards"]), "availability": cond.availability,
            "unannounced": cond.unannounced, "mask_visible": bool(cfg.mask_appended)}
    save_trace(trace_path(run.run_dir, cond.label), arrays, meta)
    if video:
        try:
            write_video({**arrays, **meta}, trace_path(run.run_dir, cond.label, video_suffix()),
                        eval_env_seed(eval_seed, seed), spec=cfg.env_spec)
        except Exception as exc:  # a video is an extra: the evaluation's rows must still be written
            warnings.warn(f"video of {cond.label!r} not written: {type(exc).__name__}: {exc}", RuntimeWarning,
                          stacklevel=3)


def failed_seeds(run_dir: str | Path) -> dict[int, str]:
    """Seeds a run froze during training (from ``status.json``), with the reason."""
    return {int(s): why for s, why in (rundir.read_status(run_dir).get("failed_seeds") or {}).items()}


def summarize(table: pd.DataFrame) -> pd.DataFrame:
    """Median, mean and episode count per (eval condition, seed), for the command line."""
    return (table.groupby(["eval_failure", "seed"])["return"]
            .agg(median="median", mean="mean", episodes="count").reset_index())


__all__ = ["DEFAULT_EVAL_FAILURES", "EVAL_COLUMNS", "EvalPipeline", "evaluate_run", "failed_seeds",
           "make_eval_pipeline", "run_episodes", "summarize"]

"""A reference policy's return beside a run's evaluation: ``sensorppo evaluate RUN_DIR --reference random``.

The reference makes robustness comparable across reward scales: the normalized retention of the report
is (partial − reference) / (full − reference), defined where the ratio of medians is not (a full
observability median that is not positive). The reference policy here is a uniform random policy
(uniform over a bounded Box, standard normal per dimension where a bound is infinite, then clipped to the
bounds as every action is; uniform over a Discrete space). It is evaluated under each named condition of
the evaluation, on the same env seeds as the run's seeds (training seed ``s`` on env seed ``eval_seed +
s``) with the same failure stream per episode, and its actions are drawn from a stream keyed by
``(eval_seed, s, episode)``, so the same call gives the same rows.

The rows go to ``RUN_DIR/reference.csv`` with eval.csv's columns: ``encoder`` reads ``random``,
``train_failure`` the run's training condition (the run whose seeds and conditions it shares). A condition
evaluated again replaces that condition's rows; other conditions' rows are kept. A random policy reads no
observation, so its return does not depend on the sensors; it is measured under each condition anyway, so
that each retention is normalized by a reference played on the same episodes.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from sensorppo import rundir
from sensorppo.rundir.logs import EVAL_ID_INTEGERS, EVAL_KEY_COLUMNS, EVAL_NUMERIC
from sensorppo.util import atomic_write

REFERENCE_FILE = "reference.csv"
REFERENCES = ("random",)
"""The reference policies ``evaluate --reference`` knows."""
REFERENCE_ENCODER = "random"
_ACTION_TAG = 0x5EED  # keeps the action stream apart from the failure stream of the same episode


def check_reference(name: str | None) -> None:
    """Refuse (ValueError, one line) a reference policy that is not known."""
    if name is not None and name not in REFERENCES:
        raise ValueError(f"--reference {name!r}: the reference policies are {', '.join(REFERENCES)}")


def action_rng(eval_seed: int, seed: int, episode: int) -> np.random.Generator:
    """The random policy's action stream of one evaluation episode (training seed ``seed``)."""
    return np.random.default_rng([_ACTION_TAG, int(eval_seed), int(seed), int(episode)])


def random_actions(rngs: Sequence[np.random.Generator], discrete: bool, n_actions: int,
                   low: np.ndarray | None, high: np.ndarray | None) -> np.ndarray:
    """One uniform random action per env (``rngs``: each env's current episode stream): integers in
    ``[0, n_actions)`` for a Discrete space, else uniform in ``[low, high]`` where both bounds are finite
    and standard normal elsewhere (the pipeline clips to the bounds)."""
    if discrete:
        return np.array([int(r.integers(n_actions)) for r in rngs], dtype=np.int64)
    assert low is not None and high is not None
    finite = np.isfinite(low) & np.isfinite(high)
    out = np.empty((len(rngs), low.size))
    for k, r in enumerate(rngs):
        u, z = r.uniform(size=low.size), r.standard_normal(low.size)
        out[k] = np.where(finite, np.where(finite, low, 0.0) + u * np.where(finite, high - low, 0.0), z)
    return out


def play_random(pipe: Any, seeds: Sequence[int], episodes: int, eval_seed: int,
                skip: set[int] | frozenset[int] = frozenset()) -> list[list[tuple[float, int]]]:
    """``episodes`` episodes of the uniform random policy per env of ``pipe`` (an evaluation pipeline);
    per-seed lists of (return, length). Env indices in ``skip`` act too but are not counted."""
    k = pipe.k
    counts = [0] * k
    rngs = [action_rng(eval_seed, seeds[i], 0) for i in range(k)]
    results: list[list[tuple[float, int]]] = [[] for _ in range(k)]
    pipe.reset()
    while min(len(r) for i, r in enumerate(results) if i not in skip) < episodes:
        res = pipe.step(random_actions(rngs, pipe.discrete, pipe.act_dim, pipe.act_low, pipe.act_high))
        for i, ret, length in res.episodes:
            if len(results[i]) < episodes:
                results[i].append((ret, length))
            counts[i] += 1
            rngs[i] = action_rng(eval_seed, seeds[i], counts[i])  # the next episode's own stream
    return results


def evaluate_reference(run: Any, conditions: Sequence[Any], episodes: int, eval_seed: int,
                       skip: set[int] | frozenset[int] = frozenset(), nan_as_failure: bool = False, *,
                       make_pipeline: Callable[..., Any], columns: Sequence[str],
                       read_existing: Callable[[Path], tuple[pd.DataFrame | None, Path]]) -> pd.DataFrame:
    """The random policy under each of ``conditions`` (resolved :class:`EvalCondition` objects) for the
    seeds of ``run`` (a loaded run), written to ``RUN_DIR/reference.csv``; returns the file's rows.

    Evaluation passes its own pipeline maker, table columns and table reader (this module is below it)."""
    cfg = run.config
    rows = []
    for cond in conditions:
        pipe = make_pipeline(run, cond, eval_seed, nan_as_failure)
        try:
            per_seed = play_random(pipe, list(cfg.seeds), episodes, eval_seed, skip)
        finally:
            pipe.close()
        rows += [{"env": cfg.env, "encoder": REFERENCE_ENCODER, "train_failure": cfg.failure,
                  "eval_failure": cond.label, "seed": seed, "episode": j, "return": ret, "length": length,
                  "availability": cond.availability}
                 for i, (seed, eps) in enumerate(zip(cfg.seeds, per_seed, strict=True)) if i not in skip
                 for j, (ret, length) in enumerate(eps)]
    new = pd.DataFrame(rows, columns=list(columns))
    return write_reference(Path(run.run_dir), new, read_existing)


def write_reference(run_dir: Path, new: pd.DataFrame,
                    read_existing: Callable[[Path], tuple[pd.DataFrame | None, Path]]) -> pd.DataFrame:
    """Merge ``new`` into ``run_dir/reference.csv`` (its conditions replaced, the others kept) and write it
    atomically; a damaged file is left as it is and the rows go beside it (``read_existing``: evaluation's
    reader, which says so)."""
    old, target = read_existing(run_dir / REFERENCE_FILE)
    table = new if old is None else pd.concat([old[~old["eval_failure"].isin(set(new["eval_failure"]))], new],
                                              ignore_index=True)
    atomic_write(target, lambda tmp: table.to_csv(tmp, index=False))
    return table


READ_COLUMNS, READ_NUMERIC, READ_INTEGERS = EVAL_KEY_COLUMNS, EVAL_NUMERIC, EVAL_ID_INTEGERS
"""reference.csv is checked as eval.csv is (the columns of rundir.logs, as the report's reader)."""


def read_reference(path: Path) -> tuple[pd.DataFrame | None, str | None]:
    """``path/reference.csv`` checked cell by cell like eval.csv: (rows or None, a note or None). A missing
    file is (None, None); a damaged one (None, why), never fatal to the run's own results."""
    file = path / REFERENCE_FILE
    if not file.is_file() or file.is_symlink():
        return None, None
    df, problem = rundir.read_table(file, READ_COLUMNS, READ_NUMERIC, allow_empty=("availability",),
                                    integers=READ_INTEGERS)
    if problem is not None:
        return None, f"reference left out: {problem}"
    return (None, f"{REFERENCE_FILE} has no rows") if df.empty else (df, None)


__all__ = ["REFERENCES", "REFERENCE_ENCODER", "REFERENCE_FILE", "action_rng", "check_reference",
           "evaluate_reference", "play_random", "random_actions", "read_reference", "write_reference"]

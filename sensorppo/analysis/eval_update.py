"""Evaluating a condition that eval.csv already holds: extend it, keep it or replace it, never drop episodes.

An evaluation episode is fixed by (evaluation seed, training seed, episode index): its env seed and its
failure stream (common random numbers, :mod:`sensorppo.seeds`). Asking a condition for more episodes than
the table holds therefore extends it: the episodes are played from the first one again (the env's own
random stream runs on from reset to reset, so episode k can only be reached through episodes 0..k-1), the
replayed ones must match the stored rows (same lengths, returns within 1e-6), and only the new ones are
added; the stored rows are written back as they were read. A mismatch means another model, evaluation seed or
setting wrote them: an error naming the first differing episode, the condition's rows untouched.

- fewer episodes than stored, or stored rows that are not episodes 0..n-1 of this run's seeds: an error
  before any episode is played, unless ``replace`` (which says what it replaces);
- as many as stored: the condition is kept as it is (nothing played);
- ``trace`` (``--trace``/``--video``) with as many or fewer: only the traced (first) episode is played, the
  condition's rows stay.

:class:`EvalProgress` draws the progress line (episodes per condition, time left) on stderr.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass
from typing import TextIO

import numpy as np
import pandas as pd

from sensorppo.util import counted, fmt_duration

RETURN_TOLERANCE = 1e-6
"""Relative and absolute tolerance on a replayed episode's return (its length must be equal)."""


@dataclass(frozen=True)
class ConditionPlan:
    """What evaluate does with one condition: play ``play`` episodes per seed; ``stored`` per seed are in
    the table; ``keep`` the stored rows stay (an extension keeps them and adds the new episodes)."""

    label: str
    play: int
    stored: int = 0
    keep: bool = False
    note: str | None = None
    """What is done with the stored rows, for the user (None for a new condition)."""

    @property
    def extends(self) -> bool:
        return self.keep and self.play > self.stored

    @property
    def writes(self) -> bool:
        """Whether the condition's rows change (a new, replaced or extended condition)."""
        return self.play > 0 and (not self.keep or self.extends)


def plan_conditions(old: pd.DataFrame | None, labels: list[str], episodes: int, seeds: list[int], replace: bool,
                    trace: bool, table: str = "eval.csv") -> dict[str, ConditionPlan]:
    """A plan per label; every condition that would lose stored rows is named in one error (ValueError)."""
    plans, refused = {}, []
    for label in labels:
        rows = None if old is None else old[old.eval_failure == label]
        if rows is None or rows.empty:
            plans[label] = ConditionPlan(label, episodes)
            continue
        n, regular = _stored_episodes(rows, seeds)
        if replace:
            plans[label] = ConditionPlan(label, episodes, n, note=f"replacing {label}: its {counted(len(rows), 'row')}"
                                         f" ({_per_seed(rows)}) with {counted(episodes, 'episode')} per seed")
        elif not regular:
            refused.append(f"{label} holds {_per_seed(rows)} that are not episodes 0..n-1 of seeds "
                           f"{', '.join(map(str, seeds))}")
        elif episodes > n:
            plans[label] = ConditionPlan(label, episodes, n, keep=True,
                                         note=f"extending {label} from {n} to {episodes} episodes per seed (its "
                                              f"{n} are played again and must match)")
        elif trace:
            plans[label] = ConditionPlan(label, 1, n, keep=True,  # the trace is the first episode
                                         note=f"{label}: its {counted(len(rows), 'row')} ({n} episodes per seed) "
                                              f"kept; one episode played for the trace")
        elif episodes == n:
            plans[label] = ConditionPlan(label, 0, n, keep=True,
                                         note=f"{label}: already holds {n} episodes per seed, kept (--replace "
                                              f"evaluates it again)")
        else:
            refused.append(f"{label} holds {n} episodes per seed, more than the {episodes} asked")
    if refused:
        raise ValueError(f"{table}: {'; '.join(refused)}: give --episodes at least as many to extend (the stored "
                         f"episodes are kept), or --replace to replace these conditions' rows")
    return plans


def _stored_episodes(rows: pd.DataFrame, seeds: list[int]) -> tuple[int, bool]:
    """Episodes per seed stored, and whether they are episodes 0..n-1 of exactly ``seeds``."""
    per_seed = {int(s): sorted(int(e) for e in g.episode) for s, g in rows.groupby("seed")}
    counts = {len(e) for e in per_seed.values()}
    n = min(counts)
    regular = (sorted(per_seed) == sorted(seeds) and len(counts) == 1
               and all(e == list(range(n)) for e in per_seed.values()))
    return n, regular


def _per_seed(rows: pd.DataFrame) -> str:
    counts = rows.groupby("seed").size()
    if counts.nunique() == 1:
        return f"{counted(int(counts.iloc[0]), 'episode')} per seed"
    return ", ".join(f"seed {s}: {c}" for s, c in counts.items())


def merge_condition(plan: ConditionPlan, stored: pd.DataFrame | None, played: pd.DataFrame) -> pd.DataFrame:
    """The condition's rows after this evaluation: ``played`` for a new or replaced condition; for an
    extension the stored rows as they are plus the new episodes, once the replayed ones match."""
    if not plan.extends or stored is None:
        return played
    stored = stored[stored.eval_failure == plan.label]
    replay = played[played.episode < plan.stored].sort_values(["seed", "episode"])
    mine = stored.sort_values(["seed", "episode"])
    same_length = replay.length.to_numpy() == mine.length.to_numpy().astype(replay.length.dtype)
    close = np.isclose(replay["return"].to_numpy(float), mine["return"].to_numpy(float),
                       rtol=RETURN_TOLERANCE, atol=RETURN_TOLERANCE)
    bad = ~(same_length & close)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        a, b = mine.iloc[i], replay.iloc[i]
        raise ValueError(f"{plan.label}: episode {int(a.episode)} of seed {int(a.seed)} played again gives return "
                         f"{float(b['return']):.6g} (length {int(b.length)}), the stored row {float(a['return']):.6g} "
                         f"(length {int(a.length)}): another model, --eval-seed or setting wrote the stored rows, "
                         f"which are kept; evaluate with those settings to extend them, or --replace")
    return pd.concat([stored, played[played.episode >= plan.stored]], ignore_index=True)


class EvalProgress:
    """``evaluate: paper+hold (2/5) 37/100 episodes per seed, 1m10s left`` on one line of ``stream``,
    redrawn at most twice a second; time left from the episodes played so far over all conditions."""

    def __init__(self, total_episodes: int, n_conditions: int, stream: TextIO | None = None,
                 interval: float = 0.5):
        self.total, self.n_conditions = max(total_episodes, 1), n_conditions
        self.stream = sys.stderr if stream is None else stream
        self.interval = interval
        self.start = time.monotonic()
        self.before = 0  # episodes finished in earlier conditions (all seeds)
        self.last_draw = -math.inf
        self.index, self.label, self.per_seed, self.seeds = 0, "", 0, 1
        self.width = 0

    def begin(self, label: str, per_seed: int, seeds: int) -> None:
        self.index += 1
        self.label, self.per_seed, self.seeds = label, per_seed, max(seeds, 1)
        self.update(0, force=True)

    def update(self, done: int, force: bool = False) -> None:
        """``done``: episodes of the current condition finished, all seeds together."""
        now = time.monotonic()
        if not force and now - self.last_draw < self.interval:
            return
        self.last_draw = now
        finished = self.before + done
        elapsed = now - self.start
        left = f"{fmt_duration(elapsed / finished * (self.total - finished))} left" if finished else "starting"
        line = (f"evaluate: {self.label} ({self.index}/{self.n_conditions}) {done // self.seeds}/{self.per_seed} "
                f"episodes per seed, {left}")
        self.stream.write("\r" + line.ljust(self.width))
        self.width = len(line)
        self.stream.flush()

    def end_condition(self) -> None:
        self.update(self.per_seed * self.seeds, force=True)
        self.before += self.per_seed * self.seeds

    def close(self) -> None:
        if self.width:
            self.stream.write("\r" + " " * self.width + "\r")  # the line goes; the results are printed after
            self.stream.flush()


__all__ = ["ConditionPlan", "EvalProgress", "merge_condition", "plan_conditions"]

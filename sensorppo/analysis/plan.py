"""The analysis plan a report follows: its family of cases, the primary effect, the level, the seed rule.

By default a report controls the family-wise error over every case it judges (Holm at α = 0.05) and
shows the pairwise "against each other encoder" cases as descriptive decompositions of the "best other"
cases. A study can fix its plan before its data exist, in ``analysis.toml`` beside the runs (the report
root; a grid spec keeps to the grid's own keys, so the plan is a file of its own)::

    [analysis]
    preregistration = "PREREGISTRATION.md"     # shown in the report; the file the plan comes from
    alpha = 0.05
    decisive_seeds = 5
    primary = "transformer-best/paper/Hopper-v4"   # one case at full alpha
    family = ["transformer-vs-each/paper", "mlp-best-full", "all-lose/paper", "mlp-drop/paper",
              "mask-input", "hold-vs-zero"]          # Holm over these; omitted: every other judged case
    descriptive = ["tails-p10", "tails-ratio"]       # shown, never judged
    n_resamples = 10000                              # every bootstrap of the report (else the command's)

A selector is ``CLAIM[/CONDITION[/CASE]]``, each part an ``fnmatch`` pattern; CLAIM is a claim's key
(:data:`sensorppo.analysis.claims.KEYS`), CONDITION the partial condition of a claim about partial
observability (``none`` for the others), CASE the case's name as the report prints it. docs/statistics.md
lists the keys.
"""

from __future__ import annotations

import fnmatch
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sensorppo.analysis.names import PAPER_TASKS
from sensorppo.analysis.verdicts import ALPHA, DECISIVE_SEEDS

PLAN_FILE = "analysis.toml"

# The encoder comparison on the paper's envs is descriptive by default: the paper's claims (and their
# pairwise cases) carry the question there; on any other env it is judged in the family.
DEFAULT_DESCRIPTIVE = ("transformer-vs-each", "mlp-vs-each", *(f"encoders/*/{task}-v[0-9]: *" for task in PAPER_TASKS))
_KEYS = {"preregistration", "alpha", "decisive_seeds", "primary", "family", "descriptive", "n_resamples"}


@dataclass(frozen=True)
class Plan:
    """How a report judges: level ``alpha``, ``decisive_seeds`` per cell for a decisive word, the
    ``primary`` case (tested at full alpha; None: no primary), the ``family`` (selectors; None: every
    judged case that is not primary or descriptive), the ``descriptive`` selectors, the bootstrap's
    ``n_resamples`` (None: the report command's), and where the plan comes from (``source``;
    ``preregistration`` names the document it follows)."""

    alpha: float = ALPHA
    decisive_seeds: int = DECISIVE_SEEDS
    primary: str | None = None
    family: tuple[str, ...] | None = None
    descriptive: tuple[str, ...] = DEFAULT_DESCRIPTIVE
    source: str = "default"
    preregistration: str = ""
    n_resamples: int | None = None

    def __post_init__(self) -> None:
        if not (isinstance(self.alpha, float | int) and 0.0 < float(self.alpha) < 1.0):
            raise ValueError(f"analysis plan: alpha must be in (0, 1), got {self.alpha!r}")
        if isinstance(self.decisive_seeds, bool) or not isinstance(self.decisive_seeds, int) \
                or not 2 <= self.decisive_seeds <= 1000:
            raise ValueError(f"analysis plan: decisive_seeds must be an integer in [2, 1000], got "
                             f"{self.decisive_seeds!r}")
        if self.n_resamples is not None and (isinstance(self.n_resamples, bool) or not isinstance(
                self.n_resamples, int) or not 100 <= self.n_resamples <= 1_000_000):
            raise ValueError(f"analysis plan: n_resamples must be an integer in [100, 1000000], got "
                             f"{self.n_resamples!r}")
        for name in ("primary",):
            value = getattr(self, name)
            if value is not None and (not isinstance(value, str) or not value):
                raise ValueError(f"analysis plan: {name} must be a selector string, got {value!r}")
        for name in ("family", "descriptive"):
            value = getattr(self, name)
            if value is not None and not all(isinstance(s, str) and s for s in value):
                raise ValueError(f"analysis plan: {name} must be a list of selector strings, got {value!r}")

    def role(self, claim: str, condition: str, case: str) -> str:
        """"primary", "family" or "descriptive" for the case ``case`` of claim ``claim`` under
        ``condition``."""
        if self.primary is not None and matches(self.primary, claim, condition, case):
            return "primary"
        if any(matches(s, claim, condition, case) for s in self.descriptive):
            return "descriptive"
        if self.family is None or any(matches(s, claim, condition, case) for s in self.family):
            return "family"
        return "descriptive"

    def describe(self, n_primary: int, n_family: int) -> str:
        """The correction in words, as the report names it."""
        level = f"α = {self.alpha:g}"
        holm = (f"Holm's step-down correction over {n_family} case{'s' if n_family != 1 else ''} at {level}"
                if n_family else "no other case judged")
        where = f" (plan: {self.source}" + (f", following {self.preregistration}" if self.preregistration else "") + ")"
        if self.primary is not None:
            found = "" if n_primary else ", not found in these data"
            return f"primary effect {self.primary} at full {level}{found}; {holm} for the rest{where}"
        return f"{holm}{where}"


def matches(selector: str, claim: str, condition: str, case: str) -> bool:
    """Whether ``CLAIM[/CONDITION[/CASE]]`` (fnmatch patterns) names this case."""
    parts = selector.split("/", 2)
    return all(fnmatch.fnmatchcase(value, pattern) for value, pattern in zip((claim, condition, case), parts,
                                                                              strict=False))


def _from_table(table: Any, source: str) -> Plan:
    if not isinstance(table, dict):
        raise ValueError(f"{source}: [analysis] must be a table, got {type(table).__name__}")
    unknown = sorted(set(table) - _KEYS)
    if unknown:
        raise ValueError(f"{source}: unknown analysis setting(s) {unknown}; allowed: {sorted(_KEYS)}")
    kwargs: dict[str, Any] = {"source": source}
    for name in ("family", "descriptive"):
        if name in table:
            value = table[name]
            if isinstance(value, str):
                value = [value]
            if not isinstance(value, list):
                raise ValueError(f"{source}: {name} must be a list of selectors, got {value!r}")
            kwargs[name] = tuple(value)
    for name in ("alpha", "decisive_seeds", "primary", "preregistration", "n_resamples"):
        if name in table:
            kwargs[name] = table[name]
    if "alpha" in kwargs and isinstance(kwargs["alpha"], int | float) and not isinstance(kwargs["alpha"], bool):
        kwargs["alpha"] = float(kwargs["alpha"])
        if not math.isfinite(kwargs["alpha"]):
            raise ValueError(f"{source}: alpha must be finite, got {table['alpha']!r}")
    if "preregistration" in kwargs and not isinstance(kwargs["preregistration"], str):
        raise ValueError(f"{source}: preregistration must be a file name, got {kwargs['preregistration']!r}")
    try:
        return Plan(**kwargs)
    except ValueError as exc:
        raise ValueError(f"{source}: {exc}") from None


MAX_PLAN_BYTES = 1_000_000  # a plan is a few lines; a huge file is not read into memory


def _read_toml(path: Path) -> dict[str, Any]:
    if path.is_symlink() or not path.is_file():
        raise ValueError(f"{path}: an analysis plan must be a regular file")
    if path.stat().st_size > MAX_PLAN_BYTES:
        raise ValueError(f"{path}: {path.stat().st_size} bytes, more than an analysis plan holds ({MAX_PLAN_BYTES})")
    try:
        return tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ValueError(f"{path}: not readable as TOML ({exc})") from None


def load_plan(root: Path | str) -> Plan:
    """The plan of the report over ``root``: ``root/analysis.toml`` (its ``[analysis]`` table, or its top
    level), else the default (Holm over every judged case). A plan that does not parse or names an unknown
    setting is an error naming the file."""
    plan_file = Path(root) / PLAN_FILE
    if plan_file.exists() or plan_file.is_symlink():
        data = _read_toml(plan_file)
        return _from_table(data.get("analysis", data), PLAN_FILE)
    return Plan()

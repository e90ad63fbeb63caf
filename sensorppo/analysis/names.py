"""Names, orders and colours that the figures, the report and the claim checks share.

Encoders keep one order, one display name and one colour everywhere, so a figure can be read beside a
table or another figure. This module imports no plotting library: the tables and the claim checks use it
without matplotlib.
"""

from __future__ import annotations

import re
from collections.abc import Iterable

FULL = "none"
"""The failure condition of full observability; every other condition is partial."""

ENCODER_ORDER = ("mlp", "gru", "lstm", "lru", "transformer", "gtrxl", "units", "mamba", "linoss")
ENCODER_LABELS = {
    "mlp": "MLP", "gru": "GRU", "lstm": "LSTM", "lru": "LRU", "transformer": "Transformer",
    "gtrxl": "GTrXL", "units": "UniTS", "mamba": "Mamba", "linoss": "LinOSS",
}
# Paper order: task complexity roughly increasing.
ENV_ORDER = ("HalfCheetah-v4", "Hopper-v4", "Walker2d-v4", "Ant-v4")
PAPER_TASKS = ("HalfCheetah", "Hopper", "Walker2d", "Ant")
"""The paper's four MuJoCo tasks (Section 5); any version of one, without constructor kwargs, is the paper's."""
PAPER_ENCODERS = ("mlp", "gru", "lru", "transformer", "gtrxl", "units")
"""The encoders the paper trains (LSTM, Mamba and LinOSS are this package's additions)."""
_PAPER_ENV = re.compile(r"(" + "|".join(PAPER_TASKS) + r")-v[0-9]+")

_TAB10 = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd",
          "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22", "#17becf")
PALETTE: tuple[tuple[float, float, float], ...] = tuple(
    (int(h[1:3], 16) / 255, int(h[3:5], 16) / 255, int(h[5:7], 16) / 255) for h in _TAB10)
"""matplotlib's ``tab10`` colours as RGB in [0, 1] (the same floats ``get_cmap("tab10").colors`` gives)."""


def encoder_order(names: Iterable[str]) -> list[str]:
    """Known encoders in the fixed order, then any others alphabetically."""
    names = set(names)
    return [e for e in ENCODER_ORDER if e in names] + sorted(names - set(ENCODER_ORDER))


def env_order(names: Iterable[str]) -> list[str]:
    """Paper environments in the paper's order, then any others alphabetically."""
    names = set(names)
    return [e for e in ENV_ORDER if e in names] + sorted(names - set(ENV_ORDER))


def condition_order(names: Iterable[str]) -> list[str]:
    """Failure conditions with full observability ("none") first, then the others alphabetically."""
    names = set(names)
    return ([FULL] if FULL in names else []) + sorted(names - {FULL})


def encoder_label(name: str) -> str:
    """Display name of an encoder (its registry name when it has none, e.g. ``mlp-cleanrl``)."""
    return ENCODER_LABELS.get(name, name)


def encoder_color(name: str) -> tuple[float, float, float]:
    """A fixed colour per encoder: known encoders by position, any other name (a newly registered
    encoder, a preset variant) by a stable sum of its characters, so it is the same in every run."""
    if name in ENCODER_ORDER:
        return PALETTE[ENCODER_ORDER.index(name) % len(PALETTE)]
    return PALETTE[sum(map(ord, name)) % len(PALETTE)]


def is_paper_env(label: str) -> bool:
    """Whether an env label (:func:`sensorppo.analysis.runs.env_label`) is one of the paper's tasks: a
    registered id such as ``Hopper-v4`` with no constructor kwargs (a label with kwargs is another env)."""
    return bool(_PAPER_ENV.fullmatch(str(label)))


def short_condition(failure: str) -> str:
    """A condition as a figure names it: a condition file's path shortened to its file name
    (``/long/path/arm.toml+hold`` -> ``arm.toml+hold``), so long paths do not run into the next title."""
    return re.split(r"[/\\]", str(failure))[-1]


def condition_title(failure: str, verb: str = "") -> str:
    """Panel title: "full observability" or "partial observability (<failure preset>)", after ``verb``; a
    condition file is named by its file name (:func:`short_condition`)."""
    what = "full observability" if failure == FULL else f"partial observability ({short_condition(failure)})"
    return f"{verb} {what}".strip()

"""Names, orders and colours that the figures, the report and the claim checks share.

Encoders keep one order, one display name and one colour everywhere, so a figure can be read beside a
table or another figure. This module imports no plotting library: the tables and the claim checks use it
without matplotlib.
"""

from __future__ import annotations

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


def condition_title(failure: str, verb: str = "") -> str:
    """Panel title: "full observability" or "partial observability (<failure preset>)", after ``verb``."""
    what = "full observability" if failure == FULL else f"partial observability ({failure})"
    return f"{verb} {what}".strip()

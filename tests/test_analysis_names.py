"""Names, orders and colours shared by figures, report and claims: one place, no matplotlib."""

from __future__ import annotations

import subprocess
import sys

from sensorppo.analysis import names
from sensorppo.encoders import known_encoders


def _imports_matplotlib(module: str) -> bool:
    code = f"import sys, {module}; print('matplotlib' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return out.stdout.strip() == "True"


def test_names_and_claims_do_not_import_matplotlib():
    assert not _imports_matplotlib("sensorppo.analysis.names")
    assert not _imports_matplotlib("sensorppo.analysis.claims")


def test_palette_is_matplotlibs_tab10():
    import matplotlib.pyplot as plt

    assert names.PALETTE == tuple(plt.get_cmap("tab10").colors)


def test_every_registered_encoder_has_a_place_a_label_and_a_colour():
    registered = known_encoders()
    assert set(registered) <= set(names.ENCODER_ORDER) == set(names.ENCODER_LABELS)
    assert names.encoder_order(registered) == [e for e in names.ENCODER_ORDER if e in registered]
    colours = [names.encoder_color(e) for e in names.ENCODER_ORDER]
    assert colours == list(names.PALETTE[: len(colours)])
    assert names.encoder_label("gtrxl") == "GTrXL"


def test_unknown_encoders_get_a_deterministic_fallback():
    assert names.encoder_label("mlp-cleanrl") == "mlp-cleanrl"
    assert names.encoder_color("mlp-cleanrl") == names.PALETTE[sum(map(ord, "mlp-cleanrl")) % 10]
    assert names.encoder_order(["zeta", "gru", "alpha", "mlp"]) == ["mlp", "gru", "alpha", "zeta"]


def test_orders_and_titles():
    assert names.env_order(["Ant-v4", "Foo-v0", "Hopper-v4"]) == ["Hopper-v4", "Ant-v4", "Foo-v0"]
    assert names.condition_order(["paper", "none", "mixed"]) == ["none", "mixed", "paper"]
    assert names.condition_title("none", "trained under") == "trained under full observability"
    assert names.condition_title("paper") == "partial observability (paper)"


def test_figures_and_claims_use_these_names():
    from sensorppo.analysis import claims, figures

    assert figures.encoder_color is names.encoder_color and claims.encoder_label is names.encoder_label
    assert claims.FULL == names.FULL

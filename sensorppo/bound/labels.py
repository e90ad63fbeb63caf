"""What each constant of the bound is worth: certified, a lower bound, an approximation, or given.

The theorem asks for suprema (B_i, L_pi, L_Q), stationary quantities (pi_x, h_i) and the augmented
chain's mixing time tau. Each value the bound is evaluated at carries one label:

- ``certified``: provably what the theorem asks for, or on its safe side (the exact pi_x of the failure
  model; B_i = obs_clip, since normalized features are clipped to +-obs_clip);
- ``lower bound``: can only understate the quantity (maxima over sampled points for a supremum, the
  mask chain's tau for the augmented chain's), so a bound built from it is optimistic;
- ``approximation``: may err either way (sample means, a learned critic, the ln4/min(gap) shortcut);
- ``given``: given on the command line and used as is.
"""

from __future__ import annotations

CERTIFIED = "certified"
LOWER_BOUND = "lower bound"
APPROXIMATION = "approximation"
GIVEN = "given"
LABELS = (CERTIFIED, LOWER_BOUND, APPROXIMATION, GIVEN)

LEGEND = (
    "certified: provably valid; lower bound: can only understate (the bound is then optimistic); "
    "approximation: may err either way; given: used as given"
)

_TAU = {"exact": LOWER_BOUND, "spectral": APPROXIMATION, "given": GIVEN}


def tau_label(tau_source: str) -> str:
    """The label of the tau from ``tau_source`` (exact mask-chain t_mix, the spectral shortcut, or given)."""
    if tau_source not in _TAU:
        raise ValueError(f"tau_source must be one of {sorted(_TAU)}, got {tau_source!r}")
    return _TAU[tau_source]


def labelled(estimate_label: str, given: bool) -> str:
    """``GIVEN`` for a value given on the command line, else the label of the estimate it replaces."""
    return GIVEN if given else estimate_label

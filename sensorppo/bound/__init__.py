"""The robustness bound of the paper's Theorem 5.1 as a computable object.

- :mod:`sensorppo.bound.theorem`: closed forms (``compute_bound`` -> ``BoundTerms``), the Bernstein tail.
- :mod:`sensorppo.bound.estimate`: estimators of B_i, h_i, L_pi, L_Q and the mask chain's tau.
- :mod:`sensorppo.bound.measure`: measured full-vs-masked degradation with bootstrap intervals.
- :mod:`sensorppo.bound.sweep`: the bound over failure severities and its figure.
- :mod:`sensorppo.bound.run_estimate`: all constants from a trained run (Markov policies).
- :mod:`sensorppo.bound.cli`: ``BoundArgs`` and ``run_bound`` behind ``sensorppo bound``.

See docs/bound.md.
"""

from sensorppo.bound.estimate import (
    PolicyLipschitz,
    QLipschitz,
    estimate_B_h,
    lipschitz_policy,
    lipschitz_q,
    mujoco_q_lookahead,
    tau_for_mask_chain,
)
from sensorppo.bound.measure import PolicyRollout, measured_degradation
from sensorppo.bound.run_estimate import bound_from_run
from sensorppo.bound.sweep import sweep_figure, sweep_severities
from sensorppo.bound.theorem import (
    BoundTerms,
    bernstein_tail,
    bernstein_u,
    bernstein_u_exact,
    compute_bound,
)

__all__ = [
    "BoundTerms",
    "PolicyLipschitz",
    "PolicyRollout",
    "QLipschitz",
    "bernstein_tail",
    "bernstein_u",
    "bernstein_u_exact",
    "bound_from_run",
    "compute_bound",
    "estimate_B_h",
    "lipschitz_policy",
    "lipschitz_q",
    "measured_degradation",
    "mujoco_q_lookahead",
    "sweep_figure",
    "sweep_severities",
    "tau_for_mask_chain",
]

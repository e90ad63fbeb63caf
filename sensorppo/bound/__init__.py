"""The robustness bound of the paper's Theorem 5.1 as a computable object.

- :mod:`sensorppo.bound.theorem`: closed forms (``compute_bound`` -> ``BoundTerms``), the Bernstein tail.
- :mod:`sensorppo.bound.estimate`: estimators of B_i, h_i, L_pi, L_Q and the mask chain's tau.
- :mod:`sensorppo.bound.measure`: measured full-vs-masked degradation with bootstrap intervals.
- :mod:`sensorppo.bound.sweep`: the bound over failure severities and its figure.
- :mod:`sensorppo.bound.labels`: what each value is worth (certified, lower bound, approximation, given).
- :mod:`sensorppo.bound.run_session`: one seed of a trained Markov-policy run, opened for the estimators.
- :mod:`sensorppo.bound.run_estimate`: the constants from a run, and the bound from those constants.
- :mod:`sensorppo.bound.args`: ``BoundArgs`` and its per-sensor list rules.
- :mod:`sensorppo.bound.cli`: ``run_bound`` and the printout behind ``sensorppo bound``.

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
from sensorppo.bound.run_estimate import RunConstants, bound_from_constants, bound_from_run, estimate_constants
from sensorppo.bound.run_session import RunSession, open_run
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
    "RunConstants",
    "RunSession",
    "bernstein_tail",
    "bernstein_u",
    "bernstein_u_exact",
    "bound_from_constants",
    "bound_from_run",
    "compute_bound",
    "estimate_B_h",
    "estimate_constants",
    "lipschitz_policy",
    "lipschitz_q",
    "measured_degradation",
    "mujoco_q_lookahead",
    "open_run",
    "sweep_figure",
    "sweep_severities",
    "tau_for_mask_chain",
]

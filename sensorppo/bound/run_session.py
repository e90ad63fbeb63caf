"""One seed of a trained Markov-policy run, opened for the bound: the agent as numpy/torch functions, the
frozen observation path of training, the failure model and the envs that the rollouts run in.

:func:`open_run` loads the run (``sensorppo.checkpoint.load_run`` by default) and returns a
:class:`RunSession`; close it, or use it as a context manager, to close its envs.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from sensorppo.bound.args import FAILURE_OVERRIDES, BoundArgs
from sensorppo.bound.estimate import mujoco_snapshot
from sensorppo.bound.measure import PolicyRollout
from sensorppo.envs.running_stats import BatchedRunningMeanStd
from sensorppo.failure import FailureParams, FailureSettings, resolve_failure
from sensorppo.failure.layouts import STATIC_PRESETS
from sensorppo.failure.settings import resolve_params
from sensorppo.util import counted


def _require_markov(cfg: Any, agent: Any, run_dir: str | Path) -> None:
    stateless = getattr(agent, "stateless", None)
    if stateless is None:
        stateless = cfg.encoder == "mlp"
    if not stateless:
        raise ValueError(
            f"the bound applies to a Markov policy pi(.|o_t) on the current observation (the MLP encoder); "
            f"run {run_dir} uses encoder {cfg.encoder!r}, whose action depends on the observation history, "
            "so the theorem's Lipschitz assumption does not apply to it. Its measured degradation is still "
            "available through sensorppo.bound.measure.measured_degradation (see docs/bound.md)."
        )


def _require_box_actions(cfg: Any, run_dir: str | Path) -> None:
    """The theorem's L_pi and L_Q are Lipschitz constants over a continuous action space."""
    if getattr(cfg, "action_space", "box") != "box":
        raise ValueError(
            f"the bound needs a continuous (Box) action space: L_pi and L_Q are Lipschitz constants of the "
            f"action and of Q in the action; run {run_dir} acts on a {cfg.env} Discrete action space "
            f"(action_space={cfg.action_space!r}), so sensorppo bound does not estimate its constants"
        )


def _seed_fn(
    method: Callable[..., Any], agent: Any, k: int, n_seeds: int
) -> Callable[[torch.Tensor], torch.Tensor]:
    """Seed k's output of an ensemble method taking ``x [T, K, B, D]``, for inputs ``[N, D]``."""

    device = getattr(agent, "device", torch.device("cpu"))  # the estimators work on the CPU; the agent may not

    def f(x: torch.Tensor) -> torch.Tensor:
        n = x.shape[0]
        xx = x.to(device=device, dtype=torch.float32)[None, None].expand(1, n_seeds, n, x.shape[1]).contiguous()
        start = torch.ones(1, n_seeds, n, dtype=torch.bool, device=device)
        out, _ = method(xx, agent.initial_state(n), start)
        return out[0, k].to(x.device)  # differentiable, so Jacobians flow back to the CPU input

    return f


def require_zeroing(settings: FailureSettings, what: str) -> None:
    """Refuse failure settings the theorem does not cover: a fault other than ``zero`` (the theorem's
    perturbation is a failed feature set to 0) and the static presets (features hidden for good, which the
    estimate's single pi_x for all sensors cannot express)."""
    if not settings.fault_spec.is_zero:
        raise ValueError(
            f"the bound (Theorem 5.1) is stated for failed features set to 0, but {what} uses fault "
            f"{settings.fault!r}, whose faulty readings are not 0: the theorem's h_i = |h_i(S)| does not bound "
            "that perturbation. Take the bound for zeroing with a condition without a fault (e.g. --failure "
            "paper); see docs/bound.md")
    if settings.preset in STATIC_PRESETS:
        raise ValueError(
            f"{what} uses the static preset {settings.preset!r}, which hides features for good (pi_x = 0 for "
            "them); the bound's estimate takes one pi_x for all sensors. Give --failure with another preset")
    if settings.file is not None and not settings.resolve().zeroes_faults:
        raise ValueError(
            f"the bound (Theorem 5.1) is stated for failed features set to 0, but {what} gives groups a fault "
            "other than zero in its file; take the bound for a condition whose groups all read 0 (docs/bound.md)")


def run_failure(args: BoundArgs, cfg: Any) -> FailureParams:
    """The run's training failure model, with the preset and overrides of ``args`` taking precedence.

    A run trained with full observations (``none``) is held against the paper's failures by default:
    under ``none`` nothing is ever masked and the bound is trivially 0. Settings the theorem does not
    cover (a fault other than zero, a static preset) are refused (:func:`require_zeroing`).
    """
    if args.failure is None and getattr(cfg, "failure_file", None) is not None:
        # Trained under a condition file: its recorded content, not the file (which may be gone).
        require_zeroing(cfg.failure_settings, f"the run (trained under {cfg.failure!r})")
        given = {name: getattr(args, name) for name in FAILURE_OVERRIDES}
        return resolve_params(cfg.failure_settings.resolve(), given)
    trained = "paper" if cfg.failure == "none" else cfg.failure
    preset = args.failure if args.failure is not None else trained
    if args.failure is not None:
        require_zeroing(FailureSettings(preset=args.failure), f"--failure {args.failure!r}")
    else:
        settings = getattr(cfg, "failure_settings", None) or FailureSettings(preset=trained)
        require_zeroing(settings, f"the run (trained under {settings.condition!r})")
    overrides = {}
    for name in FAILURE_OVERRIDES:
        value = getattr(args, name)
        if value is None and args.failure is None:
            value = getattr(cfg, name, None)  # the run's own overrides belong to the run's own preset
        if value is not None:
            overrides[name] = value
    return resolve_failure(preset, **overrides)


def _obs_stats(obs_rms: Any) -> tuple[np.ndarray, np.ndarray]:
    """Mean and var [K, obs_dim] from a {"mean", "var"} dict, an object with .mean/.var, or a pair."""
    if isinstance(obs_rms, dict):
        mean, var = obs_rms["mean"], obs_rms["var"]
    elif hasattr(obs_rms, "mean") and hasattr(obs_rms, "var") and not isinstance(obs_rms, np.ndarray):
        mean, var = obs_rms.mean, obs_rms.var
    else:
        mean, var = obs_rms
    mean, var = np.asarray(mean, dtype=np.float64), np.asarray(var, dtype=np.float64)
    if mean.ndim != 2 or mean.shape != var.shape:
        raise ValueError(f"obs_rms mean/var must both be [K, obs_dim], got {mean.shape} and {var.shape}")
    return mean, var


def frozen_normalizer(mean: np.ndarray, var: np.ndarray, obs_clip: float) -> Callable[[np.ndarray], np.ndarray]:
    """The training pipeline's observation path with frozen statistics ``mean``, ``var`` [obs_dim].

    As ``EnvPipeline`` does: ``BatchedRunningMeanStd.normalize``, cast to float32, clip to +-obs_clip. The
    result is returned as float64 for the estimators; it takes one observation [obs_dim] or a batch [N, obs_dim].
    """
    rms = BatchedRunningMeanStd(1, (len(mean),))
    rms.load_state_dict({"mean": np.asarray(mean)[None], "var": np.asarray(var)[None], "count": np.ones(1)})

    def normalize(obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float64)
        norm = rms.normalize(obs).reshape(obs.shape).astype(np.float32)
        return np.clip(norm, -obs_clip, obs_clip).astype(np.float64)

    return normalize


def stored_return_std(loaded: Any, k: int, which: str) -> float | None:
    """The reward normalizer's std sqrt(var + 1e-8) of seed k: from the loaded run when it carries the
    statistics, else from the checkpoint file's pipeline state; None when neither has them."""
    held = (getattr(loaded, n, None) for n in ("ret_rms", "return_rms"))
    rms = next((r for r in held if r is not None), None)
    run_dir = getattr(loaded, "run_dir", None)
    if rms is None and run_dir is not None:
        from sensorppo.checkpoint import load_checkpoint, run_file

        path = run_file(run_dir, which)
        if path.exists():
            rms = load_checkpoint(path).get("pipeline", {}).get("ret_rms")
    if rms is None:
        return None
    var = rms["var"] if isinstance(rms, dict) else getattr(rms, "var", rms)
    return float(np.sqrt(np.asarray(var, dtype=np.float64).reshape(-1)[k] + 1e-8))


def _default_load(trust: bool = False) -> Callable[..., Any]:
    import functools

    from sensorppo.checkpoint import load_run

    return functools.partial(load_run, trust=trust) if trust else load_run


@dataclass
class RunSession:
    """Seed ``seed_index`` of a loaded run and what the bound's estimators and rollouts need."""

    run_dir: str
    loaded: Any
    """What the loader returned (``.config``, ``.agent``, ``.obs_rms`` and the reward statistics)."""
    which: str
    seed_index: int
    gamma: float
    params: FailureParams
    """The failure model the bound is taken under."""
    obs_dim: int
    policy_t: Callable[[torch.Tensor], torch.Tensor]
    """Seed k's policy mean on inputs [N, D_in] (differentiable)."""
    value_t: Callable[[torch.Tensor], torch.Tensor]
    """Seed k's critic on inputs [N, D_in], in normalized-reward units."""
    normalize: Callable[[np.ndarray], np.ndarray]
    env: Any
    look_env: Any
    """A second env instance for the one-step look-ahead (its state is overwritten on every call)."""
    max_steps: int = 1000
    """Step limit per episode."""

    @property
    def cfg(self) -> Any:
        """The run's training config."""
        return self.loaded.config

    @property
    def append_mask(self) -> bool:
        """Whether the policy input is the features followed by the mask bits."""
        return bool(self.cfg.mask_appended)

    def policy_np(self, x: np.ndarray) -> np.ndarray:
        """The deterministic (mean) action [N, A] for inputs [N, D_in]."""
        with torch.no_grad():
            return self.policy_t(torch.as_tensor(x, dtype=torch.float32)).double().numpy()

    def value_np(self, x: np.ndarray) -> np.ndarray:
        """The critic's value [N] for inputs [N, D_in], in normalized-reward units."""
        with torch.no_grad():
            return self.value_t(torch.as_tensor(x, dtype=torch.float32)).double().numpy().reshape(-1)

    def rollout(self, params: FailureParams | None = None, snapshots: bool = False) -> PolicyRollout:
        """Episodes of this seed's mean-action policy under ``params`` (default: the session's model)."""
        return PolicyRollout(
            self.env, self.policy_np, self.normalize, self.params if params is None else params,
            self.append_mask, max_steps=self.max_steps,
            failure_start=getattr(self.cfg, "failure_start", "stationary"),
            snapshot=(lambda: mujoco_snapshot(self.env)) if snapshots else None,
        )

    def describe(self) -> dict[str, Any]:
        """The run's identification for the bound's JSON (``"run"``)."""
        cfg = self.cfg
        return {"run_dir": self.run_dir, "env": cfg.env, "encoder": cfg.encoder, "which": self.which,
                "seed": cfg.seed + self.seed_index, "gamma": self.gamma, "failure": self.params.describe(),
                "policy_input": "features + mask bits" if self.append_mask else "features"}

    def close(self) -> None:
        """Close both envs."""
        self.env.close()
        self.look_env.close()

    def __enter__(self) -> RunSession:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_run(run_dir: str | Path, args: BoundArgs | None = None, load: Callable[..., Any] | None = None
             ) -> RunSession:
    """Load ``run_dir`` (``args.which``), check that its policy is Markov and open seed ``args.seed_index``.

    ``load(run_dir, which=...)`` defaults to ``sensorppo.checkpoint.load_run``. The failure model is the
    run's training one unless ``args`` replaces it; gamma is the run's unless ``args.gamma`` is given.
    """
    from sensorppo.envs.pipeline import make_env

    args = args if args is not None else BoundArgs()
    loader = load if load is not None else _default_load(args.trust_checkpoint)
    loaded = loader(run_dir, which=args.which) if args.device == "cpu" else loader(run_dir, which=args.which,
                                                                                    device=args.device)
    cfg, agent = loaded.config, loaded.agent
    _require_box_actions(cfg, run_dir)
    _require_markov(cfg, agent, run_dir)
    mean, var = _obs_stats(loaded.obs_rms)
    n_seeds, obs_dim = mean.shape
    k = args.seed_index
    if not 0 <= k < n_seeds:
        raise ValueError(f"seed_index must be in 0..{n_seeds - 1} (the run has {counted(n_seeds, 'seed')}), got {k}")
    env, look_env = make_env(cfg.env_spec), make_env(cfg.env_spec)  # the run's env imports and kwargs
    if not hasattr(look_env.unwrapped, "data"):  # an env of the user's own, say: no simulator state to restore
        env.close()
        look_env.close()
        raise ValueError(f"{run_dir}: the bound's constants are estimated by one-step look-ahead from saved MuJoCo "
                         f"simulator states, and {cfg.env} ({type(look_env.unwrapped).__name__}) is not a MuJoCo "
                         f"env; give the constants instead (--L-Q, --L-pi, --B or --h, --pi-x or --failure)")
    return RunSession(
        run_dir=str(run_dir), loaded=loaded, which=args.which, seed_index=k,
        gamma=float(args.gamma if args.gamma is not None else cfg.gamma), params=run_failure(args, cfg),
        obs_dim=obs_dim, policy_t=_seed_fn(agent.policy_mean, agent, k, n_seeds),
        value_t=_seed_fn(agent.value, agent, k, n_seeds), normalize=frozen_normalizer(mean[k], var[k], cfg.obs_clip),
        env=env, look_env=look_env, max_steps=args.max_steps,
    )

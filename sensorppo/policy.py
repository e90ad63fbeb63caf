"""A trained policy of one seed, acting on raw environment observations: ``sensorppo.load(RUN_DIR)``.

The policy applies what the training pipeline applied before the agent saw an observation: the run's
frozen normalization statistics (this seed's row), clipping to ``±obs_clip``, zeroing failed features
and, when the run appended it, the 0/1 mask. It does so by calling the pipeline's own code
(:meth:`sensorppo.envs.pipeline.EnvPipeline._process`, which calls
:func:`sensorppo.failure.settings.apply_mask`), so a deployed policy sees exactly what it was trained on.

The run's agent holds K seeds stacked along a leading axis; :func:`load` slices the chosen seed's
parameters out and builds a one-seed agent with the same config. Example (``run_dir``: a trained run)::

    >>> import numpy as np
    >>> import sensorppo
    >>> policy = sensorppo.load(run_dir)                  # the run's first seed, model.pt
    >>> state = policy.initial_state(2)                   # memory for 2 parallel streams
    >>> obs = np.zeros((2, policy.obs_dim))               # raw observations, one row per stream
    >>> mask = np.ones((2, policy.obs_dim))               # 1 = sensor working, 0 = failed
    >>> start = np.array([True, True])                    # first step of an episode: memory reset
    >>> action, state = policy.act(obs, mask, state, episode_start=start)
    >>> action.shape == (2, policy.act_dim)
    True

Actions are the policy mean by default (``deterministic=False`` samples the Gaussian); like training,
the policy does not clip them: clip to the env's action space before stepping. For a run on a
``Discrete(n)`` action space (``policy.discrete``; ``act_dim`` is then n) ``act`` returns ``[n_streams]``
int64 actions: the argmax of the logits, or a categorical sample with ``deterministic=False``;
:meth:`Policy.logits` gives the logits themselves.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from sensorppo.agent import Agent
from sensorppo.checkpoint import LoadedRun, build_agent, load_run
from sensorppo.config import TrainConfig
from sensorppo.devices import resolve_device
from sensorppo.envs.custom import EnvSpec
from sensorppo.envs.pipeline import EnvPipeline, make_env
from sensorppo.envs.running_stats import BatchedRunningMeanStd
from sensorppo.failure.group_faults import feature_faults

NumpyState = dict[str, np.ndarray]
CRITIC_PREFIX = "critic_"
"""Prefix of the critic encoder's state keys (only runs with a separate critic encoder carry any)."""


def failed_seeds(run_dir: str | Path) -> dict[int, str]:
    """Seeds frozen during training, with the reason: evaluation's own rule (``status.json``)."""
    from sensorppo.analysis.evaluate import failed_seeds as read

    return read(run_dir)


class _ObservedReadings:
    """What failed sensors report for a run trained under a fault mode other than ``zero`` (hold, noise,
    drift): training simulated those readings; a deployed policy is given the real ones, in the caller's
    observation, so they are shown as observed (normalized and clipped like every feature). Features of
    groups whose mode is ``zero`` (fault modes per group) read 0 when failed, as in training."""

    def __init__(self, zeroed: np.ndarray):
        self.zeroed = zeroed  # [d] bool: the feature's failure mode is zero

    def readings(self, norm: np.ndarray, mask: np.ndarray, rows: np.ndarray | None = None,
                 dist: object = None) -> np.ndarray:
        return np.where(self.zeroed, np.float32(0.0), norm)


def failed_features_zeroed(params: object, obs_dim: int) -> np.ndarray:
    """``[obs_dim]`` bool: which features read 0 when failed (their group's fault mode is ``zero``)."""
    fault = getattr(params, "fault", None)
    if fault is None or getattr(params, "zeroes_faults", fault.is_zero):
        return np.ones(obs_dim, dtype=bool)
    if not getattr(params, "group_faults", ()):
        return np.full(obs_dim, fault.is_zero, dtype=bool)
    return np.array([spec.is_zero for spec in feature_faults(params, obs_dim)], dtype=bool)


class _FrozenObservations:
    """The pipeline's observation processing with its statistics frozen, for one seed.

    :meth:`process` is :meth:`EnvPipeline._process` itself, bound to this object's attributes (the
    statistics, clip, mask setting and fault readings), so there is one implementation of what an agent sees.
    """

    _process = EnvPipeline._process

    def __init__(self, obs_rms: dict[str, np.ndarray], row: int, obs_clip: float, append_mask: bool,
                 zeroed: np.ndarray | None = None, nan_as_failure: bool = False):
        self.obs_rms = BatchedRunningMeanStd(1, (obs_rms["mean"].shape[1],))
        self.obs_rms.load_state_dict({key: np.asarray(obs_rms[key])[row : row + 1]
                                      for key in ("mean", "var", "count")})
        self.frozen = True
        self.obs_clip = obs_clip
        self.append_mask = append_mask
        # ``zeroed`` [d]: which failed features read 0 (None: all of them, the paper's model).
        self.faults = None if zeroed is None or zeroed.all() else _ObservedReadings(zeroed)
        # Delays and sample periods belong to the sensors: a deployed policy takes the readings as they come.
        self.timing = None
        self.nan_as_failure = nan_as_failure  # a non-finite reading is a failed sensor, as in training

    def process(self, raw: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """``raw`` [n, d] float64 and ``mask`` [n, d] float32 -> the agent's input [n, d or 2d] float32."""
        return self._process(raw, mask)


def single_seed_agent(run: LoadedRun, index: int, seed: int) -> Agent:
    """A one-seed agent holding slot ``index`` of ``run.agent`` (built from the run's config).

    Every parameter and persistent buffer of an ensemble agent leads with the seed axis K; the slot's
    slice of each is loaded into an agent built for the one seed."""
    k = run.agent.k
    full = run.agent.state_dict()
    for name, value in full.items():
        if value.dim() == 0 or value.shape[0] != k:
            raise ValueError(f"{run.run_dir}: {name} has shape {list(value.shape)}, without the leading seed "
                             f"axis of size {k}; cannot take one seed out of this agent")
    cfg = dataclasses.replace(run.config, seed=seed, num_seeds=1)
    agent = build_agent(cfg, run.in_dim, run.act_dim)
    agent.load_state_dict({name: value[index : index + 1].clone() for name, value in full.items()})
    return agent.eval()


def policy_key(agent_key: str) -> str:
    """Agent state key (``a/h``, ``c/h``) -> policy state key (``h``, ``critic_h``)."""
    if agent_key.startswith("a/"):
        return agent_key[2:]
    if agent_key.startswith("c/"):
        return CRITIC_PREFIX + agent_key[2:]
    raise ValueError(f"unexpected agent state key {agent_key!r} (expected an 'a/' or 'c/' prefix)")


class Policy:
    """One seed of a trained run: raw observations and masks in, actions (and values) out, on NumPy arrays.

    Attributes: ``env_id`` (``env_spec``: with the run's env imports and kwargs; :meth:`make_env` makes it),
    ``encoder``, ``seed``, ``obs_dim`` (raw features d), ``act_dim`` (the number of actions for a discrete run),
    ``action_space`` (box or discrete) and ``discrete``, ``in_dim``
    (what the agent sees: d, or 2d with the mask appended), ``append_mask``, ``obs_clip``, ``config``
    (the run's :class:`~sensorppo.config.TrainConfig`), ``agent`` (the one-seed agent),
    ``obs_mean``/``obs_var`` (this seed's frozen normalization statistics), ``state_shapes`` and
    ``zero_failed`` (failed features replaced by 0, the paper's model; False for a run trained under a fault
    mode such as hold or drift, whose failed sensors' readings are shown as observed), ``zeroed_features``
    (``[obs_dim]`` bool, which failed features read 0: all, none, or with fault modes per group those of the
    zero-mode groups), ``nan_as_failure`` (the run trained with it: a non-finite reading counts as a failed
    sensor; otherwise one whose mask says the sensor works is an error). A sensor's delay or sample period
    belongs to the sensors: the policy takes the readings as they are delivered and adds no delay.
    """

    def __init__(self, run: LoadedRun, seed: int, which: str = "final", device: str = "cpu"):
        cfg = run.config
        if seed not in cfg.seeds:
            raise ValueError(f"seed {seed!r} is not a seed of {run.run_dir} (its seeds: "
                             f"{', '.join(str(s) for s in cfg.seeds)})")
        self.run_dir = Path(run.run_dir)
        self.which = which
        self.config: TrainConfig = cfg
        self.seed = int(seed)
        self.seed_index = cfg.seeds.index(seed)
        self.env_id, self.encoder = cfg.env, cfg.encoder
        self.in_dim, self.act_dim = run.in_dim, run.act_dim
        self.action_space = cfg.action_space  # box, or discrete (act_dim = number of actions)
        self.discrete = self.action_space == "discrete"
        self.obs_dim = int(np.asarray(run.obs_rms["mean"]).shape[1])
        self.append_mask = cfg.mask_appended
        self.obs_clip = float(cfg.obs_clip)
        self.global_step = run.global_step
        params = cfg.failure_settings.resolve()
        # Failed features are zeroed (the paper's model) unless the run trained under another fault mode; with
        # modes per group, only the features of zero-mode groups are zeroed and the others pass through.
        self.zeroed_features = failed_features_zeroed(params, self.obs_dim)
        self.zero_failed = bool(self.zeroed_features.all())
        # A non-finite reading counts as a failed sensor when the run trained so (else it is an error in act).
        self.nan_as_failure = bool(cfg.nan_as_failure)
        self._observations = _FrozenObservations(run.obs_rms, self.seed_index, self.obs_clip, self.append_mask,
                                                 self.zeroed_features, self.nan_as_failure)
        self.obs_mean = self._observations.obs_rms.mean[0].copy()
        self.obs_var = self._observations.obs_rms.var[0].copy()
        self.device = resolve_device(device)
        self.agent = single_seed_agent(run, self.seed_index, self.seed).to(self.device)
        self._agent_keys = list(self.agent.initial_state(1))
        self._keys = [policy_key(k) for k in self._agent_keys]
        # The actor alone gives the action; a separate critic encoder with memory must step along too.
        self._critic_state = any(k.startswith("c/") for k in self._agent_keys)
        self.state_shapes: dict[str, tuple[int, ...]] = {
            policy_key(k): tuple(v.shape[2:]) for k, v in self.agent.initial_state(1).items()}

    @property
    def env_spec(self) -> EnvSpec:
        """How the run made its env: id, modules imported first, constructor kwargs (from its config.json)."""
        return self.config.env_spec

    def make_env(self) -> gym.Env:
        """A fresh env as the run trained on (its ``--env-import`` modules imported, its ``--env-kwargs``
        passed), without sensorppo's wrappers: raw observations, for :meth:`act`."""
        return make_env(self.env_spec)

    def __repr__(self) -> str:
        return (f"Policy(env={self.env_id}, encoder={self.encoder}, seed={self.seed}, obs_dim={self.obs_dim}, "
                f"act_dim={self.act_dim}, action_space={self.action_space}, mask_appended={self.append_mask}, "
                f"run_dir={str(self.run_dir)!r})")

    # ---- state ----
    def initial_state(self, n: int) -> NumpyState:
        """Fresh memory for ``n`` parallel streams: ``{key: float32 [n, ...]}`` (``{}`` for the MLP)."""
        if not isinstance(n, int | np.integer) or n < 1:
            raise ValueError(f"n (the number of streams) must be an integer >= 1, got {n!r}")
        state = self.agent.initial_state(int(n))
        return {policy_key(k): v[0].cpu().numpy() for k, v in state.items()}

    # ---- acting ----
    def act(self, obs: np.ndarray, mask: np.ndarray | None = None, state: NumpyState | None = None,
            episode_start: np.ndarray | None = None, deterministic: bool = True,
            rng: np.random.Generator | torch.Generator | None = None) -> tuple[np.ndarray, NumpyState]:
        """One step for ``n`` streams: ``(action [n, act_dim] float32, next state)``; for a discrete run
        ``action`` is ``[n]`` int64 in ``[0, act_dim)``.

        Args:
            obs: raw env observations ``[n, obs_dim]`` (any float dtype).
            mask: 0/1 sensor mask ``[n, obs_dim]`` (1 = working); None = every sensor working.
            state: memory from :meth:`initial_state` or the previous call; None = fresh memory.
            episode_start: ``[n]`` bool, True where ``obs`` is the first observation of an episode (that
                stream's memory is reset first); None = no resets.
            deterministic: the policy mean (discrete: the argmax of the logits), as evaluation acts, if
                True; else a Gaussian (discrete: categorical) sample.
            rng: numpy or torch generator for the sample (None: a fresh, unseeded numpy generator).
        """
        action, _, state = self._step(obs, mask, state, episode_start, deterministic, rng, want_value=False)
        return action, state

    def act_and_value(self, obs: np.ndarray, mask: np.ndarray | None = None, state: NumpyState | None = None,
                      episode_start: np.ndarray | None = None, deterministic: bool = True,
                      rng: np.random.Generator | torch.Generator | None = None
                      ) -> tuple[np.ndarray, np.ndarray, NumpyState]:
        """:meth:`act` plus the critic's value ``[n]`` float32 (in the run's normalized-reward units)."""
        return self._step(obs, mask, state, episode_start, deterministic, rng, want_value=True)

    def logits(self, obs: np.ndarray, mask: np.ndarray | None = None, state: NumpyState | None = None,
               episode_start: np.ndarray | None = None) -> tuple[np.ndarray, NumpyState]:
        """The actor's raw output ``[n, act_dim]`` float32 and the next state: the logits of a discrete run
        (the Gaussian mean of a continuous one)."""
        out, _, state = self._forward(obs, mask, state, episode_start, want_value=False)
        return out.cpu().numpy(), state

    def preprocess(self, obs: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
        """What the agent sees for raw ``obs`` and ``mask``: ``[n, in_dim]`` float32."""
        raw, m = self._check_obs(obs, mask)
        return self._observations.process(raw, m)

    def _step(self, obs, mask, state, episode_start, deterministic, rng, want_value):
        mean, values, new_state = self._forward(obs, mask, state, episode_start, want_value)
        n = mean.shape[0]
        with torch.no_grad():
            if deterministic:
                action = self.agent.deterministic(mean)
            elif self.discrete:
                action = self.agent.sample(mean, self._uniform(n, rng))
            else:
                action = mean + self.agent.log_std[0].exp() * self._noise(n, rng)
        return action.cpu().numpy(), values, new_state

    def _forward(self, obs, mask, state, episode_start, want_value):
        """The actor output ``[n, act_dim]`` (a tensor), the values ``[n]`` (or None) and the next state."""
        raw, m = self._check_obs(obs, mask)
        n = raw.shape[0]
        state = self.initial_state(n) if state is None else state
        self._check_state(state, n)
        start = self._check_start(episode_start, n)
        x = torch.as_tensor(self._observations.process(raw, m), device=self.device).view(1, 1, n, -1)
        st = {ak: torch.as_tensor(np.asarray(state[pk], dtype=np.float32), device=self.device).unsqueeze(0)
              for ak, pk in zip(self._agent_keys, self._keys, strict=True)}
        start_t = torch.as_tensor(start, device=self.device).view(1, 1, n)
        with torch.no_grad():
            if want_value or self._critic_state:
                mean, value, new = self.agent(x, st, start_t)
            else:
                mean, new = self.agent.policy_mean(x, st, start_t)
                value = None
            mean = mean.view(n, self.act_dim)
        new_state = {pk: new[ak][0].cpu().numpy() for ak, pk in zip(self._agent_keys, self._keys, strict=True)}
        values = None if value is None else value.view(n).cpu().numpy()
        return mean, values, new_state

    def _uniform(self, n: int, rng: np.random.Generator | torch.Generator | None) -> torch.Tensor:
        """``[n, act_dim]`` uniforms for a categorical sample (Gumbel-max, :meth:`Agent.sample`)."""
        return self._draw(n, rng, "uniform")

    def _noise(self, n: int, rng: np.random.Generator | torch.Generator | None) -> torch.Tensor:
        """``[n, act_dim]`` standard normals for a Gaussian sample."""
        return self._draw(n, rng, "normal")

    def _draw(self, n: int, rng: np.random.Generator | torch.Generator | None, kind: str) -> torch.Tensor:
        shape = (n, self.act_dim)
        if rng is None:
            rng = np.random.default_rng()
        if isinstance(rng, np.random.Generator):
            values = rng.random(shape) if kind == "uniform" else rng.standard_normal(shape)
            out = torch.as_tensor(values, dtype=torch.float32)
        elif isinstance(rng, torch.Generator):
            draw = torch.rand if kind == "uniform" else torch.randn
            out = draw(shape, generator=rng, device=rng.device)
        else:
            raise ValueError(f"rng must be a numpy.random.Generator, a torch.Generator or None, "
                             f"got {type(rng).__name__}")
        return out.to(self.device)

    # ---- checks: every message names the wrong value and what is allowed ----
    def _check_obs(self, obs: np.ndarray, mask: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        raw = np.asarray(obs, dtype=np.float64)
        d = self.obs_dim
        if raw.ndim != 2 or raw.shape[0] < 1 or raw.shape[1] != d:
            hint = ""
            if raw.ndim == 1 and raw.shape[0] == d:
                hint = "; add a batch axis: obs[None]"
            elif raw.ndim >= 1 and raw.shape[-1] == 2 * d:
                hint = ("; that looks like features with the mask appended (SensorFailure's default): pass "
                        "SensorFailure(env, append_mask=False) observations and info['sensor_mask'] as mask")
            raise ValueError(f"obs must be [n >= 1, {d}] raw {self.env_id} observations, got shape "
                             f"{list(raw.shape)}{hint}")
        if mask is None:
            m = np.ones(raw.shape, dtype=np.float32)
        else:
            m = np.asarray(mask, dtype=np.float32)
            if m.shape != raw.shape:
                raise ValueError(f"mask must have the shape of obs, {list(raw.shape)}, got {list(m.shape)}")
            if not np.isin(m, (0.0, 1.0)).all():
                bad = m[~np.isin(m, (0.0, 1.0))]
                raise ValueError(f"mask must hold 0 (failed) or 1 (working) only, got values such as "
                                 f"{bad[:3].tolist()}")
        bad_reading = ~np.isfinite(raw) & (m > 0)
        if bad_reading.any() and not self.nan_as_failure:
            row, col = (int(v[0]) for v in np.nonzero(bad_reading))
            raise ValueError(f"obs[{row}, {col}] = {raw[row, col]} is not a finite number, and its mask says the "
                             "sensor works; give mask 0 for a failed sensor (or load the policy of a run trained "
                             "with --nan-as-failure, where non-finite readings count as failed)")
        return raw, m

    def _check_state(self, state: NumpyState, n: int) -> None:
        if not isinstance(state, dict) or set(state) != set(self._keys):
            got = sorted(state) if isinstance(state, dict) else type(state).__name__
            raise ValueError(f"state must be a dict with keys {sorted(self._keys)} (from policy.initial_state(n) "
                             f"or the previous act), got {got}")
        for key, shape in self.state_shapes.items():
            got = tuple(np.shape(state[key]))
            if got != (n, *shape):
                raise ValueError(f"state[{key!r}] must be [{n}, {', '.join(map(str, shape))}] for n={n} streams, "
                                 f"got {list(got)}")

    @staticmethod
    def _check_start(episode_start: np.ndarray | None, n: int) -> np.ndarray:
        if episode_start is None:
            return np.zeros(n, dtype=bool)
        start = np.asarray(episode_start)
        if start.shape != (n,):
            raise ValueError(f"episode_start must be [{n}] (one flag per stream), got shape {list(start.shape)}")
        if start.dtype != bool and not np.isin(start, (0, 1)).all():
            raise ValueError(f"episode_start must be bool (or 0/1), got values {start.tolist()}")
        return start.astype(bool)


def load(run_dir: str | Path, seed: int | None = None, which: str = "final", device: str = "cpu",
         trust: bool = False, at: int | None = None, env_imports: Sequence[str] = ()) -> Policy:
    """Load one seed of a trained run as a :class:`Policy`.

    The model file is read with ``torch.load(weights_only=True)``: loading never runs code from it, and a
    file that would need anything but tensors and numpy values is refused with an error naming the type.

    Args:
        run_dir: a run directory written by ``sensorppo train``.
        seed: a training seed of the run (default: its first); seeds frozen in training are refused.
        which: ``final`` (``model.pt``) or ``last`` (``checkpoints/last.pt``, for unfinished runs).
        device: where the network runs (cpu, cuda, cuda:N, auto).
        trust: admit the earlier formats' numpy types in a file of any format; loading stays
            weights-only, so no file runs code (docs/security.md).
        at: the model the run kept at this step (``--keep-models-at``) instead of ``model.pt``.
        env_imports: modules the run's env needs imported, named by you: :meth:`Policy.make_env` imports
            nothing a run directory names unless it is named here (or elsewhere in this process).
    """
    from sensorppo.envs.custom import allow_env_imports

    allow_env_imports(list(env_imports))
    run = load_run(run_dir, which, device="cpu", trust=trust, at=at)  # slice on the CPU, then move the one-seed agent
    seeds = run.config.seeds
    seed = seeds[0] if seed is None else seed
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed not in seeds:
        raise ValueError(f"seed {seed!r} is not a seed of {run_dir} (its seeds: {', '.join(map(str, seeds))})")
    failed = failed_seeds(run_dir)
    if int(seed) in failed:
        healthy = [s for s in seeds if s not in failed]
        raise ValueError(f"seed {seed} of {run_dir} failed in training ({failed[int(seed)]}); healthy seeds: "
                         f"{', '.join(map(str, healthy)) or 'none'}")
    return Policy(run, int(seed), which=which if at is None else f"at {at}", device=device)


__all__ = ["Policy", "load", "single_seed_agent"]

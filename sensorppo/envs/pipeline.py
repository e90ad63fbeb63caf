"""K environments (one per seed) behind CleanRL's wrapper chain, batched over the seeds.

Per env, the observation and reward go through exactly what CleanRL's ``ppo_continuous_action`` chain
does (episode statistics on the raw reward -> clip action -> observation normalization -> clip ±10 ->
reward normalization -> clip ±10), with the sensor-failure mask applied to the *normalized* features and
the 0/1 mask appended after them (the mask bypasses normalization). A fault mode other than ``zero``
(``failure.fault``) supplies what the failed features report instead of 0, from per-env state (held
values, drift biases) and a per-env generator (``failure_rng(seed, stream=1)``), in normalized units and
clipped like the features. Delayed and slow sensors (``failure.timing``) report earlier readings of the
normalized features; with ``nan_as_failure`` a non-finite reading counts as that sensor failing
(:mod:`sensorppo.failure.observe`). The K envs' normalization and masking run as single vectorized numpy
operations instead of per-env Python wrappers, but each row only ever sees its own env's samples, so env
k behaves exactly as a lone wrapper chain would.

Autoreset follows gymnasium 0.29's SyncVectorEnv (what CleanRL was written for): when an episode ends,
the returned observation is the first observation of the next episode, and the normalization statistics
are updated with both the final and the reset observation.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from sensorppo.envs.batched_mujoco import make_batched_stepper
from sensorppo.envs.custom import EnvSpec
from sensorppo.envs.fast_mujoco import make_fast_stepper
from sensorppo.envs.making import action_space_kind, make_env  # noqa: F401 - re-exported: their long-time home
from sensorppo.envs.running_stats import BatchedRunningMeanStd
from sensorppo.envs.snapshot import restore_env, snapshot_env
from sensorppo.envs.workers import WorkerEnvs
from sensorppo.failure import FailureParams, MaskProcess, apply_mask, failure_rng
from sensorppo.failure.faults import derived_fault_rng, fault_rng
from sensorppo.failure.group_faults import make_fault_model
from sensorppo.failure.observe import failure_step, finite_readings
from sensorppo.failure.timing import TIMING_STREAM, make_timing_model

NORMALIZATIONS = ("cleanrl-continuous", "none")
"""Observation/reward normalization chains (``EnvPipeline(normalize=...)``, ``--normalize``)."""


class NonFiniteError(RuntimeError):
    """An env (or, with ``check_finite``, the policy) produced NaN/inf; the message names where."""


@dataclass
class StepResult:
    """What one batched step returns (K rows)."""

    obs: np.ndarray  # [K, D_in] float32, first obs of the next episode where an episode ended
    reward: np.ndarray  # [K] normalized, clipped reward used for learning
    terminated: np.ndarray  # [K] bool
    truncated: np.ndarray  # [K] bool
    final_obs: np.ndarray | None  # [K, D_in] processed final observations (rows valid where done)
    episodes: list[tuple[int, float, int]] = field(default_factory=list)  # (k, raw return, length)
    nonfinite: dict[int, str] = field(default_factory=dict)  # k -> what the env returned that was not finite
    nan_readings: dict[int, int] = field(default_factory=dict)  # k -> non-finite readings of its ended episode

    @property
    def done(self) -> np.ndarray:
        return self.terminated | self.truncated


class EnvPipeline:
    """K gymnasium envs with batched normalization, failure masking and episode statistics."""

    def __init__(
        self,
        env_id: str | EnvSpec,
        seeds: list[int],
        failure: FailureParams,
        *,
        gamma: float = 0.99,
        obs_clip: float = 10.0,
        reward_clip: float = 10.0,
        append_mask: bool = True,
        failure_start: str = "stationary",
        failure_seeds: list[int] | None = None,
        fast_env: bool = True,
        batched_env: bool = True,
        env_workers: int = 1,
        episode_failure_rng: Callable[[int, int], np.random.Generator] | None = None,
        normalize: str = "cleanrl-continuous",
        nan_as_failure: bool = False,
    ):
        """``episode_failure_rng(k, episode)``, when given, supplies a fresh failure generator for every
        episode of env ``k`` (evaluation: common random numbers across policies); without it each env's
        failure process runs one stream from its (failure) seed, as in training.

        ``normalize``: ``cleanrl-continuous`` (CleanRL ``ppo_continuous_action``'s running observation and
        return normalization, whatever the action space) or ``none`` (the statistics stay at mean 0, var 1,
        so observations and rewards pass through raw, as in CleanRL's discrete ``ppo.py``; still clipped to
        ``±obs_clip`` / ``±reward_clip``).

        ``nan_as_failure``: a non-finite observation feature counts as that sensor failing at the step it is
        reported (mask 0, the fault's reading) and enters the normalization statistics as their current mean;
        each ended episode's count is in ``StepResult.nan_readings``. Without it a non-finite observation
        stops that seed (``StepResult.nonfinite``). A non-finite reward always does.

        ``env_workers``: step the K envs in that many worker processes (:mod:`sensorppo.envs.workers`; the same
        bits as 1, for slow simulators); 1 steps them here."""
        if normalize not in NORMALIZATIONS:
            raise ValueError(f"unknown normalize {normalize!r}; known: {', '.join(NORMALIZATIONS)}")
        self.normalize = normalize
        self.env_id = env_id
        self.seeds = list(seeds)
        self.k = len(seeds)
        # Bit-identical direct MuJoCo stepping where supported: two or more envs in one batched call
        # (batched_mujoco; a batch of one costs more than a FastStepper), else per env (fast_mujoco), else
        # gymnasium's env.step (None). With workers, the K envs live in them and this process keeps one env,
        # for the spaces; each worker chooses the same way for its own envs.
        if env_workers != 1:
            self.envs = [make_env(env_id)]
            self._batched = WorkerEnvs(env_id, self.k, env_workers, self.envs[0].observation_space,
                                       self.envs[0].action_space, fast_env, batched_env)
        else:
            self.envs = [make_env(env_id) for _ in seeds]
            self._batched = make_batched_stepper(self.envs) if fast_env and batched_env and self.k > 1 else None
        self._fast = [make_fast_stepper(e) if fast_env and self._batched is None else None for e in self.envs]
        self.obs_dim = int(self.envs[0].observation_space.shape[0])
        space = self.envs[0].action_space
        self.action_space = action_space_kind(space, env_id)
        self.discrete = self.action_space == "discrete"
        # Discrete: act_dim is the number of actions (the logits' width); actions are integers, never clipped.
        self.act_dim = int(space.n) if self.discrete else int(space.shape[0])
        self.act_low = None if self.discrete else space.low.astype(np.float64)
        self.act_high = None if self.discrete else space.high.astype(np.float64)
        if failure.pi_x == 1.0 and isinstance(failure.groups, int) and failure.groups > self.obs_dim:
            # Nothing can fail, so the group layout is irrelevant: fit it to small observations.
            failure = dataclasses.replace(failure, groups=self.obs_dim)
        self.failure = failure
        self.group_index = failure.group_index(self.obs_dim)  # validates groups against the obs size
        self.gamma = gamma
        self.obs_clip = obs_clip
        self.reward_clip = reward_clip
        self.append_mask = append_mask
        fseeds = self.seeds if failure_seeds is None else list(failure_seeds)
        self.masks = [MaskProcess(self.failure, self.obs_dim, failure_rng(s), start=failure_start) for s in fseeds]
        # The paper's zeroing needs no fault state: None keeps that path exactly as it was.
        self.faults = make_fault_model(failure, self.k, self.obs_dim, [fault_rng(s) for s in fseeds])
        # Delayed or slow sensors keep their recent readings (None when every sensor is instant).
        self.timing = make_timing_model(failure.sensor_timings(self.obs_dim), self.k,
                                        [failure_rng(s, TIMING_STREAM) for s in fseeds])
        self.nan_as_failure = bool(nan_as_failure)
        self.ep_nan = np.zeros(self.k, dtype=np.int64)  # non-finite readings of each env's episode so far
        self.episode_failure_rng = episode_failure_rng
        self.episode_index = np.zeros(self.k, dtype=np.int64)  # episodes started per env
        self.obs_rms = BatchedRunningMeanStd(self.k, (self.obs_dim,))
        self.ret_rms = BatchedRunningMeanStd(self.k)
        self.discounted = np.zeros(self.k)
        self.ep_return = np.zeros(self.k)
        self.ep_length = np.zeros(self.k, dtype=np.int64)
        self.frozen = False  # evaluation: statistics neither updated nor re-estimated
        self._seeded = False
        self.last_mask = np.ones((self.k, self.obs_dim), dtype=np.float32)

    @property
    def in_dim(self) -> int:
        """Width of what the agent sees: the features, plus the mask bits when appended."""
        return self.obs_dim * (2 if self.append_mask else 1)

    # ---- observation processing ----
    def _process(self, raw: np.ndarray, mask: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
        """Normalize (updating the statistics unless frozen), clip, then the failure step: the sensors' timing,
        failed features replaced (by 0 or the fault's readings), the mask appended."""
        mean = self.obs_rms.mean if rows is None else self.obs_rms.mean[rows]
        valid = None
        if self.nan_as_failure:  # a non-finite reading enters the statistics as their mean (it leaves it as is)
            raw, valid = finite_readings(raw, mean)
        if not self.frozen and self.normalize != "none":
            self.obs_rms.update(raw, rows)
            mean = self.obs_rms.mean if rows is None else self.obs_rms.mean[rows]
        var = self.obs_rms.var if rows is None else self.obs_rms.var[rows]
        # float32 like gymnasium's NormalizeObservation output, then clipped like CleanRL's TransformObservation.
        norm = np.clip(((raw - mean) / np.sqrt(var + 1e-8)).astype(np.float32), -self.obs_clip, self.obs_clip)
        if self.faults is None and self.timing is None and valid is None:
            return apply_mask(norm, mask, self.append_mask)  # float32: the mask bypasses normalization
        dist = None
        if getattr(self.faults, "samples", False):
            # sample: a draw from the run's statistics in normalized units, (raw - mean) / sqrt(var + 1e-8)
            # of raw ~ N(mean, var): mean 0, standard deviation sqrt(var / (var + 1e-8)).
            dist = (0.0, np.sqrt(var / (var + 1e-8)))
        # Faulty readings stay inside the clip range the policy's inputs always have.
        return failure_step(norm, mask, append_mask=self.append_mask, rows=rows, faults=self.faults,
                            timing=self.timing, valid=valid, dist=dist, clip=self.obs_clip)

    def reset(self) -> np.ndarray:
        """Reset every env (seeded with its run seed on the first call); returns ``[K, D_in]``."""
        raws = []
        for k in range(self.k):
            raws.append(self._reset_env(k, self.seeds[k] if not self._seeded else None))
            self.last_mask[k] = self._start_failures(k)
        self._seeded = True
        self.ep_return[:] = 0.0
        self.ep_length[:] = 0
        self.discounted[:] = 0.0
        raws = np.asarray(raws, dtype=np.float64)
        self.ep_nan[:] = self._count_nan(raws)
        return self._process(raws, self.last_mask)

    def step(self, actions: np.ndarray) -> StepResult:
        """Step all K envs with ``actions [K, A]`` (clipped to the action bounds here), or for a Discrete
        action space ``actions [K]`` integers in ``[0, n)`` (checked, not clipped)."""
        clipped = self._discrete_actions(actions) if self.discrete else np.clip(actions, self.act_low, self.act_high)
        raws = np.empty((self.k, self.obs_dim))
        rewards = np.empty(self.k)
        term = np.zeros(self.k, dtype=bool)
        trunc = np.zeros(self.k, dtype=bool)
        if self._batched is not None:  # all K envs in one call
            raws[:], rewards[:], term[:], trunc[:] = self._batched.step(clipped)
        for k in range(self.k):
            if self._batched is None:
                fast = self._fast[k]
                if fast is not None:
                    obs, r, te, tr = fast.step(clipped[k])
                else:
                    obs, r, te, tr, _ = self.envs[k].step(clipped[k])
                raws[k], rewards[k], term[k], trunc[k] = obs, r, te, tr
            self.last_mask[k] = self.masks[k].step()
        nonfinite = self._check_finite(raws, rewards)
        self.ep_nan += self._count_nan(raws)
        self.ep_return += rewards
        self.ep_length += 1
        processed = self._process(raws, self.last_mask)
        result = StepResult(processed, self._normalize_reward(rewards, term), term, trunc, None, nonfinite=nonfinite)
        done = np.flatnonzero(term | trunc)
        if done.size:
            result.final_obs = processed.copy()
            reset_raw = np.empty((done.size, self.obs_dim))
            for i, k in enumerate(done):
                result.episodes.append((int(k), float(self.ep_return[k]), int(self.ep_length[k])))
                if self.nan_as_failure:
                    result.nan_readings[int(k)] = int(self.ep_nan[k])
                self.ep_return[k] = 0.0
                self.ep_length[k] = 0
                reset_raw[i] = self._reset_env(int(k))
                self.last_mask[k] = self._start_failures(k)
            self.ep_nan[done] = self._count_nan(reset_raw)
            processed[done] = self._process(reset_raw, self.last_mask[done], done)
        return result

    def _count_nan(self, raws: np.ndarray) -> np.ndarray | int:
        """Non-finite readings per row (counted only with ``nan_as_failure``: otherwise they stop the seed)."""
        return (~np.isfinite(raws)).sum(axis=1) if self.nan_as_failure else 0

    def _reset_env(self, k: int, seed: int | None = None) -> np.ndarray:
        """Reset env ``k`` (through the batched stepper when it holds the envs' state)."""
        if self._batched is not None:
            return self._batched.reset(k, seed)
        obs, _ = self.envs[k].reset(seed=seed)
        return obs

    def _discrete_actions(self, actions: np.ndarray) -> np.ndarray:
        """``[K]`` Python-int-ready actions; an out-of-range or non-integer action is an error, not clipped."""
        a = np.asarray(actions).reshape(self.k)
        if not np.issubdtype(a.dtype, np.integer):
            raise ValueError(f"{self.env_id}: Discrete({self.act_dim}) actions must be integers, got dtype {a.dtype}")
        if ((a < 0) | (a >= self.act_dim)).any():
            raise ValueError(f"{self.env_id}: Discrete({self.act_dim}) actions must lie in [0, {self.act_dim}), "
                             f"got {a.tolist()}")
        return a.astype(np.int64)

    def _check_finite(self, raws: np.ndarray, rewards: np.ndarray) -> dict[int, str]:
        """Name every env whose observation or reward is NaN/inf this step (and zero them, so the bad
        numbers stay out of that env's normalization statistics and the other seeds never see them). With
        ``nan_as_failure`` only rewards: a non-finite reading is a failed sensor (:meth:`_process`)."""
        ok_obs, ok_rew = np.isfinite(raws) | self.nan_as_failure, np.isfinite(rewards)
        if ok_obs.all() and ok_rew.all():
            return {}
        bad: dict[int, str] = {}
        for k in np.flatnonzero(~ok_obs.all(1) | ~ok_rew):
            what = [f"observation feature {i} = {raws[k, i]}" for i in np.flatnonzero(~ok_obs[k])]
            if not ok_rew[k]:
                what.append(f"reward = {rewards[k]}")
            bad[int(k)] = (f"env {self.env_id} (env seed {self.seeds[k]}) returned a non-finite number at step "
                           f"{int(self.ep_length[k]) + 1} of its episode: {', '.join(what)}")
        raws[~ok_obs] = 0.0
        rewards[~ok_rew] = 0.0
        return bad

    def _start_failures(self, k: int) -> np.ndarray:
        """Start env ``k``'s failure chains for a new episode (on its own stream when one is given)."""
        fault_gen = None
        if self.episode_failure_rng is not None:
            self.masks[k].rng = self.episode_failure_rng(k, int(self.episode_index[k]))
            fault_gen = derived_fault_rng(self.masks[k].rng)  # the episode's faults: common across policies too
        self.episode_index[k] += 1
        if self.faults is not None:
            self.faults.reset([k], None if fault_gen is None else [fault_gen])
        if self.timing is not None:  # the delay jitter: tied to the episode's mask stream as the faults are
            self.timing.reset([k], None if fault_gen is None else [derived_fault_rng(self.masks[k].rng,
                                                                                      TIMING_STREAM)])
        return self.masks[k].reset()

    def _normalize_reward(self, rewards: np.ndarray, terminated: np.ndarray) -> np.ndarray:
        # gymnasium NormalizeReward: the discounted return accumulator restarts on termination only.
        self.discounted = self.discounted * self.gamma * (1.0 - terminated) + rewards
        if not self.frozen and self.normalize != "none":
            self.ret_rms.update(self.discounted)
        scaled = rewards / np.sqrt(self.ret_rms.var + 1e-8)
        return np.clip(scaled, -self.reward_clip, self.reward_clip)

    # ---- checkpointing ----
    def state_dict(self) -> dict:
        state = {
            "obs_rms": self.obs_rms.state_dict(),
            "ret_rms": self.ret_rms.state_dict(),
            "discounted": self.discounted.copy(),
            "ep_return": self.ep_return.copy(),
            "ep_length": self.ep_length.copy(),
            "masks": [m.get_full_state() for m in self.masks],
            "last_mask": self.last_mask.copy(),
            "envs": self._batched.snapshots() if self._batched is not None else [snapshot_env(e) for e in self.envs],
            "seeded": self._seeded,
            "episode_index": self.episode_index.copy(),
        }
        if self.faults is not None:  # only with a fault mode, so zeroing checkpoints keep their keys
            state["faults"] = self.faults.state_dict()
        if self.timing is not None:  # likewise only with delayed or slow sensors, and with nan_as_failure
            state["timing"] = self.timing.state_dict()
        if self.nan_as_failure:
            state["ep_nan"] = self.ep_nan.copy()
        return state

    def load_state_dict(self, d: dict) -> None:
        self.obs_rms.load_state_dict(d["obs_rms"])
        self.ret_rms.load_state_dict(d["ret_rms"])
        self.discounted = np.array(d["discounted"])
        self.ep_return = np.array(d["ep_return"])
        self.ep_length = np.array(d["ep_length"])
        for m, s in zip(self.masks, d["masks"], strict=True):
            m.set_full_state(s)
        self.last_mask = np.array(d["last_mask"], dtype=np.float32)
        if self._batched is not None:  # it holds the envs' state: it restores them
            self._batched.restore(d["envs"])
        else:
            for e, s in zip(self.envs, d["envs"], strict=True):
                restore_env(e, s)
        self._seeded = d["seeded"]
        self.episode_index = np.array(d.get("episode_index", np.zeros(self.k)), dtype=np.int64)
        if self.faults is not None:
            if "faults" not in d:
                kinds = sorted({s.kind for s in getattr(self.faults, "specs", [self.faults.spec])})
                raise ValueError(f"the checkpoint holds no fault state, but this pipeline uses fault "
                                 f"{'/'.join(kinds)}; it was saved by a run with another fault mode")
            self.faults.load_state_dict(d["faults"])
        if self.timing is not None:
            if "timing" not in d:
                raise ValueError("the checkpoint holds no sensor-timing state, but this pipeline has delayed or "
                                 "slow sensors; it was saved by a run with other sensor timings")
            self.timing.load_state_dict(d["timing"])
        self.ep_nan = np.array(d.get("ep_nan", np.zeros(self.k)), dtype=np.int64)

    def close(self) -> None:
        if self._batched is not None:
            self._batched.close()
        for e in self.envs:
            e.close()

"""``sensorppo train``: K seeds of PPO in one process, written to a resumable run directory.

Read top to bottom: validate -> prepare the run directory -> build env pipeline, agent, optimizer ->
(resume) -> for each iteration: anneal lr, roll out, GAE, update, log, checkpoint.
"""

from __future__ import annotations

import copy
import dataclasses
import sys
import time
import traceback
from pathlib import Path

import numpy as np
import torch

from sensorppo import rundir
from sensorppo.agent import build_agent
from sensorppo.checkpoint import LAST, load_resume_checkpoint, save_checkpoint
from sensorppo.config import TrainConfig
from sensorppo.devices import resolve_device, resolve_rollout_device, to_device
from sensorppo.encoders import known_encoders
from sensorppo.envs.pipeline import EnvPipeline, NonFiniteError, action_space_kind, make_env
from sensorppo.failure import FailureParams
from sensorppo.ppo.buffer import RolloutBuffer
from sensorppo.ppo.gae import compute_gae
from sensorppo.ppo.optim import SeedAdam
from sensorppo.ppo.update import UpdateStats, ppo_update
from sensorppo.rundir.logs import truncate_csv, write_status
from sensorppo.runlog import RunLogger
from sensorppo.seeds import env_seed, minibatch_rng, noise_generator
from sensorppo.signals import RunStopped, StopSignals


def check_config(cfg: TrainConfig) -> tuple[FailureParams, int]:
    """Everything that can be rejected before work starts; returns the failure params and obs size."""
    if cfg.encoder not in known_encoders():
        raise ValueError(f"unknown encoder {cfg.encoder!r}; known encoders: {', '.join(known_encoders())}")
    params = cfg.failure_settings.resolve()
    env = make_env(cfg.env_spec)  # imports the run's env modules; a bad name or kwargs fails here
    obs_dim = int(env.observation_space.shape[0])
    env.close()
    if params.pi_x < 1.0:  # a process that never fails may use any group count (the pipeline fits it)
        params.group_index(obs_dim)
    probe = build_agent(cfg, obs_dim * (2 if cfg.mask_appended else 1), 1)
    if cfg.burn_in == "exact" and probe.needs_burn_in and probe.actor_encoder.state_horizon is None:
        raise ValueError(f"burn_in='exact' needs an encoder whose state depends on a bounded number of past "
                         f"steps; {cfg.encoder}'s depends on the whole past: give burn_in as a number of steps")
    if not probe.stateless:
        if cfg.num_steps % cfg.seq_len:
            raise ValueError(f"num_steps ({cfg.num_steps}) must be divisible by seq_len ({cfg.seq_len})")
        segments = cfg.num_steps // cfg.seq_len
        if segments % cfg.num_minibatches:
            raise ValueError(f"the {segments} segments of a rollout (num_steps/seq_len) must divide into "
                             f"num_minibatches ({cfg.num_minibatches})")
    return params, obs_dim


def with_env_action_space(cfg: TrainConfig) -> TrainConfig:
    """``cfg`` with ``action_space`` set from its env (box or discrete), as config.json records it."""
    env = make_env(cfg.env_spec)  # with the run's env imports and kwargs
    kind = action_space_kind(env.action_space, cfg.env)
    env.close()
    return cfg if cfg.action_space == kind else dataclasses.replace(cfg, action_space=kind)


def prepare_run_dir(cfg: TrainConfig) -> tuple[Path, bool]:
    """Check the run directory and prepare it (lock held); returns (path, resuming).

    The rules (start, resume, --force, refusals) are :func:`sensorppo.rundir.training.prepare_training`'s.
    """
    from sensorppo.rundir.training import prepare_training

    return Path(cfg.run_dir), prepare_training(cfg)


class Trainer:
    """Holds the live objects of one run; ``run()`` trains until ``total_steps`` or ``max_iterations``."""

    def __init__(self, cfg: TrainConfig, run_dir: Path, params: FailureParams):
        self.cfg, self.run_dir = cfg, run_dir
        seeds = cfg.seeds
        env_seeds = [env_seed(s) for s in seeds]
        self.pipeline = EnvPipeline(cfg.env_spec, env_seeds, params, gamma=cfg.gamma, obs_clip=cfg.obs_clip,
                                    reward_clip=cfg.reward_clip, append_mask=cfg.mask_appended,
                                    failure_start=cfg.failure_settings.start, fast_env=cfg.fast_env,
                                    normalize=cfg.normalize, nan_as_failure=cfg.nan_as_failure,
                                    env_workers=cfg.env_workers)
        self.k = len(seeds)
        self.device = resolve_device(cfg.device)
        self.rollout_device = resolve_rollout_device(cfg.rollout_device, cfg.encoder, self.device, cfg.precision)
        if cfg.action_space != self.pipeline.action_space:  # the env decides; config.json records it
            cfg = self.cfg = dataclasses.replace(cfg, action_space=self.pipeline.action_space)
        self.agent = build_agent(cfg, self.pipeline.in_dim, self.pipeline.act_dim).to(self.device)
        # The rollout runs on a CPU copy of the weights when that is faster (small per-step ops), synced
        # after every update; otherwise it is the trained agent itself.
        self.rollout_agent = (self.agent if self.rollout_device == self.device
                              else copy.deepcopy(self.agent).to(self.rollout_device))
        # Per-seed step counts: a seed that stops early (target_kl) or is frozen keeps its own Adam state.
        self.optimizer = SeedAdam(self.agent.parameters(), self.k, lr=cfg.learning_rate, eps=cfg.adam_eps,
                                  kernel=cfg.adam_kernel)
        self.failed_seeds: dict[int, str] = {}  # seed -> why it was frozen; the other seeds go on
        # Every random stream of a seed is derived in sensorppo.seeds.
        self.noise_gens = [noise_generator(s) for s in seeds]
        self.mb_rngs = [minibatch_rng(s) for s in seeds]
        self.buffer = RolloutBuffer(cfg.num_steps, self.k, self.pipeline.in_dim, self.pipeline.act_dim,
                                    self.agent.initial_state(1), device=self.rollout_device,
                                    discrete=self.pipeline.discrete)
        self.iteration = 0
        self.global_step = 0
        self.saved_iteration: int | None = None  # the iteration the newest checkpoint on disk holds
        self.next_obs = torch.as_tensor(self.pipeline.reset(), device=self.rollout_device)
        self.next_start = torch.ones(self.k, dtype=torch.bool, device=self.rollout_device)
        self.state = self.rollout_agent.initial_state(1)

    # ---- checkpoint ----
    def payload(self) -> dict:
        return {
            "config": self.cfg.to_dict(), "iteration": self.iteration, "global_step": self.global_step,
            "in_dim": self.pipeline.in_dim, "act_dim": self.pipeline.act_dim,
            **({"action_space": "discrete"} if self.pipeline.discrete else {}),
            "agent": self.agent.state_dict(), "optimizer": self.optimizer.state_dict(),
            "pipeline": self.pipeline.state_dict(),
            "noise_gens": [g.get_state() for g in self.noise_gens],
            "mb_rngs": [g.bit_generator.state for g in self.mb_rngs],
            "next_obs": self.next_obs, "next_start": self.next_start, "state": self.state,
            "failed_seeds": dict(self.failed_seeds),
        }

    def model_payload(self) -> dict:
        """What ``model.pt`` and a snapshot keep: weights, normalization statistics and the step, no
        optimizer state or random streams (a model is for evaluation and export, not for resuming)."""
        full = self.payload()
        keep = ("config", "iteration", "global_step", "in_dim", "act_dim", "action_space", "agent", "pipeline",
                "failed_seeds")
        return {k: full[k] for k in keep if k in full}

    def save_snapshots(self, previous_step: int) -> None:
        """Keep the model at each ``keep_models_at`` step this iteration reached (from ``previous_step``).

        A resumed run that redoes the iteration rewrites the same file with the same bytes' content."""
        for step in self.cfg.keep_models_at:
            if previous_step < step <= self.global_step:
                save_checkpoint(self.run_dir / rundir.snapshot_name(step), self.model_payload())

    def restore(self, data: dict) -> None:
        self.iteration, self.global_step = int(data["iteration"]), int(data["global_step"])
        self.saved_iteration = None  # a fallback may have restored prev.pt: the next checkpoint rewrites both
        self.agent.load_state_dict(data["agent"])
        self.optimizer.load_state_dict(data["optimizer"])
        self.pipeline.load_state_dict(data["pipeline"])
        for g, s in zip(self.noise_gens, data["noise_gens"], strict=True):
            g.set_state(s)
        for g, s in zip(self.mb_rngs, data["mb_rngs"], strict=True):
            g.bit_generator.state = s
        rdev = self.rollout_device
        self.next_obs, self.next_start = data["next_obs"].to(rdev), data["next_start"].to(rdev)
        self.state = to_device(data["state"], rdev)
        self._sync_rollout_agent()
        self.failed_seeds = {int(s): why for s, why in data.get("failed_seeds", {}).items()}

    @property
    def active(self) -> torch.Tensor:
        """``[K]`` bool: the seeds still training (not frozen after a failure)."""
        return torch.tensor([s not in self.failed_seeds for s in self.cfg.seeds], device="cpu")

    def _sync_rollout_agent(self) -> None:
        if self.rollout_agent is not self.agent:
            self.rollout_agent.load_state_dict(self.agent.state_dict())

    def checkpoint(self) -> None:
        # The previous checkpoint is kept as prev.pt: a corrupt last.pt still leaves one to resume from.
        save_checkpoint(self.run_dir / rundir.CHECKPOINTS / LAST, self.payload(), keep_previous=True)
        self.saved_iteration = self.iteration

    def checkpoint_if_needed(self) -> None:
        """Checkpoint unless the last one already holds this iteration (keeps prev.pt one iteration back)."""
        if self.saved_iteration != self.iteration:
            self.checkpoint()

    # ---- one iteration ----
    def update(self) -> UpdateStats:
        """The PPO update of the last rollout (update ``self.iteration``) on the update device.

        The rollout buffer lives on the rollout device; it is copied to the update's device first, and the
        rollout agent gets the new weights afterwards. Benchmarks call this too, so they measure what
        training runs.
        """
        buf = self.buffer if self.rollout_device == self.device else self.buffer.to(self.device)
        with torch.autocast(self.device.type, enabled=False):  # the encoders enable their own autocast
            stats = ppo_update(self.agent, self.optimizer, buf, self.cfg, self.mb_rngs, self.iteration,
                               active=self.active)
        self._sync_rollout_agent()
        return stats

    def rollout(self) -> tuple[list[tuple[int, float, int, int, int]], float]:
        cfg, agent, buf, k = self.cfg, self.rollout_agent, self.buffer, self.k
        rdev = self.rollout_device
        agent.eval()  # no dropout in rollouts
        # Drawn on the CPU from per-seed generators whatever the device, so the noise never depends on it.
        noise = torch.stack([agent.rollout_noise(cfg.num_steps, g) for g in self.noise_gens], 1).to(rdev)
        std = None if agent.discrete else agent.log_std.detach().exp()
        act_shape = (1, k, 1) if agent.discrete else (1, k, 1, -1)  # integer actions carry no action axis
        frozen = (~self.active).to(rdev)
        any_frozen = bool(frozen.any())  # a Python bool: no per-step reduction (or device sync) in the loop
        obs, start, state = self.next_obs, self.next_start, self.state
        episodes: list[tuple[int, float, int, int, int]] = []  # seed index, return, length, step, NaN readings
        t_start = time.perf_counter()
        with torch.no_grad():
            for t in range(cfg.num_steps):
                state_in = state
                mean, value, state = agent(obs.view(1, k, 1, -1), state, start.view(1, k, 1))
                mean = mean.view(k, -1)
                action = agent.sample(mean, noise[t], std)
                if any_frozen:  # a frozen seed's weights may be non-finite: its env gets zero actions (action 0)
                    # no boolean indexing: no device sync
                    action = action.masked_fill(frozen.view(k, *([1] * (action.dim() - 1))), 0)
                logprob = agent.log_prob(mean.view(1, k, 1, -1), action.view(act_shape)).view(k)
                if cfg.check_finite:
                    self._check_outputs(mean, value, action, t)
                res = self.pipeline.step(action.cpu().numpy())
                if res.nonfinite:
                    self._freeze({k: f"rollout step {t}: {why}" for k, why in res.nonfinite.items()})
                    frozen = (~self.active).to(rdev)
                    any_frozen = True
                reward = torch.as_tensor(res.reward, dtype=torch.float32, device=rdev)
                if cfg.bootstrap_truncated and (res.truncated & ~res.terminated).any():
                    boot = torch.as_tensor(res.truncated & ~res.terminated, device=rdev)
                    final = torch.as_tensor(res.final_obs, device=rdev).view(1, k, 1, -1)
                    v_final, _ = agent.value(final, state, torch.zeros(1, k, 1, dtype=torch.bool, device=rdev))
                    reward = reward + cfg.gamma * v_final.view(k) * boot
                buf.add(t, obs=obs, start=start, state=state_in, action=action, logprob=logprob,
                        value=value.view(k), reward=reward)
                for ep in res.episodes:
                    episodes.append((ep[0], ep[1], ep[2], self.global_step + t + 1, res.nan_readings.get(ep[0], 0)))
                obs = torch.as_tensor(res.obs, device=rdev)
                start = torch.as_tensor(res.done, device=rdev)
            next_value, _ = agent.value(obs.view(1, k, 1, -1), state, start.view(1, k, 1))
        buf.set_targets(*compute_gae(buf.rewards, buf.values, buf.starts, next_value.view(k), start,
                                     cfg.gamma, cfg.gae_lambda))
        self.next_obs, self.next_start, self.state = obs, start, state
        return episodes, time.perf_counter() - t_start

    def run(self, logger: RunLogger, max_iterations: int | None = None, stop: StopSignals | None = None) -> None:
        cfg = self.cfg
        num_iterations = cfg.num_iterations
        done_here = 0
        while self.iteration < num_iterations and (max_iterations is None or done_here < max_iterations):
            if stop is not None and stop.received is not None:
                break  # a stop signal came during the last iteration: train() checkpoints and stops
            t0 = time.perf_counter()
            frac = 1.0 - self.iteration / num_iterations
            lr = frac * cfg.learning_rate if cfg.anneal_lr else cfg.learning_rate
            for group in self.optimizer.param_groups:
                group["lr"] = lr
            episodes, rollout_time = self.rollout()
            self.iteration += 1
            previous_step = self.global_step
            self.global_step += cfg.num_steps
            t1 = time.perf_counter()
            stats = self.update()
            for i, why in stats.failed.items():
                self.failed_seeds[cfg.seeds[i]] = why
                print(f"seed {cfg.seeds[i]} failed and is frozen; the other seeds go on: {why}", flush=True)
            update_time = time.perf_counter() - t1
            wall = time.perf_counter() - t0
            for k, ret, length, step, nan in episodes:
                logger.log_episodes([(k, ret, length, nan)], step)
            logger.log_iteration(self.iteration, num_iterations, self.global_step,
                                 self._per_seed_rows(episodes, stats, lr, rollout_time, update_time, wall))
            done_here += 1
            self.save_snapshots(previous_step)  # before the checkpoint: a resume past it finds the snapshot
            if self.iteration % cfg.checkpoint_every == 0 or self.iteration == num_iterations:
                self.checkpoint()
            write_status(self.run_dir, "running", iteration=self.iteration, num_iterations=num_iterations,
                         global_step=self.global_step, failed_seeds=self._failed_json())

    def _freeze(self, reasons: dict[int, str]) -> None:
        """Freeze the seeds at indices ``reasons`` (first reason wins); raises once no seed is left."""
        for k, why in reasons.items():
            seed = self.cfg.seeds[k]
            if seed not in self.failed_seeds:
                self.failed_seeds[seed] = f"iteration {self.iteration + 1}, {why}"
                print(f"seed {seed} failed and is frozen; the other seeds go on: {why}", flush=True)
        if len(self.failed_seeds) == self.k:
            raise NonFiniteError("every seed failed: " + "; ".join(
                f"seed {s}: {why}" for s, why in sorted(self.failed_seeds.items())))

    def _check_outputs(self, mean: torch.Tensor, value: torch.Tensor, action: torch.Tensor, t: int) -> None:
        """``--check-finite``: name the seeds whose policy mean, value or action is NaN/inf at this step."""
        action_ok = torch.isfinite(action.view(self.k, -1).float()).all(-1)  # integer actions are always finite
        bad = ~(torch.isfinite(mean).all(-1) & torch.isfinite(value.view(self.k)) & action_ok)
        bad &= self.active.to(bad.device)
        if bad.any():
            self._freeze({int(k): f"rollout step {t}: the policy's mean, value or action is not finite"
                          for k in torch.nonzero(bad.cpu()).flatten()})

    def _failed_json(self) -> dict[str, str]:
        return {str(s): why for s, why in sorted(self.failed_seeds.items())}

    def _per_seed_rows(self, episodes, stats, lr, rollout_time, update_time, wall) -> list[dict]:
        buf = self.buffer
        rows = []
        for k in range(self.k):
            mine = [(r, n) for kk, r, n, *_ in episodes if kk == k]
            y, v = buf.returns[:, k].cpu().numpy(), buf.values[:, k].cpu().numpy()
            var_y = np.var(y)
            rows.append({
                "episodic_return": float(np.mean([r for r, _ in mine])) if mine else float("nan"),
                "episodic_length": float(np.mean([n for _, n in mine])) if mine else float("nan"),
                "episodes": len(mine),
                "policy_loss": float(stats.policy_loss[k]), "value_loss": float(stats.value_loss[k]),
                "entropy": float(stats.entropy[k]), "approx_kl": float(stats.approx_kl[k]),
                "clipfrac": float(stats.clipfrac[k]), "first_approx_kl": float(stats.first_approx_kl[k]),
                "first_clipfrac": float(stats.first_clipfrac[k]), "epochs": int(stats.epochs[k]),
                "logratio_start_max": float(stats.logratio_start_max[k]),
                "logratio_start_mean": float(stats.logratio_start_mean[k]),
                "failed": int(self.cfg.seeds[k] in self.failed_seeds),
                "explained_variance": float("nan") if var_y == 0 else float(1 - np.var(y - v) / var_y),
                "learning_rate": lr, "sps": self.k * self.cfg.num_steps / wall,
                "rollout_time": rollout_time, "update_time": update_time, "wall_time": wall,
            })
        return rows


def train(cfg: TrainConfig, max_iterations: int | None = None, trust_env_imports: bool = True) -> Path:
    """Train ``cfg``; returns the run directory. ``max_iterations`` stops early (checkpointed, resumable).

    Holds the run directory's lock throughout: a second writer fails at once, naming this process.
    ``--resume`` on a finished run prints that it is finished and changes nothing. ``trust_env_imports``:
    ``cfg`` is the caller's own, so the modules its env names may be imported; False for a config read
    from a run directory (then each must have been named, :func:`sensorppo.envs.custom.allow_env_imports`).
    """
    from sensorppo.envs.custom import allow_spec
    from sensorppo.rundir.training import AlreadyFinished

    if trust_env_imports:
        allow_spec(cfg.env_spec)
    with rundir.writing(cfg.run_dir, "train"):
        try:
            return _train(cfg, max_iterations)
        except AlreadyFinished as done:
            print(done, file=sys.stderr, flush=True)
            return Path(cfg.run_dir)


def _train(cfg: TrainConfig, max_iterations: int | None) -> Path:
    cfg = with_env_action_space(cfg)
    params, _ = check_config(cfg)
    run_dir, resuming = prepare_run_dir(cfg)
    trainer = Trainer(cfg, run_dir, params)
    if resuming:
        done = rundir.read_status(run_dir).get("iteration")
        data, message = load_resume_checkpoint(run_dir / rundir.CHECKPOINTS, done, trust=cfg.trust_checkpoint)
        print(message, file=sys.stderr, flush=True)
        trainer.restore(data)
        step = trainer.global_step
        truncate_csv(run_dir / rundir.METRICS, lambda r: int(r["global_step"]) <= step)
        truncate_csv(run_dir / rundir.EPISODES, lambda r: int(r["global_step"]) <= step)
    write_status(run_dir, "running", iteration=trainer.iteration, num_iterations=cfg.num_iterations,
                 global_step=trainer.global_step, error=None, traceback=None, signal=None,
                 failed_seeds=trainer._failed_json())
    logger = RunLogger(run_dir, cfg.seeds, cfg.total_steps, tensorboard=cfg.tensorboard,
                       progress=cfg.progress, start_step=trainer.global_step, nan_readings=cfg.nan_as_failure)
    try:
        with StopSignals() as stop:
            trainer.run(logger, max_iterations, stop)
    except RunStopped as err:  # a second signal: the last checkpoint on disk is whole
        write_status(run_dir, "stopped", signal=err.signal_name, error=str(err), iteration=trainer.iteration,
                     global_step=trainer.global_step)
        raise
    except BaseException as err:
        write_status(run_dir, "failed", error=f"{type(err).__name__}: {err}", traceback=traceback.format_exc(),
                     iteration=trainer.iteration, global_step=trainer.global_step)
        raise
    finally:
        logger.close()
        trainer.pipeline.close()
    if stop.received is not None and trainer.iteration < cfg.num_iterations:
        trainer.checkpoint_if_needed()
        err = RunStopped(stop.received)
        write_status(run_dir, "stopped", signal=err.signal_name, error=str(err), iteration=trainer.iteration,
                     global_step=trainer.global_step, failed_seeds=trainer._failed_json())
        raise err
    if trainer.iteration >= cfg.num_iterations:
        save_checkpoint(run_dir / rundir.MODEL, trainer.model_payload())
        write_status(run_dir, "done", iteration=trainer.iteration, global_step=trainer.global_step,
                     failed_seeds=trainer._failed_json())
        if cfg.progress:
            print(f"run finished: {run_dir.resolve()}", flush=True)
    else:
        trainer.checkpoint_if_needed()
        write_status(run_dir, "stopped", iteration=trainer.iteration, global_step=trainer.global_step,
                     failed_seeds=trainer._failed_json())
    return run_dir

"""One PPO update (all epochs and minibatches) for K seeds at once.

Stateless encoders (MLP) use CleanRL's shuffled single steps. Sequence encoders use segments of
``seq_len`` steps, restarted from the encoder state stored at the segment start; encoders whose state
depends on the weights first re-run the ``burn_in`` preceding steps without gradient from the state
stored there (resets inside the burn-in apply). Segments that start fewer than ``burn_in`` steps into
the rollout use the state stored at their start.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import torch

from sensorppo.encoders import State
from sensorppo.nn.dropout import DropoutStreams, dropout_streams
from sensorppo.nn.ensemble import per_seed_grad_clip_
from sensorppo.ppo.buffer import RolloutBuffer, segment_minibatches, step_minibatches
from sensorppo.ppo.config import PPOConfig
from sensorppo.ppo.loss import LossTerms, ppo_loss
from sensorppo.ppo.optim import SeedAdam
from sensorppo.seeds import dropout_seed

if TYPE_CHECKING:  # the agent is above the PPO core: it is only named in annotations here
    from sensorppo.agent import Agent


class NonFiniteLossError(RuntimeError):
    """A loss became NaN/inf; the message names the iteration, epoch, seeds and the statistics."""


@dataclass
class UpdateStats:
    """Per-seed statistics of one update, each a numpy array ``[K]``."""

    policy_loss: np.ndarray
    value_loss: np.ndarray
    entropy: np.ndarray
    approx_kl: np.ndarray
    clipfrac: np.ndarray
    first_approx_kl: np.ndarray
    first_clipfrac: np.ndarray
    epochs: np.ndarray
    """Epochs each seed ran (fewer than ``update_epochs`` after a ``target_kl`` stop)."""
    logratio_start_max: np.ndarray
    """Largest ``|log-ratio|`` of the first minibatch: the rollout and training forwards' disagreement."""
    logratio_start_mean: np.ndarray
    failed: dict[int, str] = field(default_factory=dict)
    """Seed index -> why it was frozen during this update."""


def _warm_state(agent: Agent, buf: RolloutBuffer, t0: torch.Tensor, burn_in: int | str) -> State:
    """Encoder state at segment starts ``t0 [K, S]``, re-warmed over ``burn_in`` steps when needed.

    ``burn_in="exact"`` re-runs the encoder's ``state_horizon`` steps: the number of past steps its
    carried state is a function of, so the warmed state is exactly the one the current weights would
    have carried. Encoders whose state depends on the whole past have no such length and are rejected.
    """
    stored = buf.gather_state(t0)
    if not agent.needs_burn_in:
        return stored
    if burn_in == "exact":
        encoders = [e for e in (agent.actor_encoder, agent.critic_encoder) if e is not None]
        horizons = [getattr(e, "state_horizon", None) for e in encoders]
        if None in horizons:
            raise ValueError(f"burn_in='exact' needs an encoder whose state depends on a bounded number of "
                             f"past steps (state_horizon); {type(encoders[0]).__name__} has none: give "
                             f"burn_in as a number of steps")
        burn_in = max(horizons)
    if burn_in <= 0:
        return stored
    b0 = (t0 - burn_in).clamp(min=0)
    tidx = b0.unsqueeze(0) + torch.arange(burn_in, device=t0.device).view(burn_in, 1, 1)
    was_training = agent.training
    agent.eval()  # burn-in only moves the state: no dropout, no gradient
    with torch.no_grad():
        obs, starts = buf.inputs(tidx)
        _, _, warmed = agent(obs, buf.gather_state(b0), starts)
    agent.train(was_training)
    full = t0 >= burn_in
    out = {}
    for key, v in stored.items():
        keep = full.view(*full.shape, *([1] * (v.dim() - 2)))
        out[key] = torch.where(keep, warmed[key], v)
    return out


def minibatch_loss(agent: Agent, buf: RolloutBuffer, cfg: PPOConfig, idx: torch.Tensor) -> LossTerms:
    """The loss of one minibatch. ``idx``: ``[K, n]`` step indices (stateless) or segment starts."""
    k = buf.k
    if agent.stateless:
        tidx = idx.unsqueeze(0)  # [1, K, n]
        state: State = {}
    else:
        tidx = idx.unsqueeze(0) + torch.arange(cfg.seq_len, device=idx.device).view(-1, 1, 1)  # [L, K, S]
        state = _warm_state(agent, buf, idx, cfg.burn_in)
    mb = buf.minibatch(tidx, state)
    mean, value, _ = agent(mb.obs, mb.state, mb.starts)
    new_logprob = agent.log_prob(mean, mb.actions)
    entropy = agent.entropy(mean)

    def seed_first(x: torch.Tensor) -> torch.Tensor:
        return x.transpose(0, 1).reshape(k, -1)

    return ppo_loss(
        seed_first(new_logprob),
        seed_first(mb.logprobs),
        seed_first(entropy),
        seed_first(value),
        seed_first(mb.values),
        seed_first(mb.advantages),
        seed_first(mb.returns),
        torch.ones(k, tidx.numel() // k, device=buf.device),  # segments never need padding: num_steps % seq_len == 0
        clip_coef=cfg.clip_coef,
        clip_vloss=cfg.clip_vloss,
        vf_coef=cfg.vf_coef,
        ent_coef=cfg.ent_coef,
        norm_adv=cfg.norm_adv,
    )


def ppo_update(
    agent: Agent,
    optimizer: SeedAdam,
    buf: RolloutBuffer,
    cfg: PPOConfig,
    mb_rngs: list[np.random.Generator],
    iteration: int,
    active: torch.Tensor | None = None,
) -> UpdateStats:
    """All epochs of one PPO update for the seeds where ``active [K]`` is True.

    A seed whose loss turns non-finite is frozen at once (no optimizer step touches it again) and
    reported in :attr:`UpdateStats.failed`; the other seeds go on. With ``target_kl`` set, a seed stops its
    epochs once the approx KL of an epoch's last minibatch exceeds it (CleanRL's early stop, per seed).
    Raises :class:`NonFiniteLossError` only when no seed is left. Dropout masks come from each seed's own
    stream for update ``iteration`` (:func:`sensorppo.seeds.dropout_seed`).
    """
    streams = DropoutStreams([dropout_seed(s, iteration) for s in agent.seeds])
    with dropout_streams(streams):
        return _update(agent, optimizer, buf, cfg, mb_rngs, iteration, active)


def recompute_old_outputs(agent: Agent, buf: RolloutBuffer, cfg: PPOConfig) -> RolloutBuffer:
    """The rollout with its log-probs and values replaced by the training forward's (``old_logprob =
    "recompute"``): no gradient, no dropout, the agent's precision, the segments and burn-in of the update.

    The first minibatch's ratio then starts at exactly 1 whatever the rollout forward computed (another
    device's kernels, another autocast op list, steps one at a time). Advantages and returns stay those of
    the rollout's values, as GAE computed them.
    """
    out = copy.copy(buf)
    out.logprobs, out.values = buf.logprobs.clone(), buf.values.clone()
    k = buf.k
    if agent.stateless:
        chunks = [torch.arange(cfg.num_steps, device=buf.device).view(1, 1, -1).expand(1, k, -1)]
    else:
        starts = torch.arange(0, cfg.num_steps, cfg.seq_len, device=buf.device).view(1, -1).expand(k, -1)
        per = max(1, starts.shape[1] // cfg.num_minibatches)
        chunks = [starts[:, i:i + per] for i in range(0, starts.shape[1], per)]
    was_training = agent.training
    agent.eval()
    with torch.no_grad():
        for idx in chunks:
            if agent.stateless:
                tidx, state = idx, {}
            else:
                tidx = idx.unsqueeze(0) + torch.arange(cfg.seq_len, device=idx.device).view(-1, 1, 1)
                state = _warm_state(agent, buf, idx, cfg.burn_in)
            mb = buf.minibatch(tidx, state)
            mean, value, _ = agent(mb.obs, mb.state, mb.starts)
            kidx = torch.arange(k, device=tidx.device).view(1, k, 1)
            out.logprobs[tidx, kidx] = agent.log_prob(mean, mb.actions)
            out.values[tidx, kidx] = value
    agent.train(was_training)
    return out


def _update(
    agent: Agent,
    optimizer: SeedAdam,
    buf: RolloutBuffer,
    cfg: PPOConfig,
    mb_rngs: list[np.random.Generator],
    iteration: int,
    active: torch.Tensor | None,
) -> UpdateStats:
    if cfg.old_logprob == "recompute":
        buf = recompute_old_outputs(agent, buf, cfg)
    agent.train()
    k = buf.k
    params = [p for p in agent.parameters() if p.requires_grad]
    active = torch.ones(k, dtype=torch.bool, device="cpu") if active is None else active.clone()
    failed: dict[int, str] = {}
    epochs_run = np.zeros(k, dtype=np.int64)
    first: LossTerms | None = None
    last: LossTerms | None = None
    clipfracs = []
    for epoch in range(cfg.update_epochs):
        if not active.any():
            break
        epochs_run += active.numpy()
        draw = active.tolist()  # stopped or frozen seeds draw no permutation, as a solo run would not
        if agent.stateless:
            plan = step_minibatches(mb_rngs, cfg.num_steps, cfg.num_minibatches, draw)
        else:
            plan = segment_minibatches(mb_rngs, cfg.num_steps, cfg.seq_len, cfg.num_minibatches, draw)
        plan = plan.to(buf.device)
        for mb in range(plan.shape[0]):
            terms = minibatch_loss(agent, buf, cfg, plan[mb])
            finite = torch.isfinite(terms.loss).cpu()
            for i in torch.nonzero(active & ~finite).flatten().tolist():
                failed[i] = (f"non-finite loss at iteration {iteration}, epoch {epoch}, minibatch {mb}: "
                             f"policy_loss={terms.policy_loss[i].item():.4g} "
                             f"value_loss={terms.value_loss[i].item():.4g} "
                             f"entropy={terms.entropy[i].item():.4g} approx_kl={terms.approx_kl[i].item():.4g}")
                active[i] = False
            if not active.any():
                raise NonFiniteLossError("every seed failed: " + "; ".join(
                    f"seed index {i}: {why}" for i, why in sorted(failed.items())))
            optimizer.zero_grad(set_to_none=True)
            # Seeds share no parameters, so each gets only its own gradient; inactive seeds' losses are left out.
            torch.where(active.to(terms.loss.device), terms.loss, torch.zeros_like(terms.loss)).sum().backward()
            per_seed_grad_clip_(params, cfg.max_grad_norm, k)
            optimizer.step(active=active)
            first = first or terms
            last = terms
            clipfracs.append(terms.clipfrac)
        if cfg.target_kl is not None:
            active &= ~(last.approx_kl > cfg.target_kl).cpu()
    assert first is not None and last is not None

    def np_(x: torch.Tensor) -> np.ndarray:
        return x.detach().cpu().numpy().copy()

    return UpdateStats(
        policy_loss=np_(last.policy_loss),
        value_loss=np_(last.value_loss),
        entropy=np_(last.entropy),
        approx_kl=np_(last.approx_kl),
        clipfrac=np_(torch.stack(clipfracs).mean(0)),
        first_approx_kl=np_(first.approx_kl),
        first_clipfrac=np_(first.clipfrac),
        epochs=epochs_run,
        logratio_start_max=np_(first.logratio_abs_max),
        logratio_start_mean=np_(first.logratio_abs_mean),
        failed=failed,
    )

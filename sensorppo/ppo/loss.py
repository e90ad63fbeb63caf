"""The clipped PPO objective as a pure function, per seed, with masked means."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass(frozen=True)
class LossTerms:
    """Per-seed loss and diagnostics, each ``[K]``."""

    loss: Tensor
    policy_loss: Tensor
    value_loss: Tensor
    entropy: Tensor
    approx_kl: Tensor
    clipfrac: Tensor
    logratio_abs_max: Tensor
    """Largest ``|log pi_new - log pi_old|`` over the minibatch: on the first minibatch, how far the training
    forward is from the rollout forward (float rounding in fp32 without dropout)."""
    logratio_abs_mean: Tensor


def masked_mean(x: Tensor, mask: Tensor) -> Tensor:
    """Mean over every axis but the first (the seed axis), counting only ``mask`` entries."""
    dims = tuple(range(1, x.dim()))
    return (x * mask).sum(dims) / mask.sum(dims).clamp(min=1.0)


def normalize_advantages(adv: Tensor, mask: Tensor) -> Tensor:
    """Per-seed ``(adv - mean) / (std + 1e-8)`` with the unbiased std, as CleanRL (masked)."""
    dims = tuple(range(1, adv.dim()))
    shape = (adv.shape[0],) + (1,) * (adv.dim() - 1)
    n = mask.sum(dims)
    mean = masked_mean(adv, mask)
    var = ((adv - mean.view(shape)).pow(2) * mask).sum(dims) / (n - 1).clamp(min=1.0)
    return (adv - mean.view(shape)) / (var.sqrt().view(shape) + 1e-8)


def ppo_loss(
    new_logprob: Tensor,
    old_logprob: Tensor,
    entropy: Tensor,
    new_value: Tensor,
    old_value: Tensor,
    advantages: Tensor,
    returns: Tensor,
    mask: Tensor,
    *,
    clip_coef: float = 0.2,
    clip_vloss: bool = True,
    vf_coef: float = 0.5,
    ent_coef: float = 0.0,
    norm_adv: bool = True,
) -> LossTerms:
    """CleanRL's PPO loss for every seed. All inputs ``[K, ...]`` with the seed axis first."""
    mask = mask.to(new_logprob.dtype)
    logratio = new_logprob - old_logprob
    ratio = logratio.exp()
    with torch.no_grad():
        approx_kl = masked_mean((ratio - 1) - logratio, mask)
        clipfrac = masked_mean(((ratio - 1.0).abs() > clip_coef).to(ratio.dtype), mask)
        abs_lr = logratio.abs() * mask
        logratio_abs_max = abs_lr.flatten(1).max(1).values
        logratio_abs_mean = masked_mean(logratio.abs(), mask)
    adv = normalize_advantages(advantages, mask) if norm_adv else advantages
    pg1 = -adv * ratio
    pg2 = -adv * torch.clamp(ratio, 1 - clip_coef, 1 + clip_coef)
    policy_loss = masked_mean(torch.max(pg1, pg2), mask)
    if clip_vloss:
        unclipped = (new_value - returns).pow(2)
        clipped_v = old_value + torch.clamp(new_value - old_value, -clip_coef, clip_coef)
        value_loss = 0.5 * masked_mean(torch.max(unclipped, (clipped_v - returns).pow(2)), mask)
    else:
        value_loss = 0.5 * masked_mean((new_value - returns).pow(2), mask)
    ent = masked_mean(entropy, mask)
    loss = policy_loss - ent_coef * ent + vf_coef * value_loss
    return LossTerms(loss, policy_loss, value_loss, ent, approx_kl, clipfrac, logratio_abs_max, logratio_abs_mean)

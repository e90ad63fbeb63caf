"""Sequence training: the update's forward reproduces the rollout step for step, and burn-in rebuilds the state."""

from __future__ import annotations

import copy
import dataclasses
import math

import pandas as pd
import pytest
import torch
from torch import Tensor

import sensorppo.ppo.update as update
from sensorppo.agent import Agent
from sensorppo.config import TrainConfig
from sensorppo.encoders import EncoderConfig, State, known_encoders
from sensorppo.failure import get_preset
from sensorppo.ppo.buffer import RolloutBuffer, segment_minibatches, step_minibatches
from sensorppo.ppo.update import _warm_state, minibatch_loss
from sensorppo.train import Trainer, train

TINY = EncoderConfig(hidden_size=16, num_heads=2, window=4, memory_len=4, dropout=0.0, prompt_tokens=2,
                     num_layers=1)
# GTrXL here: 2 layers x memory 8, a state horizon of 16 > burn_in 8, so the stored states matter
TWO_LAYERS = dataclasses.replace(TINY, num_layers=2, memory_len=8)


def _cfg(tmp_path, encoder, **kw):
    base = dict(env="Hopper-v4", encoder=encoder, failure="paper", seed=1, num_seeds=2, total_steps=128,
                num_steps=128, num_minibatches=2, update_epochs=1, seq_len=16, burn_in=8, arch=TINY,
                run_dir=str(tmp_path / encoder), progress=False, tensorboard=False)
    base.update(kw)
    return TrainConfig(**base)


def _scale_heads(agent: Agent, seed: int = 0) -> None:
    """Heads with weights ~ N(0, 1/fan_in): the policy mean and value then move with every feature.

    At the paper's actor gain 0.01 a feature error of 1e-2 moves the mean, and so the log-ratio, by ~1e-4.
    """
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for head in (agent.actor_head, agent.critic_head):
            head.weight.copy_(torch.randn(head.weight.shape, generator=g) / math.sqrt(head.in_features))


def _training_outputs(trainer: Trainer, plan: Tensor, monkeypatch) -> list[tuple[Tensor, Tensor, Tensor, Tensor]]:
    """For each minibatch of ``plan`` [M, K, n]: (step ids, new log-prob, new value, mask) per seed [K, n].

    Runs :func:`minibatch_loss` itself and records what it hands to ``ppo_loss``. Step ids travel in
    ``returns``, which only enters the value loss: that way the test does not rebuild the update's
    index layout, it reads which step each output belongs to.
    """
    buf, cfg = trainer.buffer, trainer.cfg
    saved_returns = buf.returns
    buf.returns = torch.arange(buf.num_steps, dtype=torch.float32).view(-1, 1).expand(-1, buf.k).contiguous()
    seen: list[tuple] = []
    real = update.ppo_loss

    def spy(new_lp, old_lp, entropy, new_v, old_v, adv, returns, mask, **kw):
        seen.append((returns.round().long(), new_lp.detach(), old_lp, new_v.detach(), old_v, mask))
        return real(new_lp, old_lp, entropy, new_v, old_v, adv, returns, mask, **kw)

    monkeypatch.setattr(update, "ppo_loss", spy)
    trainer.agent.train()  # the update's mode (dropout is 0 here)
    try:
        for mb in range(plan.shape[0]):
            minibatch_loss(trainer.agent, buf, cfg, plan[mb])
    finally:
        monkeypatch.setattr(update, "ppo_loss", real)
        buf.returns = saved_returns
    out = []
    kidx = torch.arange(buf.k).view(-1, 1)
    for ids, new_lp, old_lp, new_v, old_v, mask in seen:
        # the stored values handed to the loss are those of the step the id names
        assert torch.equal(old_lp, buf.logprobs[ids, kidx]) and torch.equal(old_v, buf.values[ids, kidx])
        out.append((ids, new_lp, new_v, mask))
    return out


def _assert_starts_inside_segments_and_burn_ins(buf: RolloutBuffer, seq_len: int, burn_in: int) -> None:
    """The rollout must exercise resets inside a segment and inside the burn-in before one."""
    t = torch.nonzero(buf.starts)[:, 0]
    assert ((t % seq_len) != 0).any(), "no episode start inside a segment"
    seg_starts = torch.arange(seq_len, buf.num_steps, seq_len)
    in_burn = ((t.view(-1, 1) > seg_starts - burn_in) & (t.view(-1, 1) < seg_starts)).any()
    assert in_burn, "no episode start strictly inside a burn-in"


@pytest.mark.parametrize(("encoder", "burn_in"), [(e, 8) for e in known_encoders()] + [("gtrxl", "exact")])
def test_training_forward_reproduces_every_rollout_step(tmp_path, monkeypatch, encoder, burn_in):
    cfg = _cfg(tmp_path, encoder, arch=TWO_LAYERS, burn_in=burn_in, update_epochs=3)
    trainer = Trainer(cfg, tmp_path, get_preset("paper"))
    _scale_heads(trainer.agent)
    agent, buf, k = trainer.agent, trainer.buffer, trainer.k
    for rollout in range(2):  # the second starts from a carried, non-zero state
        trainer.rollout()
        _assert_starts_inside_segments_and_burn_ins(buf, cfg.seq_len, 8)  # 8: the shortest burn-in here
        rngs = copy.deepcopy(trainer.mb_rngs)
        for epoch in range(cfg.update_epochs):  # the minibatch orders the update would use
            if agent.stateless:
                plan = step_minibatches(rngs, cfg.num_steps, cfg.num_minibatches)
            else:
                plan = segment_minibatches(rngs, cfg.num_steps, cfg.seq_len, cfg.num_minibatches)
            covered = torch.zeros(cfg.num_steps, k, dtype=torch.bool)
            for ids, new_lp, new_v, mask in _training_outputs(trainer, plan, monkeypatch):
                assert (mask == 1).all()
                kidx = torch.arange(k).view(-1, 1).expand_as(ids)
                covered[ids, kidx] = True
                log_ratio = (new_lp - buf.logprobs[ids, kidx]).abs()
                dv = (new_v - buf.values[ids, kidx]).abs()
                where = f"rollout {rollout}, epoch {epoch}"
                assert log_ratio.max() < 1e-5, (where, log_ratio.max().item(), ids[log_ratio > 1e-5].tolist())
                assert dv.max() < 1e-5, (where, dv.max().item(), ids[dv > 1e-5].tolist())
            assert covered.all(), f"steps never evaluated: {torch.nonzero(~covered).tolist()}"


@pytest.mark.parametrize("encoder", known_encoders())
def test_logged_ratio_is_one_on_first_minibatch(tmp_path, encoder):
    run = train(_cfg(tmp_path, encoder))
    m = pd.read_csv(run / "metrics.csv")
    assert (m.first_approx_kl.abs() < 1e-6).all(), m.first_approx_kl.tolist()
    assert (m.first_clipfrac == 0).all()


def test_dropout_makes_first_minibatch_ratio_differ(tmp_path):
    run = train(_cfg(tmp_path, "transformer", arch=dataclasses.replace(TINY, dropout=0.3)))
    m = pd.read_csv(run / "metrics.csv")
    assert (m.first_approx_kl.abs() > 1e-6).all()  # why --dropout 0 exists: rollouts run without dropout


def _perturb_encoder(agent: Agent, scale: float = 0.05, seed: int = 0) -> None:
    """Add N(0, scale^2) noise to every encoder weight: a weight change like that between PPO epochs."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in agent.actor_encoder.parameters():
            p.add_(scale * torch.randn(p.shape, generator=g))


def _state_after_single_steps(agent: Agent, buf: RolloutBuffer, begin: Tensor, n: int) -> State:
    """From the state stored at ``begin [K, S]``, ``n`` steps one at a time, one segment at a time.

    Plain loops over the buffer's tensors: an independent reference for the update's batched gather.
    """
    k = buf.k
    seeds = torch.arange(k)
    out: dict[str, list[Tensor]] = {key: [] for key in buf.states}
    agent.eval()
    with torch.no_grad():
        for s in range(begin.shape[1]):
            state = {key: v[begin[:, s], seeds].unsqueeze(1) for key, v in buf.states.items()}
            for j in range(n):
                t = begin[:, s] + j
                _, _, state = agent(buf.obs[t, seeds].view(1, k, 1, -1), state, buf.starts[t, seeds].view(1, k, 1))
            for key in out:
                out[key].append(state[key][:, 0])
    return {key: torch.stack(v, dim=1) for key, v in out.items()}


def _all_segments(cfg: TrainConfig) -> Tensor:
    return torch.arange(0, cfg.num_steps, cfg.seq_len).expand(cfg.num_seeds, -1)


@pytest.mark.parametrize("encoder", ["gru", "lstm", "gtrxl"])
def test_burn_in_changes_the_state_used(tmp_path, encoder):
    cfg = _cfg(tmp_path, encoder)
    trainer = Trainer(cfg, tmp_path, get_preset("paper"))
    trainer.rollout()
    _perturb_encoder(trainer.agent)  # the weights move, as in the epochs of an update
    buf, agent = trainer.buffer, trainer.agent
    t0 = _all_segments(cfg)  # [K, S]
    stored = buf.gather_state(t0)
    warmed = _warm_state(agent, buf, t0, cfg.burn_in)
    has_burn = t0 >= cfg.burn_in
    assert has_burn.any() and (~has_burn).any()
    for key in [k for k in stored if not k.endswith("valid")]:  # validity flags do not depend on weights
        diff = (warmed[key] - stored[key]).abs().flatten(2).amax(-1)
        assert (diff[has_burn] > 1e-6).all(), key  # re-warmed with the new weights
        assert (diff[~has_burn] == 0).all(), key  # segments at the rollout start keep the stored state
    # the warmed state is the encoder stepped over the burn_in preceding steps from their stored state
    expected = _state_after_single_steps(agent, buf, (t0 - cfg.burn_in).clamp(min=0), cfg.burn_in)
    for key in stored:
        torch.testing.assert_close(warmed[key][has_burn], expected[key][has_burn], rtol=0, atol=1e-6)


def test_exact_burn_in_rebuilds_gtrxl_memory(tmp_path):
    arch = dataclasses.replace(TINY, num_layers=2, memory_len=8)  # the paper's 2 layers x memory 8
    cfg = _cfg(tmp_path, "gtrxl", arch=arch, burn_in="exact")
    trainer = Trainer(cfg, tmp_path, get_preset("paper"))
    enc = trainer.agent.actor_encoder
    horizon = enc.state_horizon
    assert horizon == 2 * 8
    trainer.rollout()
    _perturb_encoder(trainer.agent)  # a weight change, as between PPO epochs
    buf, agent = trainer.buffer, trainer.agent
    t0 = _all_segments(cfg)[:, 2 * horizon // cfg.seq_len:]  # segments with 2 horizons of history
    # reference: stepping from twice the horizon back, the stored state there no longer matters
    reference = _state_after_single_steps(agent, buf, t0 - 2 * horizon, 2 * horizon)
    exact = _warm_state(agent, buf, t0, "exact")
    short = _warm_state(agent, buf, t0, 8)
    for key in reference:
        assert (exact[key] - reference[key]).abs().max() < 1e-6, key
    assert torch.equal(short["a/valid"], reference["a/valid"])  # validity does not depend on the weights

    def per_layer(mem: Tensor) -> Tensor:
        return mem.view(*mem.shape[:2], enc.num_layers, enc.memory_len, -1)

    diff = (per_layer(short["a/mem"]) - per_layer(reference["a/mem"])).abs().amax(dim=(0, 1, 3, 4))
    assert diff[0] < 1e-6  # layer 1's memory holds embeddings of the last 8 steps: rebuilt by 8
    assert diff[1] > 1e-3  # layer 2's memory saw 16 steps: burn-in 8 leaves old-weight traces


def test_exact_burn_in_needs_a_bounded_state_horizon(tmp_path):
    cfg = _cfg(tmp_path, "gru", burn_in="exact")
    trainer = Trainer(cfg, tmp_path, get_preset("paper"))
    trainer.rollout()
    with pytest.raises(ValueError, match="state_horizon"):
        _warm_state(trainer.agent, trainer.buffer, _all_segments(cfg), "exact")


@pytest.mark.parametrize("value", [-1, "x", 2.5, True])
def test_burn_in_setting_is_validated(value):
    with pytest.raises(ValueError, match="burn_in"):
        TrainConfig(burn_in=value)


def test_first_minibatch_log_ratio_is_logged_and_is_rounding_without_dropout(tmp_path):
    run = train(_cfg(tmp_path, "transformer"))
    m = pd.read_csv(run / "metrics.csv")
    assert (m.logratio_start_max < 1e-5).all(), m.logratio_start_max.tolist()
    assert (m.logratio_start_mean <= m.logratio_start_max).all()


def _diverging_rollout(monkeypatch, by: float = 0.01) -> None:
    """Store rollout log-probs ``by`` off what the policy computed: a rollout forward that rounds differently."""
    from sensorppo.ppo.buffer import RolloutBuffer

    add = RolloutBuffer.add

    def shifted(self, t, **kw):
        kw["logprob"] = kw["logprob"] + by
        add(self, t, **kw)

    monkeypatch.setattr(RolloutBuffer, "add", shifted)


@pytest.mark.parametrize("encoder", ["gru", "transformer"])
def test_first_minibatch_log_ratio_sees_a_rollout_forward_that_diverges(tmp_path, monkeypatch, encoder):
    _diverging_rollout(monkeypatch)
    m = pd.read_csv(train(_cfg(tmp_path, encoder)) / "metrics.csv")
    assert (m.logratio_start_max > 5e-3).all(), m.logratio_start_max.tolist()
    assert (m.logratio_start_mean > 5e-3).all()


@pytest.mark.parametrize("encoder", ["mlp", "gru", "transformer"])
def test_recomputed_old_log_probs_undo_a_diverging_rollout(tmp_path, monkeypatch, encoder):
    _diverging_rollout(monkeypatch)
    m = pd.read_csv(train(_cfg(tmp_path, encoder, old_logprob="recompute")) / "metrics.csv")
    assert (m.logratio_start_max < 1e-5).all(), m.logratio_start_max.tolist()
    assert (m.first_approx_kl.abs() < 1e-6).all()

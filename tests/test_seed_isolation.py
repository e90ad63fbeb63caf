"""Seeds stay independent when one stops early or fails: per-seed Adam, target_kl, frozen seeds."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
import torch

from sensorppo.checkpoint import load_checkpoint
from sensorppo.config import TrainConfig
from sensorppo.ppo.optim import KERNELS, SeedAdam
from sensorppo.train import Trainer, train

SHAPES = [(3, 5, 4), (3, 4), (3, 2)]


def _params(seed: int = 0) -> list[torch.nn.Parameter]:
    g = torch.Generator().manual_seed(seed)
    return [torch.nn.Parameter(torch.randn(*s, generator=g)) for s in SHAPES]


def _grads(step: int) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(1000 + step)
    return [torch.randn(*s, generator=g) for s in SHAPES]


def _step_side_by_side(a, b, opt_a, opt_b, steps: int = 20) -> None:
    """Give both parameter lists the same gradients and step both optimizers ``steps`` times."""
    for step in range(steps):
        for pa, pb, g in zip(a, b, _grads(step), strict=True):
            pa.grad, pb.grad = g.clone(), g.clone()
        opt_a.step()
        opt_b.step()


@pytest.mark.parametrize("kernel", KERNELS)
def test_seed_adam_matches_torch_adam_bitwise(kernel):
    a, b = _params(), _params()
    _step_side_by_side(a, b, SeedAdam(a, 3, lr=3e-4, eps=1e-5, kernel=kernel),
                       torch.optim.Adam(b, lr=3e-4, eps=1e-5, **{kernel: True}))
    for pa, pb in zip(a, b, strict=True):
        assert torch.equal(pa, pb)


@pytest.mark.parametrize("kernel", KERNELS)
def test_paused_seed_is_untouched_and_each_seed_matches_its_own_step_count(kernel):
    """Seed 1 skips steps 3-5; every seed must equal the same seed stepped alone on its own schedule."""
    ens = _params()
    opt = SeedAdam(ens, 3, lr=1e-2, eps=1e-5, kernel=kernel)
    solo = [[torch.nn.Parameter(p.detach()[k:k + 1].clone()) for p in _params()] for k in range(3)]
    solo_opt = [torch.optim.Adam(ps, lr=1e-2, eps=1e-5, **{kernel: True}) for ps in solo]
    for step in range(8):
        grads = _grads(step)
        active = torch.tensor([True, step not in (3, 4, 5), True])
        for p, g in zip(ens, grads, strict=True):
            p.grad = g.clone()
        before = [p.detach()[1].clone() for p in ens]
        opt.step(active=active)
        if not active[1]:
            for p, old in zip(ens, before, strict=True):
                assert torch.equal(p.detach()[1], old)
        for k in range(3):
            if active[k]:
                for p, g in zip(solo[k], grads, strict=True):
                    p.grad = g[k:k + 1].clone()
                solo_opt[k].step()
    assert opt.seed_steps.tolist() == [8, 5, 8]
    for k in range(3):
        for p, q in zip(ens, solo[k], strict=True):
            assert torch.equal(p.detach()[k:k + 1], q.detach())


def test_seed_adam_loads_a_torch_adam_state():
    a, b = _params(), _params()
    ref = torch.optim.Adam(a, lr=3e-4, eps=1e-5)
    for p, g in zip(a, _grads(0), strict=True):
        p.grad = g
    ref.step()
    ours = SeedAdam(b, 3, lr=3e-4, eps=1e-5)
    ours.load_state_dict(ref.state_dict())
    assert ours.seed_steps.tolist() == [1, 1, 1]
    with pytest.raises(ValueError, match="leading seed axis"):
        SeedAdam([torch.nn.Parameter(torch.zeros(2, 3))], 3)
    with pytest.raises(ValueError, match="kernel must be one of"):
        SeedAdam(b, 3, kernel="loop")


def test_fused_and_foreach_kernels_agree_to_float_rounding():
    a, b = _params(), _params()
    _step_side_by_side(a, b, SeedAdam(a, 3, lr=3e-4, eps=1e-5, kernel="fused"),
                       SeedAdam(b, 3, lr=3e-4, eps=1e-5, kernel="foreach"))
    for pa, pb in zip(a, b, strict=True):
        torch.testing.assert_close(pa, pb, rtol=0, atol=1e-6)


def test_a_recorded_config_without_adam_kernel_is_a_foreach_run(tmp_path):
    cfg = _cfg(tmp_path, "old")
    d = cfg.to_dict()
    d.pop("adam_kernel")
    (tmp_path / "config.json").write_text(json.dumps(d))
    assert cfg.adam_kernel == "fused"
    assert TrainConfig.load(tmp_path / "config.json").adam_kernel == "foreach"
    assert TrainConfig.from_dict(d).adam_kernel == "fused"  # a new config (spec, flags) takes the default


def _cfg(tmp_path, name, **kw):
    base = dict(env="Hopper-v4", encoder="mlp", failure="paper", seed=1, num_seeds=2, total_steps=768,
                num_steps=256, num_minibatches=4, update_epochs=3, checkpoint_every=1,
                run_dir=str(tmp_path / name), progress=False, tensorboard=False)
    base.update(kw)
    return TrainConfig(**base)


def test_one_bad_seed_is_frozen_and_the_others_finish(tmp_path, monkeypatch):
    original = Trainer.rollout
    snapshot: dict[str, list[torch.Tensor]] = {}

    def poisoned(self):
        out = original(self)
        if self.iteration == 1 and self.k == 2:  # the second rollout of the ensemble: seed 2 goes bad
            snapshot["seed2"] = [p.detach()[1].clone() for p in self.agent.parameters()]
            self.buffer.advantages[:, 1] = float("nan")
        return out

    monkeypatch.setattr(Trainer, "rollout", poisoned)
    run = train(_cfg(tmp_path, "ens"))
    status = json.loads((run / "status.json").read_text())
    assert status["state"] == "done"
    assert list(status["failed_seeds"]) == ["2"] and "non-finite loss at iteration 2" in status["failed_seeds"]["2"]
    agent = load_checkpoint(run / "model.pt")["agent"]
    for p, before in zip(agent.values(), snapshot["seed2"], strict=True):
        assert torch.equal(p[1], before)  # frozen: no optimizer step touched it after the failure
    # The healthy seed trained exactly as it does alone.
    alone = train(_cfg(tmp_path, "solo", num_seeds=1))
    solo = load_checkpoint(alone / "model.pt")["agent"]
    for key in solo:
        torch.testing.assert_close(agent[key][:1], solo[key], rtol=1e-5, atol=1e-6)
    m = pd.read_csv(run / "metrics.csv")
    assert m[m.seed == 2].failed.tolist() == [0, 1, 1] and (m[m.seed == 1].failed == 0).all()


def test_every_seed_failing_fails_the_run(tmp_path, monkeypatch):
    original = Trainer.rollout

    def poisoned(self):
        out = original(self)
        self.buffer.advantages[:] = float("nan")
        return out

    monkeypatch.setattr(Trainer, "rollout", poisoned)
    with pytest.raises(RuntimeError, match="every seed failed"):
        train(_cfg(tmp_path, "all"))
    assert json.loads((tmp_path / "all" / "status.json").read_text())["state"] == "failed"


def test_target_kl_stops_epochs_per_seed_like_cleanrl(tmp_path):
    run = train(_cfg(tmp_path, "kl", target_kl=1e-12, total_steps=512))
    m = pd.read_csv(run / "metrics.csv")
    assert (m.epochs == 1).all()  # CleanRL checks after each epoch: one epoch always runs
    off = pd.read_csv(train(_cfg(tmp_path, "nokl", total_steps=512)) / "metrics.csv")
    assert (off.epochs == 3).all()
    # A stopped seed draws no further minibatch permutations, as the same seed alone would not.
    trainer = Trainer(_cfg(tmp_path, "kl2", target_kl=1e-12), tmp_path / "kl2", _failure())
    trainer.rollout()
    from sensorppo.ppo.update import ppo_update

    ppo_update(trainer.agent, trainer.optimizer, trainer.buffer, trainer.cfg, trainer.mb_rngs, 1)
    for s, g in zip(trainer.cfg.seeds, trainer.mb_rngs, strict=True):
        fresh = np.random.default_rng([s, 2])
        fresh.permutation(256)
        assert g.bit_generator.state == fresh.bit_generator.state


def _failure():
    from sensorppo.failure import get_preset

    return get_preset("paper")


def test_target_kl_ensemble_equals_solo(tmp_path):
    # Seeds 1 and 2 stop after different epochs in iteration 2, so iteration 3 steps them with different counts.
    kw = dict(target_kl=0.005, update_epochs=4, total_steps=768, learning_rate=3e-3)
    ens = train(_cfg(tmp_path, "ens_kl", **kw))
    m = pd.read_csv(ens / "metrics.csv")
    a = load_checkpoint(ens / "model.pt")["agent"]
    for i, seed in enumerate((1, 2)):
        solo = train(_cfg(tmp_path, f"solo_kl{seed}", seed=seed, num_seeds=1, **kw))
        ms = pd.read_csv(solo / "metrics.csv")
        assert m[m.seed == seed].epochs.tolist() == ms.epochs.tolist()
        b = load_checkpoint(solo / "model.pt")["agent"]
        for key in b:
            torch.testing.assert_close(a[key][i:i + 1], b[key], rtol=1e-5, atol=1e-6)
    assert m.groupby("iteration").epochs.nunique().max() > 1  # the seeds really stopped at different epochs

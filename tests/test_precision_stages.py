"""The Transformer's bf16 precision policy: stages kept in fp32 (``transformer_fp32_stages``), and the bf16
emulation used to check bf16 learning on CPUs without bf16 hardware (benchmarks/bf16_emulation.py)."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from benchmarks.bf16_emulation import EmulatedBf16
from sensorppo.agent import Agent
from sensorppo.encoders import EncoderConfig

T, K, B, D = 6, 2, 3, 3


def _agent(precision: str, stages: str = "") -> Agent:
    torch.manual_seed(0)
    arch = EncoderConfig(hidden_size=16, num_layers=2, window=4, dropout=0.0, transformer_fp32_stages=stages)
    return Agent([1, 2], D, 1, encoder="transformer", arch=arch, precision=precision)


def _inputs() -> tuple[torch.Tensor, torch.Tensor]:
    x = torch.randn(T, K, B, D, generator=torch.Generator().manual_seed(1))
    start = torch.zeros(T, K, B, dtype=torch.bool)
    start[0] = True
    start[3, 0, 1] = True
    return x, start


def _sequence(agent: Agent) -> torch.Tensor:
    x, start = _inputs()
    with torch.no_grad():
        mean, value, _ = agent(x, agent.initial_state(B), start)
    return torch.cat([mean.flatten(), value.flatten()])


def _steps(agent: Agent) -> torch.Tensor:
    """The same steps one at a time (the rollout's path through the encoder)."""
    x, start = _inputs()
    state, means, values = agent.initial_state(B), [], []
    with torch.no_grad():
        for t in range(T):
            mean, value, state = agent(x[t:t + 1], state, start[t:t + 1])
            means.append(mean)
            values.append(value)
    return torch.cat([torch.cat(means).flatten(), torch.cat(values).flatten()])


def test_every_stage_in_fp32_is_the_fp32_model_exactly():
    reference = _sequence(_agent("fp32"))
    all_fp32 = _agent("bf16", "input,layers,pool")
    assert torch.equal(_sequence(all_fp32), reference)
    assert torch.equal(_steps(all_fp32), _steps(_agent("fp32")))


@pytest.mark.parametrize("stage", ["input", "attention", "layers", "pool"])
def test_each_stage_kept_in_fp32_changes_the_bf16_result(stage):
    plain = _sequence(_agent("bf16"))
    kept = _sequence(_agent("bf16", stage))
    assert not torch.equal(kept, plain), f"{stage} kept in fp32 changed nothing"
    # Keeping a stage in fp32 never makes the result further from fp32 than a few bf16 roundings.
    reference = _sequence(_agent("fp32"))
    assert (kept - reference).norm() / reference.norm() < 2e-2


@pytest.mark.parametrize("stages", ["", "input", "attention", "pool", "input,pool", "input,attention,pool",
                                    "layers"])
def test_sequence_and_step_paths_agree_within_bf16_rounding(stages):
    agent = _agent("bf16", stages)
    seq, step = _sequence(agent), _steps(agent)
    assert (seq - step).norm() / step.norm() < 2e-2


@pytest.mark.parametrize("dropout", [0.0, 0.1])
def test_the_attention_stage_runs_the_attention_itself_in_fp32(monkeypatch, dropout):
    # Its projections stay in bf16: only what lies between them (SDPA, or the written-out attention with
    # dropout in training) sees fp32 q, k, v; without the stage it sees bf16 ones.
    seen: list[torch.dtype] = []
    real_sdpa, real_softmax = F.scaled_dot_product_attention, torch.softmax

    def sdpa(q, *args, **kwargs):  # autocast would cast fp32 inputs to bf16 inside the op
        seen.append(torch.bfloat16 if torch.is_autocast_enabled("cpu") else q.dtype)
        return real_sdpa(q, *args, **kwargs)

    def softmax(x, *args, **kwargs):
        if x.dim() == 3 and x.shape[-1] == x.shape[-2]:  # the attention's [B, L, L] scores, not the pooling's
            seen.append(x.dtype)
        return real_softmax(x, *args, **kwargs)

    monkeypatch.setattr(F, "scaled_dot_product_attention", sdpa)
    monkeypatch.setattr(torch, "softmax", softmax)
    for stages, dtype in (("attention", torch.float32), ("", torch.bfloat16)):
        torch.manual_seed(0)
        arch = EncoderConfig(hidden_size=16, num_layers=2, window=4, dropout=dropout, transformer_fp32_stages=stages)
        agent = Agent([1, 2], D, 1, encoder="transformer", arch=arch, precision="bf16")
        agent.train(dropout > 0)
        seen.clear()
        _sequence(agent)
        assert seen and set(seen) == {dtype}, (stages, seen)


def test_fp32_stages_do_nothing_in_fp32():
    assert torch.equal(_sequence(_agent("fp32", "input,pool")), _sequence(_agent("fp32")))


def test_an_unknown_stage_is_refused_with_the_known_ones():
    with pytest.raises(ValueError, match=r"unknown stage\(s\) \['heads'\]; known: input, attention, layers, pool"):
        EncoderConfig(transformer_fp32_stages="input,heads").check()


@pytest.mark.parametrize("op", ["linear", "bmm", "baddbmm"])
def test_emulated_bf16_matmuls_equal_autocast_ones(op):
    g = torch.Generator().manual_seed(2)
    x, w = torch.randn(2, 64, 32, generator=g), torch.randn(2, 32, 48, generator=g)
    b = torch.randn(2, 1, 48, generator=g)
    call = {"linear": lambda: F.linear(x[0], w[0].T, b[0, 0]), "bmm": lambda: torch.bmm(x, w),
            "baddbmm": lambda: torch.baddbmm(b, x, w)}[op]
    with torch.autocast("cpu", dtype=torch.bfloat16):
        real = call()
        with EmulatedBf16() as mode:
            emulated = call()
    assert mode.calls == 1 and emulated.dtype == real.dtype == torch.bfloat16
    exact = call()
    # Equal up to fp32 accumulation order (a rare last-bit difference), far below bf16's own error.
    assert (emulated.float() - real.float()).norm() < 0.01 * (real.float() - exact).norm()


def test_emulation_leaves_ops_outside_autocast_alone():
    x = torch.randn(4, 8)
    with EmulatedBf16() as mode:
        y = F.linear(x, torch.eye(8))
    assert mode.calls == 0 and y.dtype == torch.float32 and torch.equal(y, x)

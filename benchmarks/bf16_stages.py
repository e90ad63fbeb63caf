"""Where bf16 autocast loses information in the Transformer, stage by stage, on real observations.

One rollout of the memory task (``sensorppo/PendulumNoVel-v1``, the settings of precision_learning.py) gives
the observation windows; the Transformer's forward is then replayed stage by stage twice on the same weights,
once in fp32 and once under bf16 autocast (each stage fed the previous stage's bf16 output, as in training),
and the relative error of every stage is printed, for the values and for their differences between
consecutive steps (a velocity inferred from positions lives in those differences). Prints the CPU model.

``--gradients`` also compares the *gradients* a PPO-shaped loss gives every parameter group under real bf16
autocast, under its fp32-kernel emulation (benchmarks/bf16_emulation.py), under the emulation with only
``scaled_dot_product_attention`` left to its real bf16 kernel, and under real bf16 with the Transformer's
``attention`` fp32 stage, each against fp32 on the same weights and windows: which part of bf16 distorts the
update, not only the forward.

    python benchmarks/bf16_stages.py [--steps 1024] [--seeds 2] [--gradients]
"""

from __future__ import annotations

import argparse
import contextlib
import platform
import sys
import tempfile
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def rel(a: torch.Tensor, b: torch.Tensor) -> float:
    """``||a - b|| / ||b||`` in float64."""
    a, b = a.double(), b.double()
    return float((a - b).norm() / b.norm().clamp_min(1e-30))


def cpu_model() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines() if Path("/proc/cpuinfo").exists() else []:
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return platform.processor() or "unknown CPU"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=1024)
    p.add_argument("--seeds", type=int, default=2)
    p.add_argument("--gradients", action="store_true", help="also compare the loss gradients (module docstring)")
    args = p.parse_args()
    from sensorppo.config import TrainConfig
    from sensorppo.encoders import EncoderConfig
    from sensorppo.envs import PENDULUM_NO_VEL
    from sensorppo.train import Trainer, check_config

    torch.set_num_threads(1)
    flags = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").exists() else ""
    print(f"CPU: {cpu_model()}; AMX-BF16: {'amx_bf16' in flags}; AVX512-BF16: {'avx512_bf16' in flags}; "
          f"torch {torch.__version__}")
    run = Path(tempfile.mkdtemp(prefix="bf16-stages-"))
    cfg = TrainConfig(env=PENDULUM_NO_VEL, encoder="transformer", failure="none", append_mask=False, seed=1,
                      num_seeds=args.seeds, total_steps=args.steps, num_steps=args.steps, num_minibatches=16,
                      gamma=0.95, arch=EncoderConfig(hidden_size=64, num_layers=1, window=8, dropout=0.0),
                      run_dir=str(run / "run"), progress=False, tensorboard=False)
    params, _ = check_config(cfg)
    (run / "run").mkdir()
    trainer = Trainer(cfg, run / "run", params)
    trainer.rollout()
    agent, buf = trainer.agent.eval(), trainer.buffer
    enc = agent.actor_encoder
    k, length = trainer.k, enc.window
    obs = buf.obs  # [T, K, D]: the normalized observations the policy saw
    # Windows of L consecutive observations (inside the rollout), one per step from step L-1 on.
    win = obs.unfold(0, length, 1).permute(1, 0, 3, 2).contiguous()  # [K, N, L, D]
    valid = torch.ones(win.shape[:3], dtype=torch.bool)

    act = buf.actions[length - 1:].transpose(0, 1)  # [K, N, A]

    def stages(bf16: bool) -> dict[str, torch.Tensor]:
        ctx = torch.autocast("cpu", dtype=torch.bfloat16) if bf16 else contextlib.nullcontext()
        with torch.no_grad(), ctx:
            return replay(agent, enc, win, valid, act)

    ref, low = stages(False), stages(True)
    print(f"{win.shape[1]} windows x {k} seeds, L = {length}, hidden {enc.out_dim}")
    print("| stage | rel. error of values | rel. error of step-to-step differences |")
    print("|---|---:|---:|")
    for name in ref:
        r, lo = ref[name].float(), low[name].float()
        # Consecutive windows are consecutive steps: axis 1 ([K, N, ...]); the log-prob is [1, K, N, 1].
        axis = 2 if name == "log-prob" else 1
        dr, dl = r.diff(dim=axis), lo.diff(dim=axis)
        print(f"| {name} | {rel(lo, r):.2e} | {rel(dl, dr):.2e} |")
    # The raw inputs themselves rounded to bf16: what the input projection sees under autocast.
    rounded = win.to(torch.bfloat16).float()
    print(f"| (observations rounded to bf16) | {rel(rounded, win):.2e} | "
          f"{rel(rounded.diff(dim=2), win.diff(dim=2)):.2e} |")
    if args.gradients:
        gradient_errors(agent, enc, win, valid, act)
    trainer.pipeline.close()


def replay(agent, enc, win: torch.Tensor, valid: torch.Tensor, act: torch.Tensor) -> dict[str, torch.Tensor]:  # noqa: ANN001
    """The Transformer's forward on windows ``[K, N, L, D]``, stage by stage, under the ambient autocast."""
    from sensorppo.encoders._window import fold_mask

    out: dict[str, torch.Tensor] = {}
    out["input projection"] = a = enc.w_in(win)
    out["+ positional encoding"] = h = a + enc.positions(valid)
    mask = fold_mask(valid)
    for i, layer in enumerate(enc.layers):
        out[f"layer {i + 1}"] = h = layer(h, mask)
    out["attention pooling"] = z = enc.pool_windows(h, valid)
    feat = z.float()
    out["actor head (mean)"] = mean = agent.actor_head(feat)
    out["critic head"] = agent.critic_head(feat).squeeze(-1)
    out["log-prob"] = agent.log_prob(mean.unsqueeze(0), act.unsqueeze(0))  # [1, K, N]
    return out


def _groups(enc: torch.nn.Module) -> dict[str, list[torch.nn.Parameter]]:
    """The encoder's parameters by block (names are the module's own prefixes)."""
    out: dict[str, list[torch.nn.Parameter]] = {}
    for name, param in enc.named_parameters():
        parts = name.split(".")
        key = ".".join(parts[:3]) if parts[0] == "layers" else parts[0]
        out.setdefault(key, []).append(param)
    return out


def gradient_errors(agent, enc, win: torch.Tensor, valid: torch.Tensor, act: torch.Tensor) -> None:  # noqa: ANN001
    """Print each parameter group's gradient error (and cosine to fp32) under the bf16 variants."""
    import torch.nn.functional as F

    from benchmarks.bf16_emulation import EmulatedBf16

    gen = torch.Generator().manual_seed(0)
    # A PPO-shaped loss at ratio 1: normalized advantages times the log-prob, plus the value error to
    # targets one unit away; fixed draws, the same in every variant.
    adv = torch.randn(win.shape[:2], generator=gen)
    target_noise = torch.randn(win.shape[:2], generator=gen)

    def grads(autocast: bool, emulate: frozenset | None, stages: tuple[str, ...] = ()) -> dict[str, torch.Tensor]:
        agent.zero_grad(set_to_none=True)
        for layer in enc.layers:  # the attention stage is a flag on each layer's attention
            layer.self_attn.fp32_core = "attention" in stages
        ctx = torch.autocast("cpu", dtype=torch.bfloat16) if autocast else contextlib.nullcontext()
        emu = EmulatedBf16(emulate) if emulate is not None else contextlib.nullcontext()
        with emu, ctx:
            out = replay(agent, enc, win, valid, act)
            value, logp = out["critic head"], out["log-prob"].reshape(adv.shape)
            loss = -(adv * logp).mean() + 0.5 * (value.float() - (value.detach().float() + target_noise)).pow(2).mean()
            loss.backward()
        for layer in enc.layers:
            layer.self_attn.fp32_core = False
        return {g: torch.cat([p.grad.flatten() for p in ps]) for g, ps in _groups(enc).items()}

    ref = grads(False, None)
    variants = {
        "real bf16 autocast": grads(True, None),
        "emulated (fp32 kernels on bf16-rounded values)": grads(True, frozenset()),
        "emulated, real bf16 attention kernel": grads(True, frozenset({F.scaled_dot_product_attention})),
        "real bf16, attention stage in fp32": grads(True, None, ("attention",)),
    }
    print("\nGradient of a PPO-shaped loss, rel. error against fp32 (cosine in brackets), per encoder block:")
    print("| block | " + " | ".join(variants) + " |")
    print("|---|" + "---:|" * len(variants))
    for g in ref:
        cells = [f"{rel(v[g], ref[g]):.2e} ({F.cosine_similarity(v[g], ref[g], dim=0):.4f})" for v in variants.values()]
        print(f"| {g} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()

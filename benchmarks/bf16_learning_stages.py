"""Which bf16 rounding stops the Transformer learning the memory task? Learning runs, one variant each.

``python benchmarks/bf16_learning_stages.py --variants fp32 fp32-obs-bf16 bf16-emulated ... --out runs/bf16-stages``
trains the Transformer on ``sensorppo/PendulumNoVel-v1`` with the settings of docs/results/precision-memory-task.md
(2 seeds x 150k steps, hidden 64, 1 layer, window 8, gamma 0.95, 1024-step rollouts, dropout 0, no failures),
same seeds in every variant, and prints a markdown table of each seed's last-50-episode return.

Variants:

- ``fp32``: the reference.
- ``fp32-obs-bf16``: fp32 everywhere, but the observations are rounded to bf16 where they enter the encoder
  (what autocast does to them before the input projection) -- the input-rounding hypothesis alone.
- ``bf16-emulated``: ``--precision bf16`` with its lower-precision ops emulated by fp32 kernels on bf16-rounded
  values (benchmarks/bf16_emulation.py; real bf16 kernels are 5-7x slower on CPUs without bf16 hardware).
- ``bf16-emulated-fp32-<stages>``: the same with the Transformer's ``fp32_stages`` (``+``-joined, e.g.
  ``bf16-emulated-fp32-input+pool``) kept in fp32.
- ``bf16-emulated-real-sdpa``: emulated, except scaled_dot_product_attention, which runs real bf16 autocast
  (its bf16 kernel, forward and backward, is the part the emulation does not reproduce).
- ``bf16``: real bf16 autocast (slow without AMX / AVX512-BF16).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch.nn.functional as F  # noqa: E402

from benchmarks.bf16_emulation import EmulatedBf16  # noqa: E402
from benchmarks.precision_learning import cpu_model  # noqa: E402


def _round_encoder_inputs(agent) -> None:  # noqa: ANN001
    """Round every observation to bf16 on its way into the encoders (a forward pre-hook)."""
    import torch

    def hook(_module, args):  # noqa: ANN001, ANN202
        x, *rest = args
        return (x.to(torch.bfloat16).float(), *rest)

    for enc in (agent.actor_encoder, agent.critic_encoder):
        if enc is not None:
            enc.register_forward_pre_hook(hook)


def config_for(variant: str, out: Path, steps: int, seeds: int):  # noqa: ANN201
    """The run's TrainConfig and whether the variant emulates bf16 / rounds the observations."""
    from sensorppo.config import TrainConfig
    from sensorppo.encoders import EncoderConfig
    from sensorppo.envs import PENDULUM_NO_VEL

    stages: tuple[str, ...] = ()
    if variant in ("fp32", "fp32-obs-bf16"):
        precision = "fp32"
    elif variant in ("bf16", "bf16-emulated", "bf16-emulated-real-sdpa"):
        precision = "bf16"
    elif variant.startswith("bf16-emulated-fp32-"):
        precision, stages = "bf16", tuple(variant.removeprefix("bf16-emulated-fp32-").split("+"))
    else:
        raise SystemExit(f"unknown variant {variant!r}; see the module docstring")
    arch = EncoderConfig(hidden_size=64, num_layers=1, window=8, dropout=0.0,
                         transformer_fp32_stages=",".join(stages))
    run_dir = out / variant
    cfg = TrainConfig(env=PENDULUM_NO_VEL, encoder="transformer", failure="none", append_mask=False, seed=1,
                      num_seeds=seeds, total_steps=steps, num_steps=1024, num_minibatches=16, gamma=0.95,
                      arch=arch, precision=precision, run_dir=str(run_dir), progress=False, tensorboard=False,
                      resume=(run_dir / "config.json").exists())
    return cfg, variant.startswith("bf16-emulated"), variant == "fp32-obs-bf16"


def run_one(variant: str, out: Path, steps: int, seeds: int) -> dict:
    """Train one variant (resuming an interrupted run) and summarize it."""
    import sensorppo.agent as agent_module
    from sensorppo.train import train

    cfg, emulate, round_obs = config_for(variant, out, steps, seeds)
    run_dir = Path(cfg.run_dir)
    status = run_dir / "status.json"
    if not (status.exists() and json.loads(status.read_text()).get("state") == "done"):
        original_init = agent_module.Agent.__init__
        if round_obs:
            def init(self, *a, **kw):  # noqa: ANN001, ANN002, ANN003, ANN202
                original_init(self, *a, **kw)
                _round_encoder_inputs(self)
            agent_module.Agent.__init__ = init
        try:
            real = frozenset({F.scaled_dot_product_attention}) if variant.endswith("real-sdpa") else frozenset()
            with EmulatedBf16(real) if emulate else contextlib.nullcontext():
                train(cfg)
        finally:
            agent_module.Agent.__init__ = original_init
    episodes = pd.read_csv(run_dir / "episodes.csv")
    last = episodes.groupby("seed").tail(50).groupby("seed")["return"].mean()
    metrics = pd.read_csv(run_dir / "metrics.csv")
    return {"variant": variant, "per_seed": [round(float(v), 1) for v in last], "mean": float(np.mean(last)),
            "steps_per_s": float(np.median(metrics.groupby("iteration").sps.first()))}


def curve(run_dir: Path, every: int = 25_000, width: int = 10_000) -> dict[int, list[float]]:
    """Per seed, the mean return of the episodes that ended in the ``width`` steps before each multiple of
    ``every`` (a learning curve at matched steps, readable while a run is still going)."""
    episodes = pd.read_csv(run_dir / "episodes.csv")
    out: dict[int, list[float]] = {}
    for at in range(every, int(episodes.global_step.max()) + 1, every):
        window = episodes[(episodes.global_step > at - width) & (episodes.global_step <= at)]
        out[at] = [round(float(v), 1) for v in window.groupby("seed")["return"].mean()]
    return out


def curves_table(out: Path, variants: list[str]) -> str:
    """Markdown: each variant's per-seed returns at matched steps (runs still going included)."""
    found = {v: curve(out / v) for v in variants if (out / v / "episodes.csv").exists()}
    steps = sorted({at for c in found.values() for at in c})
    lines = ["| variant | " + " | ".join(f"{at // 1000}k" for at in steps) + " |",
             "|---|" + "---:|" * len(steps)]
    for v, c in found.items():
        cells = [", ".join(f"{x:.0f}" for x in c[at]) if at in c else "" for at in steps]
        lines.append(f"| {v} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path("runs/bf16-stages"))
    p.add_argument("--variants", nargs="+", default=["fp32", "fp32-obs-bf16", "bf16-emulated"])
    p.add_argument("--steps", type=int, default=150_000)
    p.add_argument("--seeds", type=int, default=2)
    p.add_argument("--curves", action="store_true",
                   help="only print the variants' returns at matched steps (from what their runs wrote so far)")
    args = p.parse_args(argv)
    if args.curves:
        print(curves_table(args.out, args.variants))
        return
    import torch

    from sensorppo.util import configure_threads

    threads = configure_threads()
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    rows = []
    for variant in args.variants:
        rows.append(run_one(variant, args.out, args.steps, args.seeds))
        print(json.dumps(rows[-1]), flush=True)
    print(f"CPU: {cpu_model()}; torch {torch.__version__}, {threads} thread(s); {time.time() - t0:.0f} s in all")
    print("| variant | last-50-episode return per seed | mean | steps/s |")
    print("|---|---|---:|---:|")
    for r in rows:
        print(f"| {r['variant']} | {', '.join(map(str, r['per_seed']))} | {r['mean']:.1f} | {r['steps_per_s']:.0f} |")
    (args.out / "summary.json").write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()

"""Does bf16 change learning? The memory task with GRU and Transformer in fp32 and bf16, same seeds.

``python benchmarks/precision_learning.py --out runs/precision`` trains each (encoder, precision) on
``sensorppo/PendulumNoVel-v1`` with the settings of tests/test_memory_learning.py (2 seeds x 150k steps,
hidden 64, 1 layer, window 8, gamma 0.95, 1024-step rollouts, no failures) and prints a markdown table:
the mean return of each seed's last 50 training episodes, and the training speed; then, per encoder, bf16
minus fp32 paired by seed (the same seed starts from the same weights and env seeds in both precisions)
with a percentile bootstrap interval over seeds, beside the fp32 seeds' own range.

``--task hopper`` trains instead on Hopper-v4 under the paper's failures with the Hopper study's settings
(docs/results/specs/study-hopper-200k.toml: the paper's PPO and architecture tables, Adam ``foreach``), e.g.
``--task hopper --encoders transformer --seeds 2 --steps 100000``; the summary is the same (training
episodes run under the failures, so their return is the return under partial observability).
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import time
from pathlib import Path

import numpy as np
import pandas as pd


def cpu_model() -> str:
    """The CPU model name (lscpu), or the platform's processor string."""
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
        return next(line.split(":", 1)[1].strip() for line in out.splitlines() if line.startswith("Model name"))
    except (OSError, subprocess.CalledProcessError, StopIteration):
        return platform.processor() or "unknown CPU"


def task_config(task: str, encoder: str, precision: str, steps: int, seeds: int, device: str, run_dir: Path):
    """The TrainConfig of one (task, encoder, precision) cell; ``task`` is ``memory`` or ``hopper``."""
    from sensorppo.config import TrainConfig
    from sensorppo.encoders import EncoderConfig
    from sensorppo.envs import PENDULUM_NO_VEL

    common = dict(encoder=encoder, seed=1, num_seeds=seeds, total_steps=steps, precision=precision, device=device,
                  run_dir=str(run_dir), progress=False, tensorboard=False, resume=(run_dir / "config.json").exists())
    if task == "memory":
        return TrainConfig(env=PENDULUM_NO_VEL, failure="none", append_mask=False, num_steps=1024,
                           num_minibatches=16, gamma=0.95,
                           arch=EncoderConfig(hidden_size=64, num_layers=1, window=8, dropout=0.0), **common)
    if task == "hopper":
        return TrainConfig(env="Hopper-v4", failure="paper", adam_kernel="foreach", **common)
    raise ValueError(f"unknown task {task!r}; allowed: memory, hopper")


def run_one(out: Path, encoder: str, precision: str, steps: int, seeds: int, device: str = "cpu",
            up_to_step: int | None = None, task: str = "memory") -> dict:
    """Train one (encoder, precision) cell (resuming if it was interrupted) and summarize it.

    With ``up_to_step`` nothing is trained: the run as it stands is summarized over the episodes that ended
    by that step, so two runs stopped at different points compare at a step both reached.
    """
    from sensorppo.train import train

    run_dir = out / f"{encoder}-{precision}"
    cfg = task_config(task, encoder, precision, steps, seeds, device, run_dir)
    status = run_dir / "status.json"
    if up_to_step is None and not (status.exists() and json.loads(status.read_text()).get("state") == "done"):
        train(cfg)
    episodes = pd.read_csv(run_dir / "episodes.csv")
    if up_to_step is not None:
        reached = int(episodes.groupby("seed").global_step.max().min())
        if reached < up_to_step:
            raise SystemExit(f"{run_dir}: a seed reached only step {reached:,}, short of --up-to-step {up_to_step:,}")
        episodes = episodes[episodes.global_step <= up_to_step]
    last = episodes.groupby("seed").tail(50).groupby("seed")["return"].mean()
    metrics = pd.read_csv(run_dir / "metrics.csv")
    return {"encoder": encoder, "precision": precision,
            "per_seed": [round(float(v), 1) for v in last], "mean": float(np.mean(last)),
            "steps_per_s": float(np.median(metrics.groupby("iteration").sps.first())),
            "update_s": float(np.median(metrics.groupby("iteration").update_time.first()))}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path("runs/precision"))
    p.add_argument("--task", choices=["memory", "hopper"], default="memory",
                   help="memory: PendulumNoVel, no failures (default); hopper: Hopper-v4 under `paper`, study settings")
    p.add_argument("--encoders", nargs="+", default=["gru", "transformer"])
    p.add_argument("--steps", type=int, default=150_000)
    p.add_argument("--seeds", type=int, default=2)
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N or auto (the update's device)")
    p.add_argument("--precisions", nargs="+", choices=["fp32", "bf16"], default=["fp32", "bf16"],
                   help="train only these (run one precision per process to use two cores; a last call with "
                        "both trains nothing new and prints the table)")
    p.add_argument("--up-to-step", type=int, default=None,
                   help="train nothing; summarize each run over the episodes ended by this step (runs stopped early)")
    args = p.parse_args(argv)
    import torch

    from sensorppo.util import configure_threads

    threads = configure_threads()
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    rows = [run_one(args.out, enc, prec, args.steps, args.seeds, args.device, args.up_to_step, args.task)
            for enc in args.encoders for prec in args.precisions]
    plural = "s" if threads > 1 else ""
    where = torch.cuda.get_device_name(0) if args.device != "cpu" and torch.cuda.is_available() else "no GPU"
    print(f"CPU: {cpu_model()}; device {args.device} ({where}); torch {torch.__version__}, {threads} thread{plural}; "
          f"{time.time() - t0:.0f} s in all"
          + (f"; episodes ended by step {args.up_to_step:,}" if args.up_to_step is not None else ""))
    print("| encoder | precision | last-50-episode return per seed | mean | steps/s | update s/iter |")
    print("|---|---|---|---:|---:|---:|")
    for r in rows:
        print(f"| {r['encoder']} | {r['precision']} | {', '.join(map(str, r['per_seed']))} | {r['mean']:.1f} | "
              f"{r['steps_per_s']:.0f} | {r['update_s']:.2f} |")
    for enc in args.encoders:
        pair = [r for r in rows if r["encoder"] == enc]
        if len(pair) == 2:
            print(paired_difference(*pair))
    name = "summary.json" if args.up_to_step is None else f"summary-to-{args.up_to_step}.json"
    (args.out / name).write_text(json.dumps(rows, indent=2) + "\n")


def paired_difference(fp32: dict, bf16: dict, confidence: float = 0.95) -> str:
    """One line: bf16 − fp32 of the last-50-episode return, mean over seeds paired by seed, with a
    percentile bootstrap interval (scipy), and whether bf16's mean lies within the fp32 seeds' range."""
    from scipy import stats

    diff = np.asarray(bf16["per_seed"]) - np.asarray(fp32["per_seed"])
    lo, hi = float("nan"), float("nan")
    if diff.size >= 2:
        ci = stats.bootstrap((diff,), np.mean, confidence_level=confidence, method="percentile",
                             n_resamples=10_000, random_state=0).confidence_interval
        lo, hi = ci.low, ci.high
    spread = (min(fp32["per_seed"]), max(fp32["per_seed"]))
    inside = spread[0] <= bf16["mean"] <= spread[1]
    return (f"{fp32['encoder']}: bf16 − fp32 = {diff.mean():+.1f} [{lo:+.1f}, {hi:+.1f}] (mean over {diff.size} "
            f"seeds, paired, percentile bootstrap {confidence:.0%}); per seed {', '.join(f'{d:+.1f}' for d in diff)}; "
            f"fp32 seeds range {spread[0]:.1f} … {spread[1]:.1f}, bf16 mean {bf16['mean']:.1f} "
            f"{'inside' if inside else 'outside'} it")


if __name__ == "__main__":
    main()

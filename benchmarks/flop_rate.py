"""How close each encoder's training minibatch runs to this CPU's matmul rate: FLOPs counted, time measured.

For every ``--encoders`` x ``--seeds``: the FLOPs of one training minibatch (``before_after.make_minibatch``:
burn-in, forward over 4 segments of 16 steps per seed, backward, clipping, Adam) counted by
``torch.utils.flop_counter.FlopCounterMode`` (matmuls, batched matmuls, convolutions and attention: the
arithmetic that can run at the matmul rate), its median CPU seconds, and the achieved GFLOP/s against the
rate of a plain fp32 matmul of the encoders' typical shape measured in the same process. A minibatch near
that rate is bound by arithmetic: only fewer FLOPs (or more threads, or another device) make it faster.

    python benchmarks/flop_rate.py --encoders transformer units gru --seeds 1 8 --reps 3
"""

from __future__ import annotations

import argparse
import platform
import sys
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.before_after import make_minibatch, time_calls  # noqa: E402


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def matmul_rate(rows: int = 8192, inner: int = 128, cols: int = 512, reps: int = 20) -> float:
    """GFLOP/s of an fp32 ``[rows, inner] @ [inner, cols]`` matmul (the attention encoders' feed-forward shape)."""
    a, b = torch.randn(rows, inner), torch.randn(inner, cols)
    _, cpu = time_calls(lambda: a @ b, reps)
    return 2 * rows * inner * cols / cpu / 1e9


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--encoders", nargs="+", default=["mlp", "gru", "lstm", "transformer", "gtrxl", "units"])
    p.add_argument("--seeds", nargs="+", type=int, default=[1, 8])
    p.add_argument("--reps", type=int, default=3, help="timed minibatches per configuration")
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    peak = matmul_rate()
    print(f"CPU: {cpu_model()}; torch {torch.__version__}, {args.threads} thread(s); "
          f"fp32 matmul 8192x128 @ 128x512: {peak:.1f} GFLOP/s")
    print("| encoder | K | GFLOP per minibatch | CPU s | achieved GFLOP/s | share of the matmul rate |")
    print("|---|---:|---:|---:|---:|---:|")
    for encoder in args.encoders:
        for k in args.seeds:
            minibatch, _ = make_minibatch(encoder, k)
            minibatch()  # warm-up outside the counter
            with FlopCounterMode(display=False) as counter:
                minibatch()
            gflop = counter.get_total_flops() / 1e9
            _, cpu = time_calls(minibatch, args.reps)
            rate = gflop / cpu
            print(f"| {encoder} | {k} | {gflop:.2f} | {cpu:.4f} | {rate:.1f} | {rate / peak:.0%} |", flush=True)


if __name__ == "__main__":
    main()

"""How close each encoder's training minibatch runs to this CPU's matmul rate: FLOPs counted, time measured.

For every ``--encoders`` x ``--seeds``: the FLOPs of one training minibatch (``before_after.make_minibatch``:
burn-in, forward over 4 segments of 16 steps per seed, backward, clipping, Adam) counted by
``torch.utils.flop_counter.FlopCounterMode`` (matmuls, batched matmuls, convolutions and attention: the
arithmetic that can run at the matmul rate), its median CPU seconds, and the achieved GFLOP/s against the
rate of a plain fp32 matmul of the encoders' typical shape measured in the same process. A minibatch near
that rate is bound by arithmetic: only fewer FLOPs (or more threads, or another device) make it faster.

    python benchmarks/flop_rate.py --encoders transformer units gru --seeds 1 8 --reps 3
    python benchmarks/flop_rate.py --precisions fp32 bf16     # also the bf16 autocast speed ratio per row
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
    p.add_argument("--precisions", nargs="+", default=["fp32"], choices=["fp32", "bf16"],
                   help="encoder arithmetic; with several, a speed ratio against the first")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    peak = matmul_rate()
    print(f"CPU: {cpu_model()}; torch {torch.__version__}, {args.threads} thread(s); "
          f"fp32 matmul 8192x128 @ 128x512: {peak:.1f} GFLOP/s")
    first = args.precisions[0]
    ratio_head = "".join(f" {first} / {p} |" for p in args.precisions[1:])
    print(f"| encoder | K | precision | GFLOP per minibatch | CPU s | achieved GFLOP/s | share of the matmul rate |"
          f"{ratio_head}")
    print("|---|---:|---|---:|---:|---:|---:|" + "---:|" * (len(args.precisions) - 1))
    for encoder in args.encoders:
        for k in args.seeds:
            seconds: dict[str, float] = {}
            for precision in args.precisions:
                minibatch, _ = make_minibatch(encoder, k, precision)
                minibatch()  # warm-up outside the counter
                with FlopCounterMode(display=False) as counter:
                    minibatch()
                gflop = counter.get_total_flops() / 1e9
                _, seconds[precision] = time_calls(minibatch, args.reps)
                rate = gflop / seconds[precision]
                ratios = "".join(f" {seconds[first] / seconds[p]:.2f} |" if p in seconds and p != first else ""
                                 for p in args.precisions[1:]) if precision == args.precisions[-1] else ""
                print(f"| {encoder} | {k} | {precision} | {gflop:.2f} | {seconds[precision]:.4f} | {rate:.1f} | "
                      f"{rate / peak:.0%} |{ratios}", flush=True)


if __name__ == "__main__":
    main()

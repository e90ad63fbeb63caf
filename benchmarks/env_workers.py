"""``EnvPipeline`` with its K envs in N worker processes, on a simulator that sleeps 2 ms per step.

Every configuration (K seeds, N workers) is built once and stepped in turns of ``--chunk`` steps for
``--rounds`` rounds (the order rotates), in this process; reported: the median over rounds of the aggregate
steps/s, and each N > 1 against N = 1 at the same K. It measures and prints; it asserts nothing.

    python benchmarks/env_workers.py --seeds 2 8 --workers 1 2 --out bench-out
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))  # slow_env, also for the spawned workers


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="slow_env:SleepyPendulum-v0")
    p.add_argument("--seeds", nargs="+", type=int, default=[2, 8], metavar="K")
    p.add_argument("--workers", nargs="+", type=int, default=[1, 2], metavar="N")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--chunk", type=int, default=100, help="steps per configuration and round")
    p.add_argument("--out", type=Path, default=Path("bench-out"))
    args = p.parse_args(argv)

    from sensorppo.envs.custom import EnvSpec, allow_spec
    from sensorppo.envs.pipeline import EnvPipeline
    from sensorppo.failure import resolve_failure

    spec = EnvSpec(args.env)
    allow_spec(spec)
    pipes, rates = {}, {}
    for k in args.seeds:
        for n in (n for n in args.workers if n <= k):  # every worker steps at least one env
            t0 = time.perf_counter()
            pipe = EnvPipeline(spec, list(range(1, k + 1)), resolve_failure("paper"), env_workers=n)
            pipe.reset()
            pipe.step(np.zeros((k, pipe.act_dim)))
            print(f"K={k} N={n}: built and first step in {time.perf_counter() - t0:.1f} s", flush=True)
            pipes[k, n], rates[k, n] = pipe, []
    rng = np.random.default_rng(0)
    keys = list(pipes)
    for r in range(args.rounds):
        for key in keys[r % len(keys):] + keys[: r % len(keys)]:
            pipe, k = pipes[key], key[0]
            actions = rng.uniform(pipe.act_low, pipe.act_high, (args.chunk, k, pipe.act_dim))
            t0 = time.perf_counter()
            for a in actions:
                pipe.step(a)
            rates[key].append(args.chunk * k / (time.perf_counter() - t0))
    for pipe in pipes.values():
        pipe.close()
    model = next((ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                  if ln.startswith("model name")), "unknown")
    lines = [f"`{args.env}` (2 ms sleep per step), EnvPipeline with the paper failure preset, random actions. "
             f"Machine: {model}, {os.cpu_count()} CPUs, {platform.platform()}, shared with other processes "
             f"(1-min load {os.getloadavg()[0]:.1f}). Median of {args.rounds} interleaved rounds of {args.chunk} "
             f"steps.", "", "| K seeds | N workers | steps/s (all seeds) | vs N = 1 |", "|---:|---:|---:|---:|"]
    for k, n in keys:
        med = statistics.median(rates[k, n])
        base = statistics.median(rates[k, args.workers[0]])
        lines.append(f"| {k} | {n} | {med:,.0f} | {med / base:.2f}× |")
    text = "\n".join(lines) + "\n"
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "env-workers.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()

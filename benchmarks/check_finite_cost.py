"""What ``--check-finite`` costs: one rollout per setting, with and without the per-step policy checks.

``python benchmarks/check_finite_cost.py [--repeats 5]`` prints the CPU model and, per encoder, the median
rollout time of 1024 steps x 4 seeds on Hopper-v4 with the check off and on, interleaved.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
from pathlib import Path

from sensorppo.config import TrainConfig
from sensorppo.failure import get_preset
from sensorppo.train import Trainer
from sensorppo.util import configure_threads


def cpu_model() -> str:
    """The CPU model name from /proc/cpuinfo."""
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return "unknown CPU"


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--encoders", nargs="+", default=["mlp", "gru"])
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args(argv)
    configure_threads()
    tmp = Path(tempfile.mkdtemp())
    times: dict[tuple[str, bool], list[float]] = {}
    for rep in range(args.repeats):
        for enc in args.encoders:
            for check in (False, True):
                cfg = TrainConfig(env="Hopper-v4", encoder=enc, num_seeds=4, num_steps=1024, total_steps=1024,
                                  check_finite=check, run_dir=str(tmp / f"{enc}-{check}-{rep}"), progress=False,
                                  tensorboard=False)
                _, seconds = Trainer(cfg, tmp, get_preset("paper")).rollout()
                times.setdefault((enc, check), []).append(seconds)
    print(f"CPU: {cpu_model()}; median of {args.repeats} interleaved rollouts of 1024 steps x 4 seeds")
    for enc in args.encoders:
        off, on = statistics.median(times[(enc, False)]), statistics.median(times[(enc, True)])
        print(f"{enc:12s} off {off:6.2f} s   --check-finite {on:6.2f} s   ratio {on / off:.3f}")


if __name__ == "__main__":
    main()

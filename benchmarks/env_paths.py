"""Env stepping paths measured side by side in one process, interleaved in short chunks.

On a shared machine the load drifts within seconds, so separate processes measured one after another
can differ by 1.7x for reasons that have nothing to do with the code. Here every configuration (each
stepping path of ``benchmarks/env_rows.py`` at each K, and ``EnvPipeline`` on each path) is built once and
then stepped in chunks of ``--chunk`` steps, the configurations taking turns (the order rotates every
round), so each ratio compares chunks measured seconds apart. Reported per configuration: the median over
rounds of wall-clock and CPU-time steps/s; per ratio: the median, minimum and maximum of the per-round
ratios. It measures and prints; it asserts nothing.

    python benchmarks/env_paths.py --env-ids Hopper-v4 Walker2d-v4 --rounds 9 --out bench-out
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import env_rows  # noqa: E402  (the benchmark's own module beside this file)


def configurations(env_ids: list[str], seeds: list[int]) -> list[tuple[str, str, str, int]]:
    """``(name, kind, path, K)`` of every measured configuration; kind ``loop`` or ``pipeline``."""
    out = []
    for env_id in env_ids:
        out += [(f"{env_id} {path} K={k}", "loop", path, k) for path in env_rows.ENV_PATHS for k in seeds]
        out += [(f"{env_id} pipeline/{path} K={k}", "pipeline", path, k) for path in env_rows.PIPELINE_PATHS
                for k in seeds]
    return out


def run(env_ids: list[str], seeds: list[int], rounds: int, chunk: int) -> dict[str, Any]:
    runners: dict[str, tuple[Any, Any]] = {}
    rng = np.random.default_rng(0)
    for env_id in env_ids:
        for name, kind, path, k in configurations([env_id], seeds):
            if kind == "loop":
                step, space, _ = env_rows.loop_runner(env_id, path, k)
                low, high, dtype = space.low, space.high, space.dtype
            else:
                step, pipe, _ = env_rows.pipeline_runner(env_id, path, k)
                low, high, dtype = pipe.act_low, pipe.act_high, np.float64
            actions = rng.uniform(low, high, (chunk, k, low.size)).astype(dtype)
            step(actions[: min(64, chunk)])  # warm-up
            runners[name] = (step, actions)
    names = list(runners)
    wall: dict[str, list[float]] = {n: [] for n in names}
    cpu: dict[str, list[float]] = {n: [] for n in names}
    for r in range(rounds):
        for name in names[r % len(names):] + names[: r % len(names)]:
            step, actions = runners[name]
            w0, c0 = time.perf_counter(), time.process_time()
            step(actions)
            steps = actions.shape[0] * actions.shape[1]
            wall[name].append(steps / (time.perf_counter() - w0))
            cpu[name].append(steps / max(time.process_time() - c0, 1e-9))
    return {"wall": wall, "cpu": cpu, "names": names}


def ratio_rows(env_ids: list[str], k: int) -> list[tuple[str, str, str, float | None]]:
    rows = []
    for e in env_ids:
        rows += [
            (f"{e}: pipeline K={k} (batched) / gymnasium, one env", f"{e} pipeline/batched K={k}", f"{e} gym K=1", 2.0),
            (f"{e}: pipeline K={k}, batched / per-env FastStepper", f"{e} pipeline/batched K={k}",
             f"{e} pipeline/per-env K={k}", None),
            (f"{e}: pipeline K={k}, batched / gymnasium env.step", f"{e} pipeline/batched K={k}",
             f"{e} pipeline/gym K={k}", None),
            (f"{e}: batched stepper / gymnasium, K={k}", f"{e} batched K={k}", f"{e} gym K={k}", None),
            (f"{e}: FastStepper / gymnasium, K={k}", f"{e} fast K={k}", f"{e} gym K={k}", None),
            (f"{e}: physics alone / gymnasium, K={k} (bound on any path)", f"{e} physics K={k}",
             f"{e} gym K={k}", None),
            (f"{e}: physics alone K={k} / gymnasium, one env (bound on the pipeline ratio)", f"{e} physics K={k}",
             f"{e} gym K=1", None),
        ]
    return rows


def report(res: dict[str, Any], env_ids: list[str], k: int, args: argparse.Namespace) -> str:
    model = next((ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                  if ln.startswith("model name")), "unknown")
    lines = [f"Machine: {model}, {platform.platform()}; shared with other processes (1-min load at end "
             f"{os.getloadavg()[0]:.1f}). {args.rounds} rounds of {args.chunk} steps per env per "
             f"configuration, interleaved, one process.", "",
             "| configuration | steps/s (wall, median) | steps/s (CPU time, median) |", "|---|---:|---:|"]
    for n in res["names"]:
        lines.append(f"| {n} | {statistics.median(res['wall'][n]):,.0f} | {statistics.median(res['cpu'][n]):,.0f} |")
    lines += ["", "| ratio (per round) | wall median [min, max] | CPU-time median [min, max] | target |",
              "|---|---:|---:|---:|"]
    for label, num, den, target in ratio_rows(env_ids, k):
        if num not in res["wall"] or den not in res["wall"]:
            continue
        cells = []
        for key in ("wall", "cpu"):
            q = [a / b for a, b in zip(res[key][num], res[key][den], strict=True)]
            cells.append(f"{statistics.median(q):.2f} [{min(q):.2f}, {max(q):.2f}]")
        lines.append(f"| {label} | {cells[0]} | {cells[1]} | {'—' if target is None else f'≥ {target:g}'} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env-ids", nargs="+", default=["Hopper-v4", "Walker2d-v4"])
    p.add_argument("--seeds", nargs="+", type=int, default=[1, 8], metavar="K")
    p.add_argument("--rounds", type=int, default=9)
    p.add_argument("--chunk", type=int, default=256, help="steps per env per configuration and round")
    p.add_argument("--out", type=Path, default=Path("bench-out"))
    args = p.parse_args(argv)
    res = run(args.env_ids, args.seeds, args.rounds, args.chunk)
    text = report(res, args.env_ids, max(args.seeds), args)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "env-paths.json").write_text(json.dumps(res, indent=1) + "\n")
    (args.out / "env-paths.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()

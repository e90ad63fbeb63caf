"""``sensorppo info RUN_DIR``: what a run is and how far it got, from the files it wrote.

Reads ``config.json``, ``status.json``, ``episodes.csv`` (recent training returns), ``eval.csv`` (when
the run was evaluated) and which checkpoints exist; loads no model, so it is instant on any run,
finished, running or failed.
"""

from __future__ import annotations

import csv
import json
import math
import statistics
from pathlib import Path
from typing import Any

from sensorppo import rundir
from sensorppo.envs.custom import record_fields
from sensorppo.failure.settings import describe_settings

RECENT_EPISODES = 10
"""Training episodes per seed averaged into "recent return" (the progress line's window)."""


MAX_CSV_BYTES = 2**30
"""The largest record info reads (bounded before reading)."""


def _read_csv(path: Path, columns: tuple[str, ...]) -> list[dict[str, str]]:
    """The rows of a run's CSV record; a file too large, without ``columns`` or with short rows is one error
    naming it (a damaged record is reported, never guessed at)."""
    if not path.exists():
        return []
    if path.stat().st_size > MAX_CSV_BYTES:
        raise rundir.RunDirError(f"{path} is {path.stat().st_size:,} bytes, over the bound of {MAX_CSV_BYTES:,}")
    with path.open(newline="", encoding="utf-8-sig", errors="replace") as f:
        reader = csv.DictReader(f)
        missing = [c for c in columns if c not in (reader.fieldnames or [])]
        if missing:
            raise rundir.RunDirError(f"{path} lacks the columns {missing}: damaged, or not written by sensorppo")
        rows = []
        for line, row in enumerate(reader, start=2):
            if None in row.values() or None in row:  # a short row (missing cells) or a long one
                raise rundir.RunDirError(f"{path} line {line}: the row's cells do not match the header's "
                                         f"{len(reader.fieldnames or [])} columns: the file is damaged")
            rows.append(row)
    return rows


def _int(text: str, path: Path, column: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise rundir.RunDirError(f"{path}: column {column!r} holds {printable(text)!r}, not an integer") from None


def printable(text: Any) -> str:
    """``text`` with control characters (terminal escapes included) shown escaped: safe to print."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in str(text))


def _float(text: str | None) -> float:
    try:
        return float(text) if text not in (None, "") else math.nan
    except ValueError:
        return math.nan


def _recent_returns(rows: list[dict[str, str]], seeds: list[int], path: Path) -> dict[str, dict[str, Any]]:
    per_seed: dict[int, list[float]] = {s: [] for s in seeds}
    for row in rows:
        seed = _int(row["seed"], path, "seed")
        if seed in per_seed:
            per_seed[seed].append(_float(row["return"]))
    out = {}
    for seed, returns in per_seed.items():
        recent = [r for r in returns[-RECENT_EPISODES:] if math.isfinite(r)]
        out[str(seed)] = {"recent_mean": statistics.fmean(recent) if recent else None,
                          "recent_episodes": len(recent), "episodes": len(returns)}
    return out


def _evaluation(rows: list[dict[str, str]], path: Path) -> dict[str, dict[str, Any]]:
    """Per evaluation condition: episodes, seeds, pooled median and mean, and each seed's mean."""
    by_cond: dict[str, dict[int, list[float]]] = {}
    for row in rows:
        seed = _int(row["seed"], path, "seed")
        by_cond.setdefault(printable(row["eval_failure"]), {}).setdefault(seed, []).append(_float(row["return"]))
    out = {}
    for cond, per_seed in by_cond.items():
        pooled = [r for rs in per_seed.values() for r in rs]
        seed_means = {str(s): statistics.fmean(rs) for s, rs in sorted(per_seed.items())}
        out[cond] = {"episodes": len(pooled), "seeds": sorted(per_seed), "median": statistics.median(pooled),
                     "mean": statistics.fmean(pooled), "seed_means": seed_means}
    return out


def run_info(run_dir: str | Path) -> dict[str, Any]:
    """A run's summary as a JSON-ready dict (see the module docstring for the sources)."""
    run_dir = Path(run_dir)
    cfg_path = run_dir / rundir.CONFIG
    if not cfg_path.exists():
        raise FileNotFoundError(f"{run_dir} is not a run directory (no config.json; runs are written by "
                                f"sensorppo train or sensorppo grid)")
    cfg = rundir.read_config(cfg_path)
    status = rundir.read_status(run_dir)  # torn or wrong-typed: one line naming the file and the key
    steps_done = status.get("global_step")
    if steps_done is None:  # a run killed before its first status write: the metrics tell
        metrics = _read_csv(run_dir / rundir.METRICS, ("global_step",))
        steps_done = _int(metrics[-1]["global_step"], run_dir / rundir.METRICS, "global_step") if metrics else 0
    info: dict[str, Any] = {
        "run_dir": str(run_dir), "env": cfg.env, **record_fields(cfg.env_spec), "action_space": cfg.action_space,
        "encoder": cfg.encoder,
        "preset": cfg.preset,
        "failure": describe_settings(cfg.failure_settings), "mask_appended": cfg.mask_appended,
        "seeds": cfg.seeds, "state": status.get("state", "unknown"),
        "steps_done": int(steps_done), "total_steps": cfg.total_steps,
        "iteration": status.get("iteration"), "num_iterations": cfg.num_iterations,
        "updated": status.get("updated"), "error": status.get("error"),
        "failed_seeds": {str(s): printable(why) for s, why in (status.get("failed_seeds") or {}).items()},
        "checkpoints": [name for name in (rundir.MODEL, f"{rundir.CHECKPOINTS}/{rundir.LAST}")
                        if (run_dir / name).exists()],
        "training_returns": _recent_returns(_read_csv(run_dir / rundir.EPISODES, ("seed", "return")), cfg.seeds,
                                            run_dir / rundir.EPISODES),
        "evaluation": _evaluation(_read_csv(run_dir / rundir.EVAL, ("eval_failure", "seed", "return")),
                                  run_dir / rundir.EVAL),
    }
    return info


def _fmt(x: float | None) -> str:
    return "n/a" if x is None or not math.isfinite(x) else f"{x:.1f}"


def format_info(info: dict[str, Any]) -> str:
    """The summary in a few lines."""
    made = [f"imports {', '.join(info['env_imports'])}"] if info.get("env_imports") else []
    made += [f"kwargs {json.dumps(info['env_kwargs'])}"] if info.get("env_kwargs") else []
    env = f"{info['env']} ({'; '.join(made)})" if made else info["env"]
    lines = [
        f"{info['run_dir']}: {env}{' (discrete actions)' if info['action_space'] == 'discrete' else ''}, "
        f"encoder {info['encoder']} (preset {info['preset']}, mask "
        f"{'appended' if info['mask_appended'] else 'not appended'}), trained under failure {info['failure']}",
        f"seeds {', '.join(map(str, info['seeds']))} | {info['state']} | {info['steps_done']:,}/"
        f"{info['total_steps']:,} steps per seed (iteration {info['iteration'] or 0}/{info['num_iterations']}) | "
        f"checkpoints: {', '.join(info['checkpoints']) or 'none'}",
    ]
    if info["error"]:
        lines.append(f"error: {printable(info['error'])}")
    rets = info["training_returns"]
    lines.append(f"recent training return (mean of each seed's last {RECENT_EPISODES} episodes): " + ", ".join(
        f"seed {s} {_fmt(r['recent_mean'])}" + (f" ({r['recent_episodes']} ep.)"
                                                 if r["recent_episodes"] < RECENT_EPISODES else "")
        for s, r in rets.items()))
    if info["evaluation"]:
        for cond, ev in info["evaluation"].items():
            per_seed = ", ".join(f"{s}: {_fmt(m)}" for s, m in ev["seed_means"].items())
            lines.append(f"evaluation under {cond}: median {_fmt(ev['median'])}, mean {_fmt(ev['mean'])} "
                         f"({ev['episodes']} episodes; per-seed means {per_seed})")
    else:
        lines.append("evaluation: none (no eval.csv; sensorppo evaluate RUN_DIR writes it)")
    failed = info["failed_seeds"]
    lines.append("failed seeds: " + ("; ".join(f"{s} ({why})" for s, why in failed.items()) if failed else "none"))
    # Everything shown came from the run's files: no control character (a terminal escape) reaches the screen.
    return "\n".join(printable(line) for line in lines)

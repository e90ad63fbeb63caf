"""``sensorppo info RUN_DIR``: what a run is and how far it got, from the files it wrote.

Reads ``config.json``, ``status.json``, ``episodes.csv`` (recent training returns), ``eval.csv`` (when
the run was evaluated) and which checkpoints exist; loads no model, so it is instant on any run,
finished, running or failed. It imports neither torch nor the training config (whose encoder settings
need torch): the keys it shows are read from config.json directly, each checked for its type
(:class:`RunRecord`), and what they mean (seeds, failure condition, mask) is computed as the config does.
"""

from __future__ import annotations

import csv
import json
import math
import statistics
from pathlib import Path
from typing import Any

from sensorppo import rundir
from sensorppo.util import printable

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


MAX_SEEDS = 10_000
"""``sensorppo.config.MAX_SEEDS``: a record asking for more seeds is refused before any list is built."""
_DEFAULTS: dict[str, Any] = {
    "env": "Hopper-v4", "encoder": "mlp", "preset": "paper", "failure": "paper", "action_space": "box",
    "seed": 1, "num_seeds": 1, "total_steps": 1_000_000, "num_steps": 2048, "failure_start": "stationary",
    "fault": "zero", "fault_scale": 0.1, "drift_kind": "walk", "drift_reset": True, "mask_visible": True,
    "append_mask": None, "p_fail": None, "p_recover": None, "p_group_fail": None, "p_group_recover": None,
    "groups": None, "failure_file": None, "env_imports": [], "env_kwargs": None,
}
"""The ``TrainConfig`` defaults of the keys info reads (a record leaves some out at their defaults)."""
_TYPES: dict[str, tuple[type, ...]] = {
    "env": (str,), "encoder": (str,), "preset": (str,), "failure": (str,), "action_space": (str,), "seed": (int,),
    "num_seeds": (int,), "total_steps": (int,), "num_steps": (int,), "failure_start": (str,), "fault": (str,),
    "fault_scale": (int, float), "drift_kind": (str,), "drift_reset": (bool,), "mask_visible": (bool,),
    "append_mask": (bool, type(None)), "p_fail": (int, float, type(None)), "p_recover": (int, float, type(None)),
    "p_group_fail": (int, float, type(None)), "p_group_recover": (int, float, type(None)),
    "groups": (int, str, type(None)), "failure_file": (dict, type(None)), "env_imports": (list,),
    "env_kwargs": (dict, type(None)),
}


def _type_name(types: tuple[type, ...]) -> str:
    """``int``, ``float | None``: as the training config names a key's type in its errors."""
    names = ["float" if t is float else t.__name__ for t in types if t is not type(None) and
             not (t is int and float in types)]
    return " | ".join(names + (["None"] if type(None) in types else []))


class RunRecord:
    """The keys of a run's config.json that info shows, type-checked, with what the config derives from them
    (``seeds``, ``num_iterations``, ``mask_appended``, the failure condition's one-line name)."""

    def __init__(self, path: Path):
        data = rundir.read_json_object(path)
        values = {**_DEFAULTS, **{k: v for k, v in data.items() if k in _DEFAULTS}}
        for key, types in _TYPES.items():
            value = values[key]
            bad_bool = isinstance(value, bool) and bool not in types
            if bad_bool or not isinstance(value, types):
                raise rundir.RunDirError(f"{path}: key {key!r} must be {_type_name(types)}, got "
                                         f"{json.dumps(value)[:60]}")
        for key in ("num_seeds", "num_steps"):
            if not 1 <= values[key] <= (MAX_SEEDS if key == "num_seeds" else 2**31):
                raise rundir.RunDirError(f"{path}: key {key!r} holds {values[key]:,}, outside what a run can have")
        self.path, self.values = path, values

    def __getattr__(self, name: str) -> Any:
        try:
            return self.__dict__["values"][name]
        except KeyError:
            raise AttributeError(name) from None

    @property
    def seeds(self) -> list[int]:
        return list(range(self.seed, self.seed + self.num_seeds))

    @property
    def num_iterations(self) -> int:
        return self.total_steps // self.num_steps

    def record_fields(self) -> dict[str, Any]:
        """``env_imports`` / ``env_kwargs`` where set (as :func:`sensorppo.envs.custom.record_fields`)."""
        return {k: self.values[k] for k in ("env_imports", "env_kwargs") if self.values[k]}

    @property
    def mask_appended(self) -> bool:
        from sensorppo.failure.settings import parse_condition, resolve_mask_visible

        return resolve_mask_visible(default=self.preset == "paper", append_mask=self.append_mask,
                                    mask_visible=None if self.mask_visible else False,
                                    condition=parse_condition(self.failure).mask_visible)

    def failure_name(self) -> str:
        """The training condition as ``TrainConfig.failure_settings`` names it (a condition file from the
        content the run recorded, never read from its path)."""
        from sensorppo.failure.condition_file import ConditionFile
        from sensorppo.failure.settings import OVERRIDE_NAMES, FailureSettings, describe_settings

        try:
            file = None if self.failure_file is None else ConditionFile.from_record(self.failure_file)
            settings = FailureSettings(preset=self.failure, start=self.failure_start, env=self.env, fault=self.fault,
                                       fault_scale=self.fault_scale, drift_kind=self.drift_kind,
                                       drift_reset=self.drift_reset, mask_visible=self.mask_appended, file=file,
                                       **{name: self.values[name] for name in OVERRIDE_NAMES})
        except ValueError as err:
            raise rundir.RunDirError(f"{self.path}: {err}") from None
        return describe_settings(settings)


def run_info(run_dir: str | Path) -> dict[str, Any]:
    """A run's summary as a JSON-ready dict (see the module docstring for the sources)."""
    run_dir = Path(run_dir)
    cfg_path = run_dir / rundir.CONFIG
    if not cfg_path.exists():
        raise FileNotFoundError(f"{run_dir} is not a run directory (no config.json; runs are written by "
                                f"sensorppo train or sensorppo grid)")
    cfg = RunRecord(cfg_path)  # no torch: the keys shown, each type-checked
    status = rundir.read_status(run_dir)  # torn or wrong-typed: one line naming the file and the key
    steps_done = status.get("global_step")
    if steps_done is None:  # a run killed before its first status write: the metrics tell
        metrics = _read_csv(run_dir / rundir.METRICS, ("global_step",))
        steps_done = _int(metrics[-1]["global_step"], run_dir / rundir.METRICS, "global_step") if metrics else 0
    info: dict[str, Any] = {
        "run_dir": str(run_dir), "env": cfg.env, **cfg.record_fields(), "action_space": cfg.action_space,
        "encoder": cfg.encoder,
        "preset": cfg.preset,
        "failure": cfg.failure_name(), "mask_appended": cfg.mask_appended,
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

"""Throughput benchmark: environment steps per second of sensorppo, its peers and the env ceiling.

One invocation measures every configuration (Stable-Baselines3 PPO and sb3-contrib RecurrentPPO, each
sensorppo encoder at each seed count, the env pipeline alone and raw gymnasium) on Hopper-v4 with the
paper's PPO settings, each in a fresh subprocess (``--one CONFIG_JSON``), interleaved over repeats, and
writes medians, ratios and targets to ``OUT/throughput.json`` and ``OUT/throughput.md``. With
``--before PATH`` it instead compares the sensorppo rows of this checkout and another one
(``benchmarks/before_after.py``). See benchmarks/README.md for what each row and ratio means.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import platform
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
import traceback
import warnings
from collections.abc import Iterator
from importlib import metadata
from pathlib import Path
from typing import Any

ENV_ID = "Hopper-v4"
ENCODERS = ("mlp", "mlp-cleanrl", "gru", "lstm", "lru", "transformer", "gtrxl", "units", "mamba", "linoss")
PEERS = ("sb3-ppo", "sb3-recurrentppo")
MINIBATCHES = 32
RESULT_TAG = "THROUGHPUT-RESULT "
DISTRIBUTIONS = ("torch", "gymnasium", "mujoco", "numpy", "stable-baselines3", "sb3-contrib", "sensorppo",
                 "pyinstrument")
# (label, numerator, denominator, target or None for information only); {K} is the largest seed count.
RATIOS = (
    ("MLP K={K} / SB3 PPO", "sensorppo/mlp/K{K}", "sb3-ppo", 10.0),
    ("MLP K={K} / env pipeline K={K}", "sensorppo/mlp/K{K}", "env-pipeline/K{K}", 0.5),
    ("env pipeline K={K} / SB3 PPO (bound on the MLP ratio)", "env-pipeline/K{K}", "sb3-ppo", None),
    ("MLP (cleanrl preset) K={K} / SB3 PPO", "sensorppo/mlp-cleanrl/K{K}", "sb3-ppo", None),
    ("GRU K={K} / RecurrentPPO", "sensorppo/gru/K{K}", "sb3-recurrentppo", 10.0),
    ("LSTM K={K} / RecurrentPPO", "sensorppo/lstm/K{K}", "sb3-recurrentppo", 10.0),
    ("env pipeline K={K} / RecurrentPPO (bound on the GRU, LSTM ratios)", "env-pipeline/K{K}",
     "sb3-recurrentppo", None),
    ("Transformer K={K} / SB3 PPO", "sensorppo/transformer/K{K}", "sb3-ppo", 1.0),
    ("GTrXL K={K} / SB3 PPO", "sensorppo/gtrxl/K{K}", "sb3-ppo", 1.0),
    ("UniTS K={K} / SB3 PPO", "sensorppo/units/K{K}", "sb3-ppo", 1.0),
    ("LRU K={K} / RecurrentPPO", "sensorppo/lru/K{K}", "sb3-recurrentppo", None),
    ("Mamba K={K} / RecurrentPPO", "sensorppo/mamba/K{K}", "sb3-recurrentppo", None),
    ("LinOSS K={K} / RecurrentPPO", "sensorppo/linoss/K{K}", "sb3-recurrentppo", None),
)


# ======================================================================================================
# Measurement of one configuration (runs in the child process)
# ======================================================================================================

@contextlib.contextmanager
def timed_section(out: dict[str, Any], profile: bool, show_all: bool = False) -> Iterator[None]:
    """Record wall and CPU seconds of the block in ``out``; with ``profile``, also a pyinstrument profile
    (``show_all`` keeps library frames, without which a profile of SB3 is one collapsed line)."""
    profiler = None
    if profile:
        from pyinstrument import Profiler

        profiler = Profiler()
        profiler.start()
    wall0, cpu0 = time.perf_counter(), time.process_time()
    try:
        yield
    finally:
        out["wall_s"] = time.perf_counter() - wall0
        out["cpu_s"] = time.process_time() - cpu0
        if profiler is not None:
            profiler.stop()
            out["profile_text"] = profiler.output_text(unicode=False, color=False, show_all=show_all)


def measure_sensorppo(c: dict[str, Any]) -> dict[str, Any]:
    """K seeds of one encoder through ``Trainer.rollout`` and ``ppo_update``, rollout and update timed apart."""
    import torch

    from sensorppo.checkpoint import build_agent
    from sensorppo.config import TrainConfig
    from sensorppo.ppo.update import ppo_update
    from sensorppo.train import Trainer, check_config

    torch.set_num_threads(1)
    encoder, preset = ("mlp", "cleanrl") if c["encoder"] == "mlp-cleanrl" else (c["encoder"], "paper")
    tmp = Path(tempfile.mkdtemp(prefix="sensorppo-bench-"))
    iterations = c["iterations"] + int(c["warmup"])
    cfg = TrainConfig(env=ENV_ID, encoder=encoder, preset=preset, failure="paper", num_seeds=c["seeds"],
                      num_steps=c["num_steps"], update_epochs=c["epochs"], num_minibatches=c["minibatches"],
                      total_steps=c["num_steps"] * iterations, run_dir=str(tmp), tensorboard=False,
                      progress=False, **_optional_fields(TrainConfig, c))
    out: dict[str, Any] = {}
    # Shrunk rollouts (--quick) can hold fewer segments than minibatches; use the largest count that fits.
    if not build_agent(dataclasses.replace(cfg, num_seeds=1), 4, 1).stateless:
        fitted = math.gcd(cfg.num_minibatches, cfg.num_steps // cfg.seq_len)
        if fitted != cfg.num_minibatches:
            out["note"] = f"num_minibatches {cfg.num_minibatches} -> {fitted} (segments of a rollout)"
            cfg = dataclasses.replace(cfg, num_minibatches=fitted)
    params, _ = check_config(cfg)
    trainer = Trainer(cfg, tmp, params)
    if c.get("env_path", "batched") != "batched":  # per-env instead of the default: the same bits
        _env_rows().use_env_path(trainer.pipeline, c["env_path"])
    k = trainer.k
    out["params_per_seed"] = sum(p.numel() for p in trainer.agent.parameters()) // k
    out["num_minibatches"] = cfg.num_minibatches

    def iteration(i: int) -> tuple[float, float]:
        t0 = time.perf_counter()
        trainer.rollout()  # includes GAE, like SB3's collect_rollouts
        t1 = time.perf_counter()
        if hasattr(trainer, "update"):  # what training runs: the buffer moved to the update's device first
            trainer.iteration = i
            trainer.update()
        else:  # an older checkout (--before), CPU only
            ppo_update(trainer.agent, trainer.optimizer, trainer.buffer, cfg, trainer.mb_rngs, i)
        return t1 - t0, time.perf_counter() - t1

    if c["warmup"]:
        out["warmup_s"] = sum(iteration(1))
    rollout_s = update_s = 0.0
    with timed_section(out, c.get("profile", False)):
        for i in range(c["iterations"]):
            r, u = iteration(i + 1 + int(c["warmup"]))
            rollout_s, update_s = rollout_s + r, update_s + u
    trainer.pipeline.close()
    shutil.rmtree(tmp, ignore_errors=True)
    return out | {"steps": k * cfg.num_steps * c["iterations"], "rollout_s": rollout_s, "update_s": update_s}


OPTIONAL_DEFAULTS = {"device": "cpu", "precision": "fp32"}
"""Settings passed to ``TrainConfig`` only where it has them (``--before`` may measure an older checkout)."""


def _optional_fields(config_class: type, c: dict[str, Any]) -> dict[str, Any]:
    """The settings of ``OPTIONAL_DEFAULTS`` that ``config_class`` knows; a non-default one it lacks is an error."""
    known = {f.name for f in dataclasses.fields(config_class)}
    out = {}
    for key, default in OPTIONAL_DEFAULTS.items():
        value = c.get(key, default)
        if key in known:
            out[key] = value
        elif value != default:
            raise ValueError(f"this checkout's TrainConfig has no {key!r} field (asked for {value!r})")
    return out


def measure_sb3(c: dict[str, Any]) -> dict[str, Any]:
    """One seed of SB3 PPO (MlpPolicy) or RecurrentPPO (MlpLstmPolicy, 128 hidden) with VecNormalize."""
    import torch

    torch.set_num_threads(1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from stable_baselines3 import PPO
        from stable_baselines3.common.callbacks import BaseCallback
        from stable_baselines3.common.env_util import make_vec_env
        from stable_baselines3.common.vec_env import VecNormalize

        venv = VecNormalize(make_vec_env(ENV_ID, n_envs=1, seed=1), gamma=0.99, clip_obs=10.0,
                            clip_reward=10.0)

    class RolloutTimer(BaseCallback):
        """Sums the time between SB3's rollout-start and rollout-end hooks (rollout plus GAE)."""

        def __init__(self) -> None:
            super().__init__()
            self.total, self._start = 0.0, 0.0

        def _on_rollout_start(self) -> None:
            self._start = time.perf_counter()

        def _on_rollout_end(self) -> None:
            self.total += time.perf_counter() - self._start

        def _on_step(self) -> bool:
            return True

    n = c["num_steps"]
    kwargs = dict(n_steps=n, batch_size=n // c["minibatches"], n_epochs=c["epochs"], learning_rate=3e-4,
                  gamma=0.99, gae_lambda=0.95, clip_range=0.2, ent_coef=0.0, vf_coef=0.5, max_grad_norm=0.5,
                  seed=1, device="cpu", verbose=0)
    if c["kind"] == "sb3-recurrentppo":
        from sb3_contrib import RecurrentPPO

        model = RecurrentPPO("MlpLstmPolicy", venv, policy_kwargs={"lstm_hidden_size": 128}, **kwargs)
    else:
        model = PPO("MlpPolicy", venv, **kwargs)
    out: dict[str, Any] = {"params_per_seed": sum(p.numel() for p in model.policy.parameters()),
                           "num_minibatches": c["minibatches"]}
    if c["warmup"]:
        t0 = time.perf_counter()
        model.learn(total_timesteps=n)
        out["warmup_s"] = time.perf_counter() - t0
    timer = RolloutTimer()
    with timed_section(out, c.get("profile", False), show_all=True):
        model.learn(total_timesteps=c["iterations"] * n, callback=timer, reset_num_timesteps=False)
    venv.close()
    return out | {"steps": c["iterations"] * n, "rollout_s": timer.total, "update_s": out["wall_s"] - timer.total}


MEASURES = {"sensorppo": measure_sensorppo, "sb3-ppo": measure_sb3, "sb3-recurrentppo": measure_sb3,
            "env-pipeline": lambda c: _env_rows().measure_env_pipeline(c, timed_section, ENV_ID),
            "env-loop": lambda c: _env_rows().measure_env_loop(c, timed_section)}


def run_one(config_json: str) -> None:
    """Child entry point: measure one configuration and print its result as one tagged JSON line."""
    c = json.loads(config_json)
    try:
        measure = _before_after().measure_minibatch if c["kind"] == "minibatch" else MEASURES[c["kind"]]
        out = measure(c) | {"ok": True}
        if c["kind"] in ("sensorppo", "minibatch"):
            import sensorppo

            out["sensorppo_path"] = str(Path(sensorppo.__file__).resolve().parents[1])
    except Exception as err:  # one broken configuration must not stop the benchmark
        out = {"ok": False, "error": f"{type(err).__name__}: {err}", "traceback": traceback.format_exc()}
    out["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux
    print(RESULT_TAG + json.dumps(out), flush=True)


# ======================================================================================================
# Orchestration (parent process)
# ======================================================================================================

def _env_rows() -> Any:
    """The env-only rows' module beside this file (whether this file runs as a script or as a module)."""
    if __package__:
        from benchmarks import env_rows
    else:  # a script, or loaded from its path (the tests): its folder holds the module
        here = str(Path(__file__).resolve().parent)
        if here not in sys.path:
            sys.path.insert(0, here)
        import env_rows
    return env_rows


def _before_after() -> Any:
    """The before/after module beside this file (whether this file runs as a script or as a module)."""
    if __package__:
        from benchmarks import before_after
    else:
        import before_after
    return before_after


def spawn(c: dict[str, Any], timeout: float, pythonpath: Path | None = None) -> dict[str, Any]:
    """Measure ``c`` in a fresh interpreter; failures come back as ``{"ok": False, "error": ...}``.

    ``pythonpath``: a checkout to import ``sensorppo`` from (put first on ``PYTHONPATH``) instead of the
    installed one.
    """
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    if pythonpath is not None:
        env["PYTHONPATH"] = os.pathsep.join([str(pythonpath), *filter(None, [os.environ.get("PYTHONPATH")])])
    load = os.getloadavg()[0]
    try:
        proc = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--one", json.dumps(c)],
                              capture_output=True, text=True, timeout=timeout, env=env)
    except subprocess.TimeoutExpired:
        return {"ok": False, "error": f"timed out after {timeout:.0f} s", "loadavg_1m": load}
    tagged = [ln for ln in proc.stdout.splitlines() if ln.startswith(RESULT_TAG)]
    if tagged:
        res = json.loads(tagged[-1][len(RESULT_TAG):])
    else:
        res = {"ok": False, "error": f"exit status {proc.returncode} and no result; stderr: "
                                     f"{proc.stderr.strip()[-600:]}"}
    res["loadavg_1m"] = load
    if res.get("ok") and "rollout_s" in res:
        busy = res["rollout_s"] + res["update_s"]
        res["sps"] = res["steps"] / busy
        res["sps_per_seed"] = res["sps"] / c["seeds"]
        res["cpu_per_wall"] = res["cpu_s"] / res["wall_s"] if res["wall_s"] > 0 else float("nan")
        # Steps per CPU second: less sensitive than wall time to other processes sharing the cores.
        res["sps_cpu"] = res["steps"] / res["cpu_s"] if res["cpu_s"] > 0 else float("nan")
    return res


def plan(args: argparse.Namespace, settings: dict[str, Any]) -> list[dict[str, Any]]:
    """Every configuration of this invocation, in the order each repeat runs them."""
    configs: list[dict[str, Any]] = []
    if args.ceiling:
        configs += _env_rows().plan(args.env_ids, args.seeds, ENV_ID)
    if args.peers:
        configs += [{"name": p, "kind": p, "seeds": 1} for p in PEERS]
    # Precisions of one (encoder, K) run next to each other, so their ratio sees the same machine state.
    configs += [{"name": f"sensorppo/{e}/K{k}" + ("" if p == "fp32" else f"/{p}") + _path_suffix(path),
                 "kind": "sensorppo", "encoder": e, "seeds": k, "precision": p}
                | ({} if path is None else {"env_path": path})
                for e in args.encoders for k in args.seeds for p in args.precision for path in args.env_paths]
    return [settings | c for c in configs]


def _path_suffix(path: str | None) -> str:
    """Row-name suffix of a sensorppo row's env stepping path (none for the default, batched)."""
    return "" if path in (None, "batched") else f"/{path}-env"


def summarize(configs: list[dict[str, Any]], runs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Medians over the successful repeats of each configuration, plus its errors."""
    rows = []
    for c in configs:
        mine = [r for r in runs if r["name"] == c["name"]]
        ok = [r for r in mine if r.get("ok")]
        row: dict[str, Any] = {"name": c["name"], "seeds": c["seeds"], "runs": len(mine), "ok": len(ok),
                               "errors": sorted({r["error"] for r in mine if not r.get("ok")})}
        if ok:
            for key in ("sps", "sps_cpu", "sps_per_seed", "rollout_s", "update_s", "cpu_per_wall",
                        "peak_rss_mib", "warmup_s"):
                vals = [r[key] for r in ok if key in r]
                row[key] = statistics.median(vals) if vals else None
            row["params_per_seed"] = ok[0]["params_per_seed"]
            row["rollout_share"] = row["rollout_s"] / (row["rollout_s"] + row["update_s"])
            row["seconds_per_1M_steps_per_seed"] = 1e6 / row["sps_per_seed"]
            row["notes"] = sorted({r["note"] for r in ok if "note" in r})
        rows.append(row)
    return rows


def ratios(summary: list[dict[str, Any]], k: int, env_ids: tuple[str, ...] = (ENV_ID,)) -> list[dict[str, Any]]:
    """The headline ratios of aggregate steps/s, each marked met / missed against its target."""
    sps = {r["name"]: r.get("sps") for r in summary}
    cpu = {r["name"]: r.get("sps_cpu") for r in summary}
    out = []
    paths = [(f"{e} K={{K}}: batched env / per-env env", f"sensorppo/{e}/K{{K}}",
              f"sensorppo/{e}/K{{K}}/per-env-env", None) for e in ENCODERS]
    for label, num, den, target in (*RATIOS, *_env_rows().ratios(list(env_ids), k, ENV_ID), *paths):
        num, den = num.format(K=k), den.format(K=k)
        if num not in sps or den not in sps:
            continue  # a side that this invocation did not ask for
        missing = [n for n in (num, den) if not sps.get(n)]
        value = None if missing else sps[num] / sps[den]
        value_cpu = None if missing else cpu[num] / cpu[den]
        if missing:
            status = "not measured: " + ", ".join(missing)
        elif target is None:
            status = "information"
        else:
            status = "met" if value >= target else "missed"
        out.append({"ratio": label.format(K=k), "numerator": num, "denominator": den, "value": value,
                    "value_cpu_time": value_cpu, "target": target, "status": status})
    for name in sps:  # every lower-precision row against its fp32 twin (measured interleaved)
        base, _, precision = name.rpartition("/")
        if name.startswith("sensorppo/") and precision in ("bf16",) and base in sps:
            missing = [n for n in (name, base) if not sps.get(n)]
            out.append({"ratio": f"{base.removeprefix('sensorppo/')}: {precision} / fp32", "numerator": name,
                        "denominator": base, "value": None if missing else sps[name] / sps[base],
                        "value_cpu_time": None if missing else cpu[name] / cpu[base], "target": None,
                        "status": "not measured: " + ", ".join(missing) if missing else "information"})
    return out


def machine_info() -> dict[str, Any]:
    model, flags = "unknown", set()
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name") and model == "unknown":
                model = line.split(":", 1)[1].strip()
            elif line.startswith("flags") and not flags:
                flags = set(line.split(":", 1)[1].split())
    # bf16 matmuls are fast only with one of these (AMX tiles or AVX512-BF16 dot products).
    bf16_hw = [f for f in ("amx_bf16", "avx512_bf16") if f in flags]
    return {"platform": platform.platform(), "cpu_count": os.cpu_count(),
            "cpus_usable": len(os.sched_getaffinity(0)), "cpu_model": model, "loadavg": os.getloadavg(),
            "bf16_hardware": " ".join(bf16_hw) if bf16_hw else "none (no amx_bf16, no avx512_bf16)"}


def versions() -> dict[str, str]:
    found = {"python": platform.python_version()}
    for dist in DISTRIBUTIONS:
        try:
            found[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            found[dist] = "not installed"
    return found


# ======================================================================================================
# Report
# ======================================================================================================

def _num(x: float | None, fmt: str = "{:,.0f}") -> str:
    return "—" if x is None else fmt.format(x)


def _duration(seconds: float | None) -> str:
    if seconds is None:
        return "—"
    return f"{seconds / 60:.1f} min" if seconds < 5400 else f"{seconds / 3600:.1f} h"


def markdown(result: dict[str, Any]) -> str:
    s, m = result["settings"], result["machine"]
    lines = [f"# sensorppo throughput on {ENV_ID}", ""]
    if s["quick"]:
        lines += ["**Quick run**: settings shrunk for a smoke test; rates and ratios are indicative only.", ""]
    lines += [
        f"num_steps {s['num_steps']} per seed per iteration, {s['minibatches']} minibatches, {s['epochs']} "
        f"epoch(s), {s['iterations']} timed iteration(s) after {'one warm-up' if s['warmup'] else 'no warm-up'};"
        f" env-only rows: {s['env_steps']} steps per env. Median of {s['repeats']} interleaved repeat(s), "
        f"each configuration in a fresh process with 1 torch thread.", "",
        f"Machine: {m['cpu_model']}, {m['cpu_count']} CPUs ({m['cpus_usable']} usable), {m['platform']}; "
        f"bf16 hardware: {m.get('bf16_hardware', 'not recorded')}; "
        f"1-min load average at start {m['loadavg'][0]:.1f}.", "",
        "Versions: " + ", ".join(f"{k} {v}" for k, v in result["versions"].items()), "",
        "| configuration | K | steps/s (all seeds) | steps/s per seed | time per 1M steps per seed "
        "| rollout s | update s | rollout share | CPU/wall | steps per CPU-s | peak RSS MiB | params per seed "
        "| ok/runs |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in result["summary"]:
        if not r["ok"]:
            lines.append(f"| {r['name']} | {r['seeds']} | error | | | | | | | | | | 0/{r['runs']} |")
            continue
        lines.append(
            f"| {r['name']} | {r['seeds']} | {_num(r['sps'])} | {_num(r['sps_per_seed'])} "
            f"| {_duration(r['seconds_per_1M_steps_per_seed'])} | {_num(r['rollout_s'], '{:.2f}')} "
            f"| {_num(r['update_s'], '{:.2f}')} | {_num(r['rollout_share'], '{:.0%}')} "
            f"| {_num(r['cpu_per_wall'], '{:.2f}')} | {_num(r['sps_cpu'])} | {_num(r['peak_rss_mib'])} "
            f"| {r['params_per_seed']:,} "
            f"| {r['ok']}/{r['runs']} |")
    lines += ["", "| ratio (aggregate steps/s) | value | on CPU time | target | status |",
              "|---|---:|---:|---:|---|"]
    for q in result["ratios"]:
        target = "—" if q["target"] is None else f"≥ {q['target']:g}"
        lines.append(f"| {q['ratio']} | {_num(q['value'], '{:.2f}')} | {_num(q['value_cpu_time'], '{:.2f}')} "
                     f"| {target} | {q['status']} |")
    notes = [(r["name"], n) for r in result["summary"] for n in r.get("notes", [])]
    errors = [(r["name"], e) for r in result["summary"] for e in r["errors"]]
    if notes:
        lines += ["", "Notes:", *[f"- {name}: {n}" for name, n in notes]]
    if errors:
        lines += ["", "Errors:", *[f"- {name}: {e}" for name, e in errors]]
    return "\n".join(lines) + "\n"


# ======================================================================================================
# CLI
# ======================================================================================================

def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="smoke run: num_steps 256, 1 epoch")
    p.add_argument("--num-steps", type=int, default=None,
                   help="rollout length per seed (default 2048); minibatches stay 64 steps, epochs stay 10")
    p.add_argument("--epochs", type=int, default=None, help="update epochs (default 10; 1 with --quick)")
    p.add_argument("--encoders", nargs="+", default=list(ENCODERS), metavar="NAME",
                   help=f"sensorppo encoders to measure (default: all of {' '.join(ENCODERS)})")
    p.add_argument("--seeds", nargs="+", type=int, default=[1, 8], metavar="K", help="seed counts per process")
    p.add_argument("--repeats", type=int, default=2, help="interleaved passes over every configuration")
    p.add_argument("--iterations", type=int, default=1, help="timed PPO iterations per configuration")
    p.add_argument("--env-steps", type=int, default=None,
                   help="steps per env for the env-only rows (default 20480; 2048 with --quick)")
    p.add_argument("--no-warmup", dest="warmup", action="store_false",
                   help="skip the untimed warm-up iteration")
    p.add_argument("--peers", action=argparse.BooleanOptionalAction, default=True,
                   help="measure SB3 PPO and RecurrentPPO")
    p.add_argument("--ceiling", action=argparse.BooleanOptionalAction, default=True,
                   help="measure the env pipeline alone and raw gymnasium")
    p.add_argument("--env-ids", nargs="+", default=[ENV_ID], metavar="ID",
                   help=f"envs of the env-only rows (each stepping path at each K; default {ENV_ID})")
    p.add_argument("--env-paths", nargs="+", default=[None], choices=list(_env_rows().SENSORPPO_ENV_PATHS),
                   help="env stepping paths of the sensorppo rows (default: batched only; per-env adds rows "
                        "with a FastStepper per env, named .../per-env-env)")
    p.add_argument("--device", default="cpu", help="where the update runs: cpu, cuda, cuda:N, auto (sensorppo rows)")
    p.add_argument("--precision", nargs="+", default=["fp32"], choices=["fp32", "bf16"],
                   help="encoder arithmetic of the sensorppo rows; several: each (encoder, K) in each, "
                        "interleaved, with a ratio row per lower precision against fp32")
    p.add_argument("--timeout", type=float, default=7200.0, help="seconds allowed per configuration run")
    p.add_argument("--out", type=Path, default=Path("bench-out"), help="output directory")
    p.add_argument("--profile", metavar="NAME",
                   help="profile one iteration of encoder NAME (or sb3-ppo, sb3-recurrentppo) per --seeds K")
    p.add_argument("--before", metavar="PATH",
                   help="another checkout of sensorppo: measure the sensorppo rows in both, interleaved, and "
                        "report before/after ratios (OUT/before-after.md) instead of the benchmark")
    p.add_argument("--minibatch-reps", type=int, default=0, metavar="N",
                   help="with --before: also time one training minibatch per configuration, N timed repeats")
    p.add_argument("--one", metavar="CONFIG_JSON", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.one is not None:
        return args
    for name in ("repeats", "iterations", "env_steps", "epochs"):
        value = getattr(args, name)
        if value is not None and value < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1, got {value}")
    if any(k < 1 for k in args.seeds):
        p.error(f"--seeds must all be >= 1, got {args.seeds}")
    from sensorppo.encoders import known_encoders

    allowed = [*known_encoders(), "mlp-cleanrl"]
    bad = [e for e in args.encoders if e not in allowed]
    if bad:
        p.error(f"unknown encoder(s) {bad}; allowed: {', '.join(allowed)}")
    if args.minibatch_reps < 0:
        p.error(f"--minibatch-reps must be >= 0, got {args.minibatch_reps}")
    if args.minibatch_reps and args.before is None:
        p.error("--minibatch-reps needs --before")
    if args.before is not None and args.profile is not None:
        p.error("--before and --profile do not go together")
    if args.profile is not None and args.profile not in [*allowed, *PEERS]:
        p.error(f"--profile {args.profile!r} is not one of: {', '.join([*allowed, *PEERS])}")
    return args


def settings_of(args: argparse.Namespace) -> dict[str, Any]:
    num_steps = args.num_steps or (256 if args.quick else 2048)
    # A shorter rollout keeps the paper's 64-step minibatches and 10 epochs, so every sample gets the same
    # update work and steps/s is unchanged up to per-iteration overhead (GAE, lr schedule).
    minibatches = MINIBATCHES if num_steps == 2048 else max(1, num_steps // 64)
    epochs = args.epochs or (1 if args.quick else 10)
    return {"num_steps": num_steps, "epochs": epochs,
            "minibatches": minibatches, "iterations": args.iterations, "warmup": args.warmup,
            "env_steps": args.env_steps or (2048 if args.quick else 20480), "quick": args.quick,
            "device": args.device, "precision": args.precision[0]}


def profile(args: argparse.Namespace, settings: dict[str, Any]) -> None:
    """Write a pyinstrument text profile of one iteration of ``args.profile`` for each K in ``--seeds``."""
    args.out.mkdir(parents=True, exist_ok=True)
    for k in args.seeds if args.profile not in PEERS else [1]:
        c = settings | {"iterations": 1, "profile": True, "seeds": k, "name": args.profile}
        if args.env_paths != [None]:
            c["env_path"] = args.env_paths[0]
        c |= {"kind": args.profile} if args.profile in PEERS else {"kind": "sensorppo", "encoder": args.profile}
        res = spawn(c, args.timeout)
        if not res.get("ok"):
            print(f"{args.profile} K={k}: {res['error']}", file=sys.stderr)
            continue
        path = args.out / f"profile-{args.profile}-{k}.txt"
        path.write_text(res["profile_text"])
        print(f"{path}: rollout {res['rollout_s']:.2f} s, update {res['update_s']:.2f} s (under the profiler)")


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    if args.one is not None:
        run_one(args.one)
        return
    settings = settings_of(args)
    if args.profile is not None:
        profile(args, settings)
        return
    if args.before is not None:
        _before_after().run(args, settings, spawn, machine_info, ENV_ID)
        return
    configs = plan(args, settings)
    started = time.time()
    result: dict[str, Any] = {"settings": settings | {"repeats": args.repeats, "seeds": args.seeds},
                              "machine": machine_info(), "versions": versions(), "runs": []}
    failed: dict[str, int] = {}
    for repeat in range(args.repeats):
        for c in configs:
            if c["name"] in failed:  # construction errors repeat; do not pay for them again
                res = {"ok": False, "skipped": True, "error": f"skipped: failed in repeat {failed[c['name']] + 1}"}
            else:
                res = spawn(c, args.timeout)
                if not res.get("ok"):
                    failed[c["name"]] = repeat
            res |= {"name": c["name"], "repeat": repeat}
            result["runs"].append(res)
            rate = f"{res['sps']:,.0f} steps/s" if res.get("ok") else res["error"].splitlines()[0][:160]
            print(f"[{repeat + 1}/{args.repeats}] {c['name']}: {rate}", flush=True)
    result["summary"] = summarize(configs, result["runs"])
    result["ratios"] = ratios(result["summary"], max(args.seeds), tuple(args.env_ids))
    result["elapsed_s"] = time.time() - started
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "throughput.json").write_text(json.dumps(result, indent=2) + "\n")
    text = markdown(result)
    (args.out / "throughput.md").write_text(text)
    print("\n" + text)


if __name__ == "__main__":
    main()

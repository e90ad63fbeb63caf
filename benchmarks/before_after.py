"""Before/after mode of the throughput benchmark: this checkout against another one, in one interleaved run.

``python benchmarks/throughput.py --before PATH`` measures every ``--encoders`` x ``--seeds`` configuration
in both checkouts: each measurement is a fresh interpreter running this script's measuring code with
``PYTHONPATH`` set to one checkout (so ``import sensorppo`` loads that checkout), the two checkouts
alternating, the one that goes first switching from pair to pair, for ``--repeats`` passes. The report gives
medians and median-based ratios (after over before for rates, before over after for seconds, so > 1 is
faster either way). With ``--minibatch-reps N`` it also times one training minibatch (see
:func:`measure_minibatch`) in each checkout. See benchmarks/README.md.
"""

from __future__ import annotations

import datetime
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
SIDES = ("before", "after")
MINIBATCH_SEGMENTS = 4  # segments of 16 steps per seed in a minibatch: the paper's 64-step minibatch


def make_minibatch(encoder: str, k: int, precision: str = "fp32") -> tuple[Any, int]:
    """One training minibatch of ``encoder`` with ``k`` seeds as a callable, and the parameters per seed.

    The update's work for one minibatch, on synthetic inputs of Hopper-v4's size (11 features + 11 mask
    bits, 3 actions): the burn-in pass without gradient for encoders that need one (8 steps, eval mode),
    the forward pass over 4 segments of 16 steps per seed in train mode, a quadratic loss on the action mean
    and value, backward, per-seed gradient clipping and an Adam step (``SeedAdam`` where the checkout has
    it). Runs in whichever checkout ``import sensorppo`` finds; ``precision`` other than fp32 needs a checkout
    whose ``Agent`` takes it.
    """
    import torch

    from sensorppo.agent import Agent
    from sensorppo.nn.ensemble import per_seed_grad_clip_

    seq, burn_in = 16, 8
    torch.manual_seed(0)
    extra = {} if precision == "fp32" else {"precision": precision}
    agent = Agent(list(range(1, k + 1)), 22, 3, encoder=encoder, **extra).train()
    params = [p for p in agent.parameters() if p.requires_grad]
    try:
        from sensorppo.ppo.optim import SeedAdam

        optimizer: Any = SeedAdam(params, k, lr=3e-4, eps=1e-5)
    except ImportError:  # checkouts from before the per-seed Adam
        optimizer = torch.optim.Adam(params, lr=3e-4, eps=1e-5)
    g = torch.Generator().manual_seed(1)
    x = torch.randn(burn_in + seq, k, MINIBATCH_SEGMENTS, 22, generator=g)
    starts = torch.rand(burn_in + seq, k, MINIBATCH_SEGMENTS, generator=g) < 0.05
    state = {key: torch.ones_like(v) if "valid" in key else torch.randn(v.shape, generator=g)
             for key, v in agent.initial_state(MINIBATCH_SEGMENTS).items()}

    def minibatch() -> None:
        start = state
        if agent.needs_burn_in:
            agent.eval()
            with torch.no_grad():
                _, _, start = agent(x[:burn_in], state, starts[:burn_in])
            agent.train()
        mean, value, _ = agent(x[burn_in:], start, starts[burn_in:])
        loss = mean.square().sum(-1).mean((0, 2)) + value.square().mean((0, 2))
        optimizer.zero_grad(set_to_none=True)
        loss.sum().backward()
        per_seed_grad_clip_(params, 0.5, k)
        optimizer.step()

    return minibatch, sum(p.numel() for p in params) // k


def time_calls(fn: Any, reps: int) -> tuple[float, float]:
    """Median wall and CPU seconds of ``reps`` calls of ``fn`` after one untimed call."""
    fn()
    walls, cpus = [], []
    for _ in range(reps):
        w0, c0 = time.perf_counter(), time.process_time()
        fn()
        walls.append(time.perf_counter() - w0)
        cpus.append(time.process_time() - c0)
    return statistics.median(walls), statistics.median(cpus)


def measure_minibatch(c: dict[str, Any]) -> dict[str, Any]:
    """Seconds of one training minibatch of encoder ``c["encoder"]`` with ``c["seeds"]`` seeds (child side):
    median wall and CPU seconds of ``c["minibatch_reps"]`` timed minibatches (:func:`make_minibatch`)."""
    import torch

    torch.set_num_threads(1)
    minibatch, params_per_seed = make_minibatch(c["encoder"], c["seeds"])
    wall, cpu = time_calls(minibatch, c["minibatch_reps"])
    return {"minibatch_s": wall, "minibatch_cpu_s": cpu, "params_per_seed": params_per_seed}


def plan(args: Any, settings: dict[str, Any]) -> list[dict[str, Any]]:
    """The configurations of a before/after run, in the order each repeat measures them."""
    configs: list[dict[str, Any]] = []
    for e in args.encoders:
        for k in args.seeds:
            configs.append({"name": f"sensorppo/{e}/K{k}", "kind": "sensorppo", "encoder": e, "seeds": k}
                           | settings)
            if args.minibatch_reps > 0 and e != "mlp-cleanrl":
                configs.append({"name": f"minibatch/{e}/K{k}", "kind": "minibatch", "encoder": e, "seeds": k,
                                "minibatch_reps": args.minibatch_reps})
    return configs


def _checkout_label(path: Path) -> str:
    """``git describe``-style label of a checkout, with ``+changes`` when its work tree differs from HEAD."""
    def git(*cmd: str) -> str:
        out = subprocess.run(["git", "-C", str(path), *cmd], capture_output=True, text=True)
        return out.stdout.strip() if out.returncode == 0 else ""

    head = git("rev-parse", "--short", "HEAD") or "not a git checkout"
    dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
    return f"{path} @ {head}{' + uncommitted changes' if dirty else ''}"


def summarize(configs: list[dict[str, Any]], runs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per configuration and side: medians over the successful repeats; ratios of the medians."""
    keys = ("sps", "rollout_s", "update_s", "cpu_per_wall", "minibatch_s", "minibatch_cpu_s")
    rows = []
    for c in configs:
        row: dict[str, Any] = {"name": c["name"], "kind": c["kind"], "encoder": c["encoder"], "seeds": c["seeds"]}
        for side in SIDES:
            ok = [r for r in runs if r["name"] == c["name"] and r["side"] == side and r.get("ok")]
            errors = sorted({r["error"] for r in runs if r["name"] == c["name"] and r["side"] == side
                             and not r.get("ok")})
            med = {key: statistics.median([r[key] for r in ok]) for key in keys if ok and key in ok[0]}
            row[side] = med | {"ok": len(ok), "errors": errors}
        b, a = row["before"], row["after"]
        row["speedup"] = {"sps": _ratio(b, a, "sps", True), "rollout_s": _ratio(b, a, "rollout_s", False),
                          "update_s": _ratio(b, a, "update_s", False),
                          "minibatch_s": _ratio(b, a, "minibatch_s", False),
                          "minibatch_cpu_s": _ratio(b, a, "minibatch_cpu_s", False)}
        rows.append(row)
    return rows


def _ratio(before: dict[str, Any], after: dict[str, Any], key: str, higher_is_better: bool) -> float | None:
    """after / before for a rate, before / after for seconds (> 1: the after side is faster)."""
    if not before.get(key) or not after.get(key):
        return None
    return after[key] / before[key] if higher_is_better else before[key] / after[key]


def _f(x: float | None, fmt: str) -> str:
    return "—" if x is None else fmt.format(x)


def markdown(result: dict[str, Any]) -> str:
    s, m = result["settings"], result["machine"]
    lines = [
        f"# sensorppo before/after on {result['env']}", "",
        f"Command: `{result['command']}`", "",
        f"Date: {result['date']}. Machine: {m['cpu_model']}, {m['cpu_count']} CPUs ({m['cpus_usable']} usable), "
        f"1-min load average at start {m['loadavg'][0]:.1f}; every measurement in a fresh process with 1 torch "
        "thread.", "",
        f"- before: {result['before']}",
        f"- after: {result['after']}", "",
        f"Training rows: num_steps {s['num_steps']} per seed, {s['minibatches']} minibatches, {s['epochs']} "
        f"epoch(s), {s['iterations']} timed iteration(s) after {'one warm-up' if s['warmup'] else 'no warm-up'}. "
        f"Medians of {result['repeats']} interleaved repeat(s); speed-up = after / before for steps/s, "
        "before / after for seconds (> 1: faster).", "",
        "| encoder | K | steps/s before | steps/s after | speed-up | rollout s before | after | speed-up "
        "| update s before | after | speed-up |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in result["summary"]:
        if r["kind"] != "sensorppo":
            continue
        b, a, q = r["before"], r["after"], r["speedup"]
        lines.append(
            f"| {r['encoder']} | {r['seeds']} | {_f(b.get('sps'), '{:,.0f}')} | {_f(a.get('sps'), '{:,.0f}')} "
            f"| {_f(q['sps'], '{:.2f}')} | {_f(b.get('rollout_s'), '{:.2f}')} | {_f(a.get('rollout_s'), '{:.2f}')} "
            f"| {_f(q['rollout_s'], '{:.2f}')} | {_f(b.get('update_s'), '{:.2f}')} "
            f"| {_f(a.get('update_s'), '{:.2f}')} | {_f(q['update_s'], '{:.2f}')} |")
    mb = [r for r in result["summary"] if r["kind"] == "minibatch"]
    if mb:
        lines += ["", "One training minibatch (4 segments x 16 steps per seed, burn-in where the encoder has one, "
                  "backward, clipping, Adam), median seconds:", "",
                  "| encoder | K | wall s before | wall s after | speed-up | CPU s before | CPU s after | speed-up |",
                  "|---|---:|---:|---:|---:|---:|---:|---:|"]
        for r in mb:
            b, a, q = r["before"], r["after"], r["speedup"]
            lines.append(
                f"| {r['encoder']} | {r['seeds']} | {_f(b.get('minibatch_s'), '{:.4f}')} "
                f"| {_f(a.get('minibatch_s'), '{:.4f}')} | {_f(q['minibatch_s'], '{:.2f}')} "
                f"| {_f(b.get('minibatch_cpu_s'), '{:.4f}')} | {_f(a.get('minibatch_cpu_s'), '{:.4f}')} "
                f"| {_f(q['minibatch_cpu_s'], '{:.2f}')} |")
    errors = [(r["name"], side, e) for r in result["summary"] for side in SIDES for e in r[side]["errors"]]
    if errors:
        lines += ["", "Errors:", *[f"- {name} ({side}): {e}" for name, side, e in errors]]
    return "\n".join(lines) + "\n"


def run(args: Any, settings: dict[str, Any], spawn: Any, machine_info: Any, env_id: str) -> None:
    """Measure both checkouts interleaved and write ``OUT/before-after.{json,md}``."""
    before = Path(args.before).resolve()
    if not (before / "sensorppo" / "__init__.py").is_file():
        raise SystemExit(f"--before {before}: no sensorppo package there (expected {before}/sensorppo/__init__.py)")
    paths = {"before": before, "after": REPO}
    configs = plan(args, settings)
    result: dict[str, Any] = {
        "env": env_id, "command": " ".join([Path(sys.argv[0]).name if sys.argv else "throughput.py",
                                            *sys.argv[1:]]),
        "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
        "machine": machine_info(), "settings": settings, "repeats": args.repeats,
        "before": _checkout_label(before), "after": _checkout_label(REPO), "runs": [],
    }
    started = time.time()
    pair = 0
    for repeat in range(args.repeats):
        for c in configs:
            order = SIDES if pair % 2 == 0 else SIDES[::-1]
            pair += 1
            for side in order:
                res = spawn(c, args.timeout, pythonpath=paths[side]) | {"name": c["name"], "side": side,
                                                                       "repeat": repeat}
                if res.get("ok") and res.get("sensorppo_path") and not str(res["sensorppo_path"]).startswith(
                        str(paths[side])):
                    res |= {"ok": False, "error": f"imported sensorppo from {res['sensorppo_path']}"}
                result["runs"].append(res)
                if not res.get("ok"):
                    shown = res["error"].splitlines()[0][:160]
                elif c["kind"] == "minibatch":
                    shown = f"{res['minibatch_s']:.4f} s per minibatch"
                else:
                    shown = f"{res['sps']:,.0f} steps/s"
                print(f"[{repeat + 1}/{args.repeats}] {c['name']} {side}: {shown}", flush=True)
    result["summary"] = summarize(configs, result["runs"])
    result["elapsed_s"] = time.time() - started
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "before-after.json").write_text(json.dumps(result, indent=2) + "\n")
    text = markdown(result)
    (args.out / "before-after.md").write_text(text)
    print("\n" + text)

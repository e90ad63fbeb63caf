"""The ``export`` and ``info`` subcommands of ``sensorppo`` (wired into :mod:`sensorppo.cli`)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import tyro


@dataclass(frozen=True)
class ExportArgs:
    """Export one seed of a trained run as a standalone ONNX or TorchScript model of one policy step.

    Inputs: obs [n, d] raw float32 observations, mask [n, d] (1 = working), episode_start [n] bool,
    state_in.KEY; outputs: action [n, a] (the policy mean; for a Discrete(a) action space action [n] int64,
    the argmax, then logits [n, a]), value [n] with --value, state_out.KEY.
    """

    run_dir: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="RUN_DIR")]
    """The run directory to export from."""
    format: Literal["onnx", "torchscript"]
    """onnx (needs onnx and onnxruntime: pip install -e '.[export]' from a checkout) or torchscript."""
    out: str
    """The file to write, e.g. policy.onnx or policy.pt."""
    seed: int | None = None
    """Training seed of the run to export (default: its first)."""
    value: bool = False
    """Also output the critic's value (normalized-reward units)."""
    which: Literal["final", "last"] = "final"
    """final (model.pt) or last (the latest checkpoint, for unfinished runs)."""
    at: int | None = None
    """Export the model the run kept at this step (train --keep-models-at) instead of model.pt."""
    env_imports: Annotated[tuple[str, ...], tyro.conf.arg(name="env_import", metavar="MODULE"),
                           tyro.conf.UseAppendAction] = ()
    """Module the run's env needs imported (one that registers it): a run directory never makes sensorppo
    import a module by itself, so name each one you trust (give the flag once per module)."""
    verify: bool = True
    """Run the exported model against the policy on 200 random steps and print the largest difference."""
    force: bool = False
    """Replace an existing --out file (a file of a run directory, such as RUN/model.pt, never)."""
    trust_checkpoint: bool = False
    """Admit the earlier checkpoint formats' numpy types in a file of any format;
    loading stays torch.load(weights_only=True), so no setting runs code from a file (docs/security.md)."""


@dataclass(frozen=True)
class InfoArgs:
    """What a run is: env, encoder, failure, seeds, progress, recent returns, evaluation, failed seeds."""

    run_dir: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="RUN_DIR")]
    """The run directory."""
    json: bool = False
    """Print the summary as JSON."""


def main_export(a: ExportArgs) -> int:
    """``sensorppo export``: write the model, describe its interface, check it against the policy."""
    import sensorppo
    from sensorppo.deploy.export import PolicyStep, compare_with_policy, export_policy, load_exported

    policy = sensorppo.load(a.run_dir, seed=a.seed, which=a.which, trust=a.trust_checkpoint, at=a.at,
                            env_imports=a.env_imports)
    path = export_policy(policy, a.out, a.format, value=a.value, force=a.force)
    step = PolicyStep(policy, with_value=a.value)
    print(f"wrote {Path(path).resolve()} ({a.format}): {policy.env_id} {policy.encoder}, seed {policy.seed}")
    shapes = {k: "[" + ", ".join(["n", *map(str, v)]) + "]" for k, v in step.state_shapes.items()}
    d = policy.obs_dim
    print(f"inputs:  obs [n, {d}] float32 (raw), mask [n, {d}] float32, episode_start [n] bool"
          + "".join(f", state_in.{k} {v}" for k, v in shapes.items()))
    actions = (f"action [n] int64 (argmax), logits [n, {policy.act_dim}]" if policy.discrete
               else f"action [n, {policy.act_dim}]")
    print(f"outputs: {actions}" + (", value [n]" if a.value else "")
          + "".join(f", state_out.{k} {v}" for k, v in shapes.items()))
    if a.verify:
        try:
            runner = load_exported(path, a.format)
        except ImportError:
            from sensorppo.deploy.export import EXPORT_EXTRA_HINT

            print(f"verify: skipped (onnxruntime is not installed: {EXPORT_EXTRA_HINT})")
            return 0
        worst = compare_with_policy(policy, {a.format: runner}, steps=200)[a.format]
        print("verify: max |exported - policy| over 200 random steps: "
              + ", ".join(f"{k} {v:.2e}" for k, v in worst.items()))
        if worst["action"] > 1e-4 or worst.get("logits", 0.0) > 1e-4:
            print("verify: the exported model departs from the policy by more than 1e-4")
            return 1
    return 0


def main_info(a: InfoArgs) -> int:
    """``sensorppo info``: the run's summary as a few lines or as JSON."""
    from sensorppo.deploy.info import format_info, run_info

    info = run_info(a.run_dir)
    print(json.dumps(info, indent=2) if a.json else format_info(info))
    return 0


"""The throughput benchmark measures the update training runs: ``Trainer.update`` (which moves the rollout
buffer to the update's device first), not ``ppo_update`` on the rollout's buffer."""

from __future__ import annotations

import importlib.util
from pathlib import Path

from sensorppo.train import Trainer


def _benchmark():
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "throughput.py"
    spec = importlib.util.spec_from_file_location("throughput_benchmark", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_benchmark_runs_the_trainers_update(monkeypatch):
    calls: list[int] = []
    update = Trainer.update

    def spied(self):
        calls.append(self.iteration)
        return update(self)

    monkeypatch.setattr(Trainer, "update", spied)
    out = _benchmark().measure_sensorppo({"encoder": "gru", "seeds": 2, "num_steps": 64, "iterations": 2,
                                          "warmup": True, "epochs": 1, "minibatches": 2})
    assert calls == [1, 2, 3]  # the warm-up iteration, then the two measured ones
    assert out["steps"] == 2 * 64 * 2


def test_precisions_run_interleaved_with_a_ratio_row_against_fp32():
    bench = _benchmark()
    args = bench.parse_args(["--encoders", "transformer", "units", "--seeds", "8", "--precision", "fp32", "bf16",
                             "--no-peers", "--no-ceiling"])
    configs = bench.plan(args, bench.settings_of(args))
    assert [(c["name"], c["precision"]) for c in configs] == [
        ("sensorppo/transformer/K8", "fp32"), ("sensorppo/transformer/K8/bf16", "bf16"),
        ("sensorppo/units/K8", "fp32"), ("sensorppo/units/K8/bf16", "bf16")]
    rates = [400, 100, 300, None]
    summary = [{"name": c["name"], "sps": sps, "sps_cpu": sps} for c, sps in zip(configs, rates, strict=True)]
    rows = {r["ratio"]: r for r in bench.ratios(summary, 8)}
    assert rows["transformer/K8: bf16 / fp32"]["value"] == 0.25
    assert rows["units/K8: bf16 / fp32"]["status"] == "not measured: sensorppo/units/K8/bf16"
    assert "bf16_hardware" in bench.machine_info()

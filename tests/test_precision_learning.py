"""The fp32-vs-bf16 learning benchmark's settings and summaries (benchmarks/precision_learning.py)."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest

from benchmarks.precision_learning import paired_difference, run_one, task_config


def test_hopper_task_uses_the_hopper_studys_settings(tmp_path: Path) -> None:
    cfg = task_config("hopper", "transformer", "bf16", 100_000, 2, "cpu", tmp_path / "run")
    assert (cfg.env, cfg.failure, cfg.adam_kernel, cfg.precision) == ("Hopper-v4", "paper", "foreach", "bf16")
    assert (cfg.seed, cfg.num_seeds, cfg.total_steps) == (1, 2, 100_000)


def test_memory_task_hides_no_sensor_and_shows_no_mask(tmp_path: Path) -> None:
    cfg = task_config("memory", "gru", "fp32", 150_000, 4, "cpu", tmp_path / "run")
    assert (cfg.failure, cfg.append_mask, cfg.arch.window, cfg.gamma) == ("none", False, 8, 0.95)


def test_unknown_task_names_the_allowed_ones(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="allowed: memory, hopper"):
        task_config("cheetah", "mlp", "fp32", 1, 1, "cpu", tmp_path)


def test_paired_difference_is_per_seed_bf16_minus_fp32() -> None:
    line = paired_difference({"encoder": "gru", "per_seed": [-500.0, -700.0], "mean": -600.0},
                             {"encoder": "gru", "per_seed": [-400.0, -800.0], "mean": -600.0})
    assert "bf16 − fp32 = +0.0" in line and "per seed +100.0, -100.0" in line and "inside it" in line


def _fake_run(out: Path, name: str, rows: list[tuple[int, int, float]]) -> None:
    run_dir = out / name
    run_dir.mkdir(parents=True)
    pd.DataFrame(rows, columns=["seed", "global_step", "return"]).to_csv(run_dir / "episodes.csv", index=False)
    pd.DataFrame({"iteration": [1], "sps": [100.0], "update_time": [1.0]}).to_csv(run_dir / "metrics.csv",
                                                                                  index=False)


def test_up_to_step_summarizes_only_the_episodes_ended_by_that_step(tmp_path: Path) -> None:
    _fake_run(tmp_path, "gru-fp32", [(1, 100, -10.0), (1, 300, -90.0), (2, 100, -20.0), (2, 300, -70.0)])
    row = run_one(tmp_path, "gru", "fp32", steps=2048, seeds=2, up_to_step=200)
    assert row["per_seed"] == [-10.0, -20.0]
    with pytest.raises(SystemExit, match="short of --up-to-step 400"):
        run_one(tmp_path, "gru", "fp32", steps=2048, seeds=2, up_to_step=400)

"""scripts/gpu_needs.py: which wheels the GPU check brings, and the one-line error for what is missing."""

from __future__ import annotations

import importlib.util
import sys
import sysconfig
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "gpu_needs.py"


@pytest.fixture()
def needs():
    spec = importlib.util.spec_from_file_location("gpu_needs", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_wheel_tags_must_fit_this_interpreter(needs):
    here = f"cp{sys.version_info.major}{sys.version_info.minor}"
    arch = sysconfig.get_platform().split("-")[-1]
    assert needs.wheel_compatible(Path("tyro-1.0.17-py3-none-any.whl"))
    assert needs.wheel_compatible(Path(f"mujoco-4.2.0-{here}-{here}-manylinux_2_28_{arch}.whl"))
    assert not needs.wheel_compatible(Path(f"mujoco-4.2.0-cp39-cp39-manylinux_2_28_{arch}.whl"))
    assert not needs.wheel_compatible(Path(f"mujoco-4.2.0-{here}-{here}-manylinux_2_28_riscv64.whl"))


def test_only_missing_modules_are_brought_and_the_rest_is_named(needs, tmp_path, monkeypatch, capsys):
    here = f"cp{sys.version_info.major}{sys.version_info.minor}"
    arch = sysconfig.get_platform().split("-")[-1]
    for name in ("tyro-1.0.17-py3-none-any.whl", "gymnasium-1.4.0-py3-none-any.whl",
                 f"mujoco-4.2.0-{here}-{here}-manylinux_2_28_{arch}.whl",
                 f"mujoco_core-4.2.0-{here}-{here}-manylinux_2_28_{arch}.whl"):
        (tmp_path / name).touch()
    monkeypatch.setattr(needs, "missing_modules", lambda: ["tyro", "mujoco", "submitit", "torch"])
    chosen, lacking = needs.plan(tmp_path)
    assert sorted(w.name.split("-")[0] for w in chosen) == ["mujoco", "mujoco_core", "tyro"]
    assert lacking[0] == "submitit" and lacking[1].startswith("torch")
    assert needs.main(["gpu_needs.py", "--check", str(tmp_path)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "tyro, mujoco, submitit, torch" in err[0]

"""What a new user meets first: help that names condition files and modifiers, commands that start without
torch, and the small promises of export and loading (install hint, outputs without grad, sensorppo.load)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import torch

from sensorppo.cli import main

ROOT = Path(__file__).resolve().parents[1]


def _help(command: str, capsys) -> str:
    with pytest.raises(SystemExit):
        main([command, "--help"])
    return " ".join(capsys.readouterr().out.replace("│", " ").split())


@pytest.mark.parametrize("command", ["train", "evaluate"])
def test_help_names_condition_files_and_every_modifier(command, capsys):
    text = _help(command, capsys)
    assert "condition file" in text and "PATH.toml" in text
    modifiers = ["+hold", "+noise", "+drift", "+sample", "+hidden"] + (["+unannounced"] if command == "evaluate"
                                                                       else [])
    assert all(m in text for m in modifiers), [m for m in modifiers if m not in text]


def _loads_torch(*argv: str) -> tuple[bool, str]:
    code = ("import sys\nfrom sensorppo.cli import main\ntry:\n    main(sys.argv[1:])\nexcept SystemExit:\n"
            "    pass\nprint('TORCH' if 'torch' in sys.modules else 'NO-TORCH', file=sys.stderr)")
    done = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True, cwd=ROOT, timeout=120)
    return done.stderr.strip().endswith("TORCH") and not done.stderr.strip().endswith("NO-TORCH"), done.stderr


@pytest.mark.parametrize("argv", [["--help"], ["bogus-command"], ["info", "/nonexistent"], ["info", "--bogus"],
                                  ["evaluate", "--help"], ["evaluate", "RUN", "--bogus"], ["info", "RUN"]])
def test_help_info_and_usage_errors_import_no_torch(argv, tmp_path):
    if "RUN" in argv:  # a real run directory: info reads its config.json without the training config
        from sensorppo.config import TrainConfig

        run = tmp_path / "run"
        run.mkdir()
        TrainConfig(env="Pendulum-v1", failure="paper+hold", p_fail=0.05, run_dir=str(run)).save(run / "config.json")
        argv = [str(run) if a == "RUN" else a for a in argv]
    loaded, err = _loads_torch(*argv)
    assert not loaded, err


def test_info_reads_the_record_as_the_training_config_does(tmp_path):
    from sensorppo.config import MAX_SEEDS, TrainConfig
    from sensorppo.deploy import info
    from sensorppo.failure.settings import describe_settings

    assert info.MAX_SEEDS == MAX_SEEDS
    (tmp_path / "robot.toml").write_text("sensors = 3\np_fail = 0.05\np_recover = 0.5\n")
    for kw in (dict(failure="paper+hold", p_fail=0.02, fault_scale=0.3), dict(preset="cleanrl", failure="none"),
               dict(failure=str(tmp_path / "robot.toml") + "+hidden"), dict(failure="fast-group+noise", seed=4,
                                                                           num_seeds=3, append_mask=True)):
        cfg = TrainConfig(env="Pendulum-v1", run_dir=str(tmp_path / "run"), **kw)
        cfg.save(tmp_path / "config.json")
        record = info.RunRecord(tmp_path / "config.json")
        assert record.failure_name() == describe_settings(cfg.failure_settings)
        assert (record.mask_appended, record.seeds, record.num_iterations) == (cfg.mask_appended, cfg.seeds,
                                                                               cfg.num_iterations)


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> Path:
    from sensorppo.config import TrainConfig
    from sensorppo.train import train

    return train(TrainConfig(env="Pendulum-v1", failure="paper", total_steps=64, num_steps=64, num_minibatches=2,
                             update_epochs=1, run_dir=str(tmp_path_factory.mktemp("pol") / "run"), progress=False,
                             tensorboard=False))


def test_torchscript_outputs_do_not_require_grad(finished, tmp_path):
    import sensorppo
    from sensorppo.deploy.export import export_policy

    path = export_policy(sensorppo.load(finished), tmp_path / "policy.pt", "torchscript")
    model = torch.jit.load(str(path))
    d = 3
    outs = model({"obs": torch.zeros(2, d), "mask": torch.ones(2, d), "episode_start": torch.ones(2, dtype=torch.bool)})
    assert outs and not any(v.requires_grad for v in outs.values())


def test_the_onnx_hint_works_from_a_checkout(monkeypatch, finished, tmp_path):
    import sensorppo
    from sensorppo.deploy.export import export_policy

    monkeypatch.setitem(sys.modules, "onnx", None)  # as if the export extra were not installed
    with pytest.raises(ValueError, match=r"pip install -e '\.\[export\]' from a sensorppo checkout"):
        export_policy(sensorppo.load(finished), tmp_path / "policy.onnx", "onnx")


def test_the_docs_say_to_load_with_sensorppo_load_since_torch_load_fails(finished):
    with pytest.raises(Exception, match="Unsupported operand"):
        torch.load(finished / "model.pt")
    import sensorppo

    assert sensorppo.load(finished).obs_dim == 3
    doc = (ROOT / "docs" / "policy.md").read_text()
    assert 'torch.load("model.pt")' in doc and "Unsupported operand" in doc and "sensorppo.load" in doc

"""sensorppo export: ONNX and TorchScript models of one policy step equal ``policy.act``; sensorppo info."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from shared_runs import copy_runs

import sensorppo
from sensorppo.cli import main
from sensorppo.config import TrainConfig
from sensorppo.deploy.export import PolicyStep, compare_with_policy, export_policy, feeds_for, load_exported
from sensorppo.deploy.steps import STEP_WRAPPERS, export_step
from sensorppo.encoders import EncoderConfig, build_encoder, known_encoders
from sensorppo.nn.ensemble import SeedInit
from sensorppo.train import train

TINY = EncoderConfig(hidden_size=16, num_heads=2, window=4, memory_len=4, dropout=0.0, prompt_tokens=2,
                     num_layers=1)
HAS_ORT = importlib.util.find_spec("onnxruntime") is not None and importlib.util.find_spec("onnx") is not None
needs_ort = pytest.mark.skipif(not HAS_ORT, reason="onnx/onnxruntime not installed (pip install 'sensorppo[export]')")
SUFFIX = {"onnx": ".onnx", "torchscript": ".pt"}


def _train_tiny(run_dir: Path, encoder: str, failure: str = "paper") -> Path:
    cfg = TrainConfig(env="Hopper-v4", encoder=encoder, failure=failure, seed=1, num_seeds=2, total_steps=128,
                      num_steps=128, num_minibatches=2, update_epochs=1, seq_len=16, burn_in=8, arch=TINY,
                      run_dir=str(run_dir), progress=False, tensorboard=False)
    return train(cfg)


@pytest.fixture(scope="module")
def runs(tiny_encoder_runs, tmp_path_factory) -> dict[str, Path]:
    """One tiny two-seed run per encoder (conftest's, trained once per session), copied for this module."""
    return copy_runs(tiny_encoder_runs, tmp_path_factory.mktemp("runs"))


def _sensitive(policy) -> None:
    """Heads with weights ~ N(0, 1/fan_in): actions ~1 that move with every feature (a trained actor's gain
    of 0.01 would shrink any difference in the features a hundredfold)."""
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for head in (policy.agent.actor_head, policy.agent.critic_head):
            head.weight.copy_(torch.randn(head.weight.shape, generator=g) / math.sqrt(head.in_features))


def _check_equal(policy, fmt: str, tmp_path: Path, steps: int = 1000) -> dict[str, float]:
    path = export_policy(policy, tmp_path / f"policy{SUFFIX[fmt]}", fmt, value=True)
    worst = compare_with_policy(policy, {fmt: load_exported(path, fmt)}, steps=steps, n=2)[fmt]
    assert worst["action"] <= 1e-5 and worst["value"] <= 1e-5, worst
    assert worst["state"] <= 1e-4, worst  # states reach |x| ~ 60 (LinOSS): float32 rounding of such values
    return worst


@pytest.mark.parametrize("encoder", known_encoders())
def test_torchscript_equals_act(runs, encoder, tmp_path):
    """1,000 steps of 2 streams, random observations and masks, episode starts in the middle."""
    policy = sensorppo.load(runs[encoder], seed=2)
    _sensitive(policy)
    _check_equal(policy, "torchscript", tmp_path)


@needs_ort
@pytest.mark.parametrize("encoder", known_encoders())
def test_onnx_equals_act(runs, encoder, tmp_path):
    """The ONNX model in onnxruntime: 1,000 steps of 2 streams with episode starts in the middle."""
    policy = sensorppo.load(runs[encoder], seed=2)
    _sensitive(policy)
    _check_equal(policy, "onnx", tmp_path)


@pytest.mark.parametrize("encoder", sorted(STEP_WRAPPERS, key=lambda c: c.__name__))
def test_export_steps_equal_encoders(encoder):
    """An export step, fed the memory already reset and no episode start, equals the encoder stepped with
    its episode starts (two seeds, three streams, two layers)."""
    name = {"GTrXLEncoder": "gtrxl", "LRUEncoder": "lru", "MambaEncoder": "mamba"}[encoder.__name__]
    cfg = EncoderConfig(hidden_size=16, num_heads=2, memory_len=3, num_layers=2, dropout=0.0, state_size=4)
    enc = build_encoder(name, SeedInit([1, 2]), 22, cfg).eval()
    step = export_step(enc)
    assert type(step) is STEP_WRAPPERS[encoder]
    g = torch.Generator().manual_seed(0)
    ref_state, step_state = enc.initial_state(3), enc.initial_state(3)
    zero = enc.initial_state(3)
    no_start = torch.zeros(1, 2, 3, dtype=torch.bool)
    for t in range(25):
        x = torch.randn(1, 2, 3, 22, generator=g)
        start = torch.rand(1, 2, 3, generator=g) < 0.15
        keep = (~start[0]).float()
        reset = {k: v * keep.view(2, 3, *([1] * (v.dim() - 2))) + zero[k] for k, v in step_state.items()}
        with torch.no_grad():
            ref, ref_state = enc(x, ref_state, start)
            got, step_state = step(x, reset, no_start)
        torch.testing.assert_close(got, ref, atol=1e-5, rtol=1e-5, msg=f"{name} step {t}")
        for key in ref_state:
            torch.testing.assert_close(step_state[key], ref_state[key], atol=1e-5, rtol=1e-5)


class _Double(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x):
        ctx.save_for_backward(x)
        return x * 2

    @staticmethod
    def backward(ctx, grad):
        return grad * 2


def _python_ops(traced: torch.jit.ScriptModule) -> list:
    return [node for node in traced.graph.nodes() if node.kind() == "prim::PythonOp"]


def test_forward_only_autograd_functions():
    """Traced with gradients off, a Function becomes its forward's ops; with gradients on it keeps its backward."""
    from sensorppo.deploy.steps import forward_only_autograd_functions

    class Net(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.w = torch.nn.Parameter(torch.ones(()))  # a parameter input, as in an encoder

        def forward(self, x):
            return _Double.apply(x * self.w) + 1

    with torch.no_grad(), forward_only_autograd_functions():
        traced = torch.jit.trace(Net(), (torch.ones(2),))
        x = torch.ones(3, requires_grad=True)
        with torch.enable_grad():
            _Double.apply(x).sum().backward()
    assert not _python_ops(traced)
    torch.testing.assert_close(traced(torch.arange(3.0)), torch.tensor([1.0, 3.0, 5.0]))
    torch.testing.assert_close(x.grad, torch.full((3,), 2.0))
    assert torch.autograd.Function.__dict__["apply"].__func__.__name__ == "apply"
    with torch.no_grad():
        assert _python_ops(torch.jit.trace(Net(), (torch.ones(2),)))  # restored afterwards


def test_each_seed_of_a_two_seed_run_exports(runs, tmp_path):
    formats = ["torchscript", *(["onnx"] if HAS_ORT else [])]
    for fmt in formats:
        outs = {}
        for seed in (1, 2):
            policy = sensorppo.load(runs["gru"], seed=seed)
            path = export_policy(policy, tmp_path / f"seed{seed}{SUFFIX[fmt]}", fmt)
            worst = compare_with_policy(policy, {fmt: load_exported(path)}, steps=50)[fmt]
            assert worst["action"] <= 1e-6, (fmt, seed, worst)
            obs = policy.obs_mean[None].astype(np.float32)
            feeds = feeds_for(obs, np.ones_like(obs), np.array([True]), policy.initial_state(1))
            outs[seed] = load_exported(path)(feeds)["action"]
        assert not np.allclose(outs[1], outs[2]), fmt
    if HAS_ORT:
        import onnx

        meta = {p.key: p.value for p in onnx.load(str(tmp_path / "seed2.onnx")).metadata_props}
        assert meta["seed"] == "2" and meta["encoder"] == "gru" and meta["env"] == "Hopper-v4"
        assert json.loads(meta["inputs"]) == ["obs", "mask", "episode_start", "state_in.h"]


@pytest.mark.parametrize("fmt", ["torchscript", pytest.param("onnx", marks=needs_ort)])
def test_batch_dimension_is_dynamic(runs, fmt, tmp_path):
    policy = sensorppo.load(runs["transformer"])
    path = export_policy(policy, tmp_path / f"p{SUFFIX[fmt]}", fmt)
    for n in (1, 5):
        worst = compare_with_policy(policy, {fmt: load_exported(path)}, steps=20, n=n, start_every=7)[fmt]
        assert worst["action"] <= 1e-6


@needs_ort
def test_onnx_interface_names(runs, tmp_path):
    """Inputs and outputs are named as documented, episode_start included where the graph ignores it."""
    import onnxruntime as ort

    for encoder, keys in (("mlp", []), ("lstm", ["h", "c"]), ("gtrxl", ["mem", "valid"])):
        policy = sensorppo.load(runs[encoder])
        for value in (False, True):
            path = export_policy(policy, tmp_path / f"{encoder}{value}.onnx", "onnx", value=value)
            session = ort.InferenceSession(str(path))
            inputs = {i.name: (i.type, i.shape) for i in session.get_inputs()}
            assert list(inputs) == ["obs", "mask", "episode_start", *(f"state_in.{k}" for k in keys)]
            assert inputs["obs"] == ("tensor(float)", ["n", 11]) and inputs["episode_start"] == ("tensor(bool)", ["n"])
            outputs = [o.name for o in session.get_outputs()]
            assert outputs == ["action", *(["value"] if value else []), *(f"state_out.{k}" for k in keys)]


def _bad_feeds(policy) -> dict[str, tuple[dict[str, np.ndarray], str]]:
    st = policy.initial_state(2)
    good = feeds_for(np.zeros((2, 11)), np.ones((2, 11)), np.zeros(2, bool), st)
    return {
        "width": (good | {"obs": np.zeros((2, 12), np.float32)}, r"obs must be \[2, 11\].*got \[2, 12\]"),
        "state": (good | {"state_in.h": np.zeros((2, 1, 8), np.float32)},
                  r"state_in.h must be \[2, 1, 16\].*got \[2, 1, 8\]"),
        "batch": (good | {"mask": np.ones((3, 11), np.float32)}, r"mask must be \[2, 11\].*got \[3, 11\]"),
        "missing": ({k: v for k, v in good.items() if k != "state_in.c"}, r"missing.*state_in.c"),
        "unknown": (good | {"speed": np.ones(2, np.float32)}, r"unknown.*speed"),
    }


@pytest.mark.parametrize("fmt", ["torchscript", pytest.param("onnx", marks=needs_ort)])
def test_exported_models_reject_bad_inputs(runs, fmt, tmp_path):
    policy = sensorppo.load(runs["lstm"])
    run = load_exported(export_policy(policy, tmp_path / f"p{SUFFIX[fmt]}", fmt))
    for case, (feeds, message) in _bad_feeds(policy).items():
        with pytest.raises(ValueError, match=message):
            run(feeds)
        assert case
    if fmt == "torchscript":
        good = _bad_feeds(policy)["width"][0] | {"obs": np.zeros((2, 11), np.float32)}
        with pytest.raises(ValueError, match="episode_start must be a bool tensor"):
            run(good | {"episode_start": np.zeros(2, np.float32)})


@needs_ort
def test_onnxruntime_itself_names_a_wrong_width(runs, tmp_path):
    """Without sensorppo's runner, onnxruntime's own check names the input, the index and the allowed size."""
    import onnxruntime as ort

    policy = sensorppo.load(runs["mlp"])
    session = ort.InferenceSession(str(export_policy(policy, tmp_path / "p.onnx")))
    feeds = feeds_for(np.zeros((1, 12)), np.ones((1, 11)), np.zeros(1, bool), {})
    with pytest.raises(Exception, match=r"(?s)obs.*Got: 12 Expected: 11"):
        session.run(None, feeds)


def test_export_rejects_bad_arguments(runs, tmp_path, capsys):
    policy = sensorppo.load(runs["mlp"])
    with pytest.raises(ValueError, match="format must be one of onnx, torchscript, got 'tflite'"):
        export_policy(policy, tmp_path / "p.tflite", "tflite")
    with pytest.raises(ValueError, match="is a directory"):
        export_policy(policy, tmp_path, "torchscript")
    rc = main(["export", str(runs["mlp"]), "--format", "torchscript", "--out", str(tmp_path / "p.pt"),
               "--seed", "9"])
    err = capsys.readouterr().err
    assert rc == 2 and "seed 9 is not a seed of" in err and "(its seeds: 1, 2)" in err


@pytest.mark.parametrize("fmt", ["torchscript", pytest.param("onnx", marks=needs_ort)])
def test_cli_export(runs, fmt, tmp_path, capsys):
    out = tmp_path / f"policy{SUFFIX[fmt]}"
    rc = main(["export", str(runs["lstm"]), "--format", fmt, "--out", str(out), "--seed", "2", "--value"])
    text = capsys.readouterr().out
    assert rc == 0 and out.exists()
    assert "inputs:  obs [n, 11] float32 (raw), mask [n, 11] float32, episode_start [n] bool, " \
           "state_in.h [n, 1, 16], state_in.c [n, 1, 16]" in text
    assert "outputs: action [n, 3], value [n], state_out.h [n, 1, 16], state_out.c [n, 1, 16]" in text
    assert "verify: max |exported - policy| over 200 random steps: action" in text
    if fmt == "torchscript":
        extra = {"sensorppo.json": ""}
        torch.jit.load(str(out), _extra_files=extra)
        assert json.loads(extra["sensorppo.json"])["seed"] == "2"


MIXED_MODES = """
sensors = 11
p_fail = 0.1
p_recover = 0.5
[[groups]]
sensors = [0, 1, 2, 3, 4]
p_group_fail = 0.1
p_group_recover = 0.5
[[groups]]
sensors = [5, 6, 7, 8, 9, 10]
p_group_fail = 0.1
p_group_recover = 0.5
fault = "hold"
"""


def test_modes_per_group_zero_only_the_zero_mode_groups(tmp_path):
    """With a zero-mode group and a hold-mode group, a failed feature of the first reads 0 and one of the
    second is shown as observed, in act and in the exported step alike."""
    condition = tmp_path / "mixed.toml"
    condition.write_text(MIXED_MODES)
    policy = sensorppo.load(_train_tiny(tmp_path / "mixed", "gru", failure=str(condition)))
    assert not policy.zero_failed
    assert policy.zeroed_features.tolist() == [True] * 5 + [False] * 6
    raw = policy.obs_mean[None] + np.sqrt(policy.obs_var)[None]
    mask = np.ones((1, 11))
    mask[0, [1, 7]] = 0
    seen, full = policy.preprocess(raw, mask)[0], policy.preprocess(raw)[0]
    assert seen[1] == 0.0 and full[1] != 0.0  # zero-mode group: failed -> 0
    assert seen[7] == full[7] != 0.0  # hold-mode group: the reading as observed
    np.testing.assert_array_equal(np.delete(seen[:11], [1]), np.delete(full[:11], [1]))
    assert PolicyStep(policy).zeroed.tolist() == policy.zeroed_features.tolist()
    _check_equal(policy, "torchscript", tmp_path, steps=100)  # random masks: both groups fail and recover


def test_fault_mode_run_shows_failed_readings(tmp_path):
    """Under a fault mode other than zero the failed features are shown as observed, in act and export."""
    try:
        run_dir = _train_tiny(tmp_path / "hold", "gru", failure="paper+hold")
    except ValueError as err:
        pytest.skip(f"fault modes are not available here: {err}")
    policy = sensorppo.load(run_dir)
    assert not policy.zero_failed
    raw = policy.obs_mean[None] + np.sqrt(policy.obs_var)[None]
    mask = np.ones((1, 11))
    mask[0, :4] = 0
    seen = policy.preprocess(raw, mask)
    np.testing.assert_array_equal(seen[0, :11], policy.preprocess(raw)[0, :11])
    np.testing.assert_array_equal(seen[0, 11:], mask[0])
    assert not PolicyStep(policy).zero_failed
    _sensitive(policy)
    _check_equal(policy, "torchscript", tmp_path, steps=100)


def test_bf16_run_exports_as_torchscript_only(tmp_path):
    cfg = TrainConfig(env="Hopper-v4", encoder="gru", failure="paper", num_seeds=1, total_steps=128, num_steps=128,
                      num_minibatches=2, update_epochs=1, seq_len=16, arch=TINY, precision="bf16",
                      run_dir=str(tmp_path / "bf16"), progress=False, tensorboard=False)
    policy = sensorppo.load(train(cfg))
    with pytest.raises(ValueError, match="bf16 autocast.*export it with --format torchscript"):
        export_policy(policy, tmp_path / "p.onnx", "onnx")
    path = export_policy(policy, tmp_path / "p.pt", "torchscript")
    assert compare_with_policy(policy, {"ts": load_exported(path)}, steps=30)["ts"]["action"] <= 1e-6


# ---------------------------------------------------------------- sensorppo info


def test_info(runs, capsys, tmp_path):
    from sensorppo.analysis.evaluate import evaluate_run

    run_dir = runs["mlp"]
    assert main(["info", str(run_dir)]) == 0
    text = capsys.readouterr().out
    lines = text.strip().splitlines()
    assert 4 <= len(lines) <= 8, text
    assert "Hopper-v4, encoder mlp (preset paper, mask appended), trained under failure paper" in lines[0]
    assert "seeds 1, 2 | done | 128/128 steps per seed (iteration 1/1)" in lines[1] and "model.pt" in lines[1]
    assert "recent training return" in text and "seed 1 " in text and "seed 2 " in text
    assert "evaluation: none" in text and "failed seeds: none" in text

    evaluate_run(run_dir, ["none", "paper"], episodes=2)
    assert main(["info", str(run_dir), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["seeds"] == [1, 2] and info["steps_done"] == 128 and info["total_steps"] == 128
    assert info["state"] == "done" and info["failed_seeds"] == {}
    assert set(info["evaluation"]) == {"none", "paper"}
    assert info["evaluation"]["paper"]["episodes"] == 4 and info["evaluation"]["paper"]["seeds"] == [1, 2]
    assert set(info["training_returns"]) == {"1", "2"}
    assert main(["info", str(run_dir)]) == 0
    text = capsys.readouterr().out
    assert "evaluation under none: median" in text and "evaluation under paper: median" in text

    status = json.loads((Path(run_dir) / "status.json").read_text())
    (Path(run_dir) / "status.json").write_text(json.dumps(status | {"failed_seeds": {"2": "loss is nan"}}))
    try:
        assert main(["info", str(run_dir)]) == 0
        assert "failed seeds: 2 (loss is nan)" in capsys.readouterr().out
    finally:
        (Path(run_dir) / "status.json").write_text(json.dumps(status))

    assert main(["info", str(tmp_path)]) == 2
    assert "is not a run directory (no config.json" in capsys.readouterr().err

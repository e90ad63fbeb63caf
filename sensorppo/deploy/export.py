"""``sensorppo export``: one policy step as a standalone ONNX or TorchScript model.

The model is a pure function of tensors, the run's normalization baked in, the batch dimension ``n``
dynamic:

- inputs ``obs`` [n, d] float32 raw observations, ``mask`` [n, d] float32 (1 = working),
  ``episode_start`` [n] bool and ``state_in.KEY`` for every key of ``policy.initial_state(n)``;
- outputs ``action`` [n, a] (the policy mean), optionally ``value`` [n], and ``state_out.KEY``; for a
  run on a ``Discrete(a)`` action space ``action`` is [n] int64 (the argmax of the logits) and ``logits``
  [n, a] float32 follows it.

Inside, exactly what :meth:`sensorppo.policy.Policy.act` does: normalize with this seed's frozen statistics
in float64, cast to float32, clip to ``±obs_clip``, replace failed features by 0 (unless the run trained
under a fault mode other than zero: then they are shown as observed), append the mask (when the run did),
reset the memory of streams that start an episode, one encoder step, the heads. For a run trained with
``nan_as_failure`` a non-finite reading counts as a failed sensor (its mask bit 0), as in ``Policy.act``. A
sensor's delay or sample period is part of the sensor model, not of the policy: the step takes the readings
as the sensors deliver them and adds no delay of its own.

Both formats are traced (``torch.jit.trace``; ONNX through torch's TorchScript-based exporter,
``dynamo=False``). The encoders branch in Python on data (whether any stream resets at a step, whether a
window is fully valid), which ``torch.export`` cannot capture; a trace records the branches taken by its
example. The step therefore resets the memory itself (state times ``1 - episode_start``: every encoder's
initial state is zeros) and hands the encoder no episode start, and it is traced from an empty memory,
so the recorded branches are the general ones and hold for every input. Encoders the exporter cannot take
as they are run export-friendly single steps, and hand-written autograd Functions are traced through their
forward (:mod:`sensorppo.deploy.steps`). The TorchScript exporter is deprecated from torch 2.9 on; it is
present in the torch this project pins (2.13.0).
"""

import contextlib
import copy
import json
import math
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from sensorppo import rundir
from sensorppo.deploy.steps import export_step, forward_only_autograd_functions
from sensorppo.envs.custom import record_fields
from sensorppo.policy import Policy
from sensorppo.util import atomic_write

FORMATS = ("onnx", "torchscript")
OPSET = 17  # LayerNormalization is an ONNX op from opset 17 on
INPUTS = ("obs", "mask", "episode_start")


class PolicyStep(nn.Module):
    """One step of a :class:`Policy` as tensors: ``(obs, mask, episode_start, *states) -> (action, [logits],
    [value], *states)`` (``logits`` for a discrete run only).

    ``states`` come in the order of ``state_keys`` (the keys of ``policy.initial_state(n)``).
    """

    def __init__(self, policy: Policy, with_value: bool = False):
        super().__init__()
        agent = copy.deepcopy(policy.agent).cpu().eval()
        agent.actor_encoder = export_step(agent.actor_encoder)
        if agent.critic_encoder is not None:
            agent.critic_encoder = export_step(agent.critic_encoder)
        self.agent = agent
        self.with_value = with_value
        self.obs_clip = policy.obs_clip
        self.append_mask = policy.append_mask
        self.zero_failed = policy.zero_failed
        self.nan_as_failure = bool(getattr(policy, "nan_as_failure", False))
        # Which failed features read 0 (all, for the paper's model; some, with fault modes per group).
        self.register_buffer("zeroed", torch.from_numpy(np.asarray(policy.zeroed_features, dtype=bool).copy()))
        self.some_zeroed = bool(np.asarray(policy.zeroed_features).any())
        self.obs_dim, self.act_dim = policy.obs_dim, policy.act_dim
        self.discrete = policy.discrete
        self.state_keys = list(policy.state_shapes)
        self.state_shapes = dict(policy.state_shapes)
        self.agent_keys = list(policy.agent.initial_state(1))
        # The same float64 numbers the pipeline divides by: np.sqrt(var + 1e-8).
        self.register_buffer("obs_mean", torch.from_numpy(np.asarray(policy.obs_mean, dtype=np.float64).copy()))
        self.register_buffer("obs_std", torch.from_numpy(np.sqrt(np.asarray(policy.obs_var, np.float64) + 1e-8)))
        for key, value in policy.agent.initial_state(1).items():
            if bool(value.any()):  # the reset below (state * (1 - start)) relies on a zero initial state
                raise ValueError(f"{policy.encoder}: initial state {key} is not zero; this step cannot reset it")

    @property
    def input_names(self) -> list[str]:
        return [*INPUTS, *(f"state_in.{k}" for k in self.state_keys)]

    @property
    def output_names(self) -> list[str]:
        return ["action", *(["logits"] if self.discrete else []), *(["value"] if self.with_value else []),
                *(f"state_out.{k}" for k in self.state_keys)]

    def forward(self, obs: Tensor, mask: Tensor, episode_start: Tensor, *states: Tensor) -> tuple[Tensor, ...]:
        # The pipeline's arithmetic: float64 normalization, float32 cast, clip, failed features -> 0, mask appended.
        if self.nan_as_failure:
            # x - x is 0 exactly for a finite x (NaN for NaN and inf): plain arithmetic every exporter takes.
            finite = (obs - obs) == 0
            mask = mask * finite.to(mask.dtype)
            obs = torch.where(finite, obs, self.obs_mean.to(obs.dtype))
        norm = ((obs.to(torch.float64) - self.obs_mean) / self.obs_std).to(torch.float32)
        norm = norm.clamp(-self.obs_clip, self.obs_clip)
        mask = mask.to(torch.float32)
        if self.zero_failed:
            x = torch.where(mask > 0, norm, torch.zeros_like(norm))
        elif self.some_zeroed:
            x = torch.where((mask > 0) | ~self.zeroed, norm, torch.zeros_like(norm))
        else:
            x = norm
        if self.append_mask:
            x = torch.cat([x, mask], dim=-1)
        keep = (~episode_start).to(torch.float32)
        state = {key: (s * keep.view(-1, *([1] * (s.dim() - 1)))).unsqueeze(0)
                 for key, s in zip(self.agent_keys, states, strict=True)}
        no_start = torch.zeros_like(episode_start).view(1, 1, -1)  # the memory is reset above
        mean, value, new_state = self.agent(x.unsqueeze(0).unsqueeze(0), state, no_start)
        # Discrete: the argmax action (what Policy.act returns) and the logits it came from.
        outs = [mean[0, 0].argmax(-1), mean[0, 0]] if self.discrete else [mean[0, 0]]
        if self.with_value:
            outs.append(value[0, 0])
        outs.extend(new_state[key][0] for key in self.agent_keys)
        return tuple(outs)

    def example_inputs(self, n: int = 2) -> tuple[Tensor, ...]:
        """Inputs to trace with: an empty memory (every window slot and memory slot invalid), so that the
        branches a trace records are the masked, general ones."""
        g = torch.Generator().manual_seed(0)
        obs = (self.obs_mean + self.obs_std * torch.randn(n, self.obs_dim, generator=g, dtype=torch.float64))
        start = torch.zeros(n, dtype=torch.bool)
        start[0] = True
        states = [torch.zeros(n, *self.state_shapes[k]) for k in self.state_keys]
        return (obs.float(), torch.ones(n, self.obs_dim), start, *states)


# TorchScript compiles the two definitions below from their source, resolving annotations at run time:
# this module therefore does not use ``from __future__ import annotations``.
@torch.jit.script
def check_named_inputs(inputs: dict[str, Tensor], names: list[str], shapes: list[list[int]]) -> list[Tensor]:
    """The TorchScript model's input check, compiled so that it runs on every call.

    Every name in ``names`` must be given and no other; ``shapes[i]`` is the shape of ``names[i]`` without
    the batch axis ``n`` (taken from the first input). Returns the inputs in ``names`` order.
    """
    for key in inputs.keys():
        if key not in names:
            raise ValueError(f"unknown input {key}; the inputs are {names}")
    out: list[Tensor] = []
    n = -1
    for i in range(len(names)):
        name = names[i]
        if name not in inputs:
            raise ValueError(f"missing input {name}; the inputs are {names}")
        t = inputs[name]
        if n < 0:
            n = t.size(0) if t.dim() > 0 else 0
        want = [n] + shapes[i]
        if t.shape != want or n < 1:
            raise ValueError(f"{name} must be {want} (n = {n} streams, n >= 1), got {t.shape}")
        if name == "episode_start":
            if t.dtype != torch.bool:
                raise ValueError("episode_start must be a bool tensor")
        elif not t.is_floating_point():
            raise ValueError(f"{name} must be a float tensor")
        out.append(t)
    return out


class _ListStep(nn.Module):
    """:class:`PolicyStep` on a list of tensors (the form a trace can be called with from TorchScript)."""

    def __init__(self, step: PolicyStep):
        super().__init__()
        self.step = step

    def forward(self, tensors: list[Tensor]) -> list[Tensor]:
        return list(self.step(*tensors))


class NamedPolicyStep(nn.Module):
    """The TorchScript model: ``{name: tensor} -> {name: tensor}``, inputs checked, around a traced step."""

    names: list[str]
    output_names: list[str]
    shapes: list[list[int]]

    def __init__(self, traced: torch.jit.ScriptModule, step: PolicyStep):
        super().__init__()
        self.step = traced
        self.names = step.input_names
        self.output_names = step.output_names
        self.shapes = [[step.obs_dim], [step.obs_dim], [], *([*step.state_shapes[k]] for k in step.state_keys)]

    def forward(self, inputs: dict[str, Tensor]) -> dict[str, Tensor]:
        # An exported step is for acting, never for training: its outputs carry no autograd graph (without
        # this they require grad, through the traced parameters, wherever the caller did not disable it).
        with torch.no_grad():
            outs = self.step(check_named_inputs(inputs, self.names, self.shapes))
        result: dict[str, Tensor] = {}
        for i in range(len(self.output_names)):
            result[self.output_names[i]] = outs[i]
        return result


def metadata(policy: Policy, step: PolicyStep, fmt: str) -> dict[str, str]:
    """What the exported file says about itself (ONNX metadata_props / a TorchScript extra file)."""
    return {
        "producer": "sensorppo", "format": fmt, "env": policy.env_id, "encoder": policy.encoder,
        "seed": str(policy.seed), "run_dir": str(policy.run_dir), "checkpoint": policy.which,
        "global_step": str(policy.global_step), "obs_dim": str(policy.obs_dim), "act_dim": str(policy.act_dim),
        "action_space": policy.action_space,
        "mask_appended": str(policy.append_mask), "obs_clip": str(policy.obs_clip),
        "inputs": json.dumps(step.input_names), "outputs": json.dumps(step.output_names),
        "state_shapes": json.dumps({k: [*v] for k, v in step.state_shapes.items()}),
        "note": ("obs: raw float32 observations [n, obs_dim]; mask: 1 = sensor working; action: int64 argmax of "
                 "the logits [n, act_dim] (Discrete(act_dim) actions)") if policy.discrete else
                ("obs: raw float32 observations [n, obs_dim]; mask: 1 = sensor working; action: policy mean, "
                 "not clipped to the action space"),
        # An env of the user's own: what makes it (only when set, so other exports keep their keys).
        **{key: json.dumps(value) for key, value in record_fields(policy.env_spec).items()},
        # Likewise only when set: a non-finite reading counts as a failed sensor.
        **({"nan_as_failure": "True"} if step.nan_as_failure else {}),
    }


EXPORT_EXTRA_HINT = ("pip install -e '.[export]' from a sensorppo checkout (pip install 'sensorppo[export]' where "
                     "sensorppo is installed from a package index)")
"""How to install onnx and onnxruntime (the ``export`` extra of pyproject.toml)."""


def export_policy(policy: Policy, out: str | Path, fmt: str = "onnx", value: bool = False,
                  force: bool = False) -> Path:
    """Write ``policy``'s step to ``out`` as ONNX (``fmt="onnx"``) or TorchScript (``"torchscript"``).

    An existing ``out`` is replaced only with ``force``; a file of a run directory (``RUN/model.pt``,
    ``RUN/checkpoints/last.pt``, ...) never. The file is written to a temporary sibling and renamed into
    place; inside a run directory, that directory's lock is held while writing.
    """
    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    if fmt == "onnx" and policy.agent.precision != "fp32":
        raise ValueError(f"{policy.run_dir} trained its encoders under {policy.agent.precision} autocast, which "
                         f"onnxruntime's CPU kernels do not implement (no bf16 MatMul); export it with "
                         f"--format torchscript, which keeps the autocast")
    out = Path(out)
    if out.is_dir():
        raise ValueError(f"--out {out} is a directory; give a file name such as {out / 'policy.onnx'}")
    owner = rundir.run_owning(out)
    if owner is not None:
        raise ValueError(f"--out {out} is a file of the run directory {owner}, which export never writes over; "
                         f"give another name, such as {owner / ('policy' + ('.onnx' if fmt == 'onnx' else '.pt'))}")
    if out.exists() and not force:
        raise ValueError(f"--out {out} exists; pass --force to replace it")
    out.parent.mkdir(parents=True, exist_ok=True)
    inside = rundir.is_run_dir(out.parent)
    with rundir.locked(out.parent, "export") if inside else contextlib.nullcontext():
        # A reader never sees half a model; the temporary file is created exclusively, never through a link.
        atomic_write(out, lambda tmp: _write(policy, tmp, fmt, value))
    return out


def _write(policy: Policy, out: Path, fmt: str, value: bool) -> None:
    """Trace ``policy``'s step and save it to ``out`` in ``fmt``."""
    step = PolicyStep(policy, with_value=value).eval()
    example = step.example_inputs()
    with torch.no_grad(), warnings.catch_warnings(), forward_only_autograd_functions():
        # Tracer warnings name the data-dependent branches the docstring above accounts for.
        warnings.simplefilter("ignore")
        if fmt == "onnx":
            _export_onnx(step, example, out, metadata(policy, step, fmt))
        else:
            traced = torch.jit.trace(_ListStep(step).eval(), (list(example),), check_trace=False)
            model = torch.jit.script(NamedPolicyStep(traced, step))
            extra = {"sensorppo.json": json.dumps(metadata(policy, step, fmt), indent=1)}
            torch.jit.save(model, str(out), _extra_files=extra)


def _export_onnx(step: PolicyStep, example: tuple[Tensor, ...], out: Path, meta: dict[str, str]) -> None:
    try:
        import onnx
    except ImportError as err:
        raise ValueError(f"ONNX export needs the onnx package: {EXPORT_EXTRA_HINT}") from err
    names, outputs = step.input_names, step.output_names
    torch.onnx.export(step, example, str(out), dynamo=False, input_names=names, output_names=outputs,
                      dynamic_axes={name: {0: "n"} for name in names + outputs}, opset_version=OPSET)
    model = onnx.load(str(out))
    present = {i.name for i in model.graph.input}
    # The exporter drops inputs a graph does not read (episode_start of a memoryless policy); keep the
    # interface the same for every encoder.
    for name, example_t in zip(names, example, strict=True):
        if name not in present:
            elem = onnx.TensorProto.BOOL if example_t.dtype == torch.bool else onnx.TensorProto.FLOAT
            model.graph.input.append(onnx.helper.make_tensor_value_info(name, elem, ["n", *example_t.shape[1:]]))
    missing = [o for o in outputs if o not in {g.name for g in model.graph.output}]
    if missing:
        raise RuntimeError(f"the exported graph lacks outputs {missing}")
    for key, text in meta.items():
        model.metadata_props.append(onnx.StringStringEntryProto(key=key, value=text))
    onnx.checker.check_model(model)
    onnx.save(model, str(out))


# ---------------------------------------------------------------- running exported models


def load_exported(path: str | Path, fmt: str | None = None) -> Callable[[dict[str, np.ndarray]], dict[str, np.ndarray]]:
    """An exported model as ``run({name: array}) -> {name: array}``, run by onnxruntime or TorchScript.

    ``fmt`` (onnx, torchscript) defaults to onnx for a ``.onnx`` file and torchscript otherwise. The ONNX
    runner checks the names and shapes of what it is given first, with messages naming the wrong input
    and what is allowed (the TorchScript model checks its inputs itself)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist")
    fmt = fmt or ("onnx" if path.suffix == ".onnx" else "torchscript")
    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    if fmt == "onnx":
        import onnxruntime as ort

        session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        out_names = [o.name for o in session.get_outputs()]
        shapes = {i.name: i.shape for i in session.get_inputs()}

        def run_onnx(feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
            check_feeds(feeds, shapes)
            return dict(zip(out_names, session.run(None, feeds), strict=True))

        return run_onnx
    module = torch.jit.load(str(path))

    def run_torchscript(feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        try:
            with torch.no_grad():
                outs = module({k: torch.from_numpy(np.asarray(v)) for k, v in feeds.items()})
        except torch.jit.Error as err:
            # The model's own input check: its message is the last line, under the TorchScript traceback.
            last = str(err).strip().splitlines()[-1]
            if last.startswith("builtins.ValueError: "):
                raise ValueError(last.removeprefix("builtins.ValueError: ")) from None
            raise
        return {k: v.numpy() for k, v in outs.items()}

    return run_torchscript


def check_feeds(feeds: dict[str, np.ndarray], shapes: dict[str, list]) -> None:
    """Names and shapes of ``feeds`` against a model's inputs (``shapes``: name -> dims, ``"n"`` the batch)."""
    unknown, missing = sorted(set(feeds) - set(shapes)), [k for k in shapes if k not in feeds]
    if unknown or missing:
        raise ValueError(f"inputs must be exactly {list(shapes)}; unknown: {unknown}, missing: {missing}")
    n = np.shape(feeds["obs"])[0] if np.ndim(feeds["obs"]) else 0
    for name, dims in shapes.items():
        want = [n if not isinstance(d, int) else d for d in dims]
        got = list(np.shape(feeds[name]))
        if got != want or n < 1:
            raise ValueError(f"{name} must be {want} (n = {n} streams from obs, n >= 1), got {got}")


def feeds_for(obs: np.ndarray, mask: np.ndarray, episode_start: np.ndarray,
              state: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The named inputs of an exported model, in the dtypes it takes."""
    return {"obs": np.asarray(obs, dtype=np.float32), "mask": np.asarray(mask, dtype=np.float32),
            "episode_start": np.asarray(episode_start, dtype=bool),
            **{f"state_in.{k}": np.asarray(v, dtype=np.float32) for k, v in state.items()}}


def next_state(outputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The ``state_out.KEY`` outputs as the next step's state ``{KEY: array}``."""
    return {k[len("state_out."):]: v for k, v in outputs.items() if k.startswith("state_out.")}


Runner = Callable[[dict[str, np.ndarray]], dict[str, np.ndarray]]


def compare_with_policy(policy: Policy, runners: dict[str, Runner], steps: int = 1000, n: int = 2, seed: int = 0,
                        start_every: int = 97, p_working: float = 0.8) -> dict[str, dict[str, float]]:
    """Max |exported - policy| per runner over ``steps`` steps of ``n`` streams, random observations and masks.

    Observations are drawn around the run's statistics (wide enough to reach the clip), masks are
    Bernoulli(``p_working``), and stream ``i`` starts an episode every ``start_every`` steps, offset by
    ``i``, so resets fall in the middle of a memory. Each runner carries its own state from its own outputs.
    Returns ``{runner: {"action": ..., "state": ..., "value": ...}}`` (``value`` when the model outputs one);
    for a discrete run ``action`` is the largest |difference| of the integer actions (0: every action the
    same) and ``logits`` the logits' difference.
    """
    rng = np.random.default_rng(seed)
    std = np.sqrt(policy.obs_var)
    state_p = policy.initial_state(n)
    states = {name: policy.initial_state(n) for name in runners}
    worst = {name: {"action": 0.0, "state": 0.0} for name in runners}
    for t in range(steps):
        obs = (policy.obs_mean + 2.0 * std * rng.standard_normal((n, policy.obs_dim))).astype(np.float32)
        mask = (rng.random((n, policy.obs_dim)) < p_working).astype(np.float32)
        start = np.array([(t + i) % start_every == 0 for i in range(n)])
        action, value, state_p, logits = _policy_step(policy, obs, mask, state_p, start)
        for name, run in runners.items():
            outs = run(feeds_for(obs, mask, start, states[name]))
            states[name] = next_state(outs)
            w = worst[name]
            w["action"] = max(w["action"], float(np.abs(outs["action"].astype(np.float64) - action).max()))
            if logits is not None:
                w["logits"] = max(w.get("logits", 0.0), float(np.abs(outs["logits"] - logits).max()))
            if "value" in outs:
                w["value"] = max(w.get("value", 0.0), float(np.abs(outs["value"] - value).max()))
            for key, v in state_p.items():
                if v.size:
                    w["state"] = max(w["state"], float(np.abs(states[name][key] - v).max()))
    for name, w in worst.items():
        if not all(math.isfinite(v) for v in w.values()):
            raise RuntimeError(f"non-finite difference between the {name} model and the policy: {w}")
    return worst


def _policy_step(policy: Policy, obs: np.ndarray, mask: np.ndarray, state: dict[str, np.ndarray],
                 start: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray], np.ndarray | None]:
    """The policy's deterministic action, value and next state for one step, and its logits (discrete runs;
    None for continuous ones) from the same forward."""
    out, value, new_state = policy._forward(obs, mask, state, start, want_value=True)
    action = policy.agent.deterministic(out).cpu().numpy()
    logits = out.cpu().numpy() if policy.discrete else None
    return action.astype(np.float64), value, new_state, logits

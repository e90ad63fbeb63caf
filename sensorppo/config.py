"""Training configuration: one frozen dataclass, every hyperparameter a documented field.

Defaults are the paper's PPO table (CleanRL's continuous-control defaults) and its architecture table.
``--preset cleanrl`` switches to CleanRL's separate 64-64 tanh actor and critic, with no mask appended,
for checking the PPO core against CleanRL's published returns.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import re
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import tyro

from sensorppo.encoders import EncoderConfig, encoder_config, known_encoders
from sensorppo.envs.custom import ENV_KWARGS_FLAG, EnvSpec, check_env_names, parse_env_kwargs
from sensorppo.failure.condition_file import ConditionFile, is_condition_file, read_condition_file
from sensorppo.failure.settings import OVERRIDE_NAMES, FailureSettings, parse_condition, resolve_mask_visible
from sensorppo.ppo.config import PPOConfig, flag, validate_ppo
from sensorppo.typecheck import describe, type_ok
from sensorppo.util import printable

PRESETS = ("paper", "cleanrl")
DEVICE_PATTERN = re.compile(r"cpu|auto|cuda(:\d+)?")


# The PPO and sequence-training fields are PPOConfig's, inherited so that the flags and config.json keys
# stay flat; the PPO code only ever sees a PPOConfig.
@dataclass(frozen=True)
class TrainConfig(PPOConfig):
    """One training run: K seeds of one (env, encoder, failure condition)."""

    # ---- run ----
    env: str = "Hopper-v4"
    """Gymnasium env id (MuJoCo v4 tasks by default; any env with a flat Box observation and flat Box or
    Discrete(n) actions), or MODULE:ENV_ID for an env of your own (MODULE is imported first; docs/custom-envs.md)."""
    env_imports: Annotated[tuple[str, ...], tyro.conf.arg(name="env_import", metavar="MODULE"),
                           tyro.conf.UseAppendAction] = ()
    """Module to import before the env is made, e.g. one that calls gymnasium.register (give the flag once per
    module). Recorded, and imported again by every command that makes the run's env."""
    env_kwargs: Annotated[dict[str, Any] | None, ENV_KWARGS_FLAG] = None
    """Keyword arguments of the env's constructor, a JSON object (gymnasium.make(env, **kwargs)), e.g.
    '{"mass": 2.0}'. Recorded with the run."""
    encoder: str = "mlp"
    """Encoder name (mlp, gru, lstm, lru, transformer, gtrxl, units, mamba, linoss)."""
    preset: Literal["paper", "cleanrl"] = "paper"
    """Architecture preset: paper (shared encoder -> actor/critic heads, mask appended) or cleanrl
    (CleanRL's separate 64-64 tanh actor and critic on the observation only)."""
    failure: str = "paper"
    """Sensor-failure condition: a preset (none, paper, fast-individual, fast-group, mixed, slow-recovery,
    iid-dropout, flicker, velocity-only, position-only) or a condition file (PATH.toml or PATH.json: named
    sensors, groups, per-sensor rates, faults and timing; its content is recorded with the run), optionally
    with modifiers: +hold, +noise, +drift, +sample (what a failed sensor reports), +hidden (the mask bits
    hidden from the policy), e.g. paper+hold or robot.toml+hidden (docs/failure-model.md)."""
    p_fail: float | None = None
    """Override the preset's per-sensor failure probability."""
    p_recover: float | None = None
    """Override the preset's per-sensor recovery probability."""
    p_group_fail: float | None = None
    """Override the preset's group failure probability."""
    p_group_recover: float | None = None
    """Override the preset's group recovery probability."""
    groups: int | str | None = None
    """Override the sensor groups: a number (contiguous split of the observation) or explicit index lists,
    groups separated by ';' (e.g. "0,1,2;3,4,5")."""
    failure_file: Annotated[dict | None, tyro.conf.Suppress] = None
    """The content of the condition file ``failure`` names (``{"source", "content"}``): read when the config
    is made, recorded in config.json, so the run never needs the file again. Not a flag."""
    action_space: Annotated[Literal["box", "discrete"], tyro.conf.Suppress] = "box"
    """The env's action-space kind, set from the env when training starts (not a flag): box (Gaussian
    head) or discrete (categorical head). Recorded in config.json only when discrete, so runs that
    predate it (all continuous) load unchanged."""
    fast_env: bool = True
    """Step the MuJoCo v4 locomotion tasks with the bit-identical fast path (docs/fast-envs.md)."""
    env_workers: int = 1
    """Step the seeds' envs (one per seed) in this many worker processes, split among them: for simulators
    whose step takes milliseconds (docs/fast-envs.md, "Env workers"). The same results as 1, which steps them
    in the training process; at most num_seeds."""
    failure_start: Literal["stationary", "all_up"] = "stationary"
    """Failure-chain state at each episode start: a stationary draw, or every sensor up."""
    append_mask: bool | None = None
    """Append the 0/1 sensor mask to the observation (default: True for paper, False for cleanrl)."""
    fault: Literal["zero", "hold", "noise", "drift", "sample"] = "zero"
    """What a failed sensor reports: zero (0), hold (its last healthy reading), noise (reading plus Gaussian
    noise of scale fault_scale), drift (reading plus a bias growing while it is down), sample (a draw from
    the feature's normalization statistics). A condition's +hold/+noise/+drift/+sample sets it too."""
    fault_scale: float = 0.1
    """noise: standard deviation; drift: step of the random walk or slope of the ramp (normalized units)."""
    drift_kind: Literal["walk", "ramp"] = "walk"
    """drift: a random walk (step fault_scale) or a linear ramp (fault_scale per step)."""
    drift_reset: bool = True
    """drift: clear the bias when the sensor recovers (False: keep it for its next fault)."""
    mask_visible: bool = True
    """The failure-side switch of the mask: False (or a condition's +hidden) hides it from the policy. True
    leaves it to append_mask and the preset; append_mask True with a hidden mask is an error."""
    nan_as_failure: bool = False
    """A non-finite observation feature from the env counts as that sensor failing at that step (mask 0,
    the fault's reading; counted in episodes.csv) instead of stopping the seed with an error."""
    seed: int = 1
    """First seed; the run trains seeds seed .. seed + num_seeds - 1."""
    num_seeds: int = 1
    """Seeds trained together in this process (each fully independent)."""
    total_steps: int = 1_000_000
    """Environment steps per seed."""
    run_dir: str = "runs/default"
    """Directory for config, metrics, TensorBoard events, checkpoints, model and evaluation."""
    resume: bool = False
    """Continue a killed run from its last checkpoint (an error when there is none; on a finished run it
    does nothing and says so)."""
    force: bool = False
    """Start over in a run directory that holds a run: removes sensorppo's own files there (config, status,
    metrics, episodes, checkpoints, model, tb/, eval.csv, traces/) and prints them; keeps every other file,
    and refuses a directory sensorppo did not create (docs/training.md)."""
    trust_checkpoint: bool = False
    """With --resume: admit the earlier checkpoint formats' numpy types in a file of any format;
    loading stays torch.load(weights_only=True), so no setting runs code from a file (docs/security.md). Never
    recorded in config.json."""
    checkpoint_every: int = 5
    """Write a checkpoint every this many iterations (and at the end)."""
    keep_models_at: Annotated[tuple[int, ...], tyro.conf.arg(
        help_behavior_hint=lambda label: f"(default: {label})" if label else "(optional)")] = ()
    """Also keep the model (weights and normalization statistics, no optimizer state) at these steps, e.g.
    --keep-models-at 200000 500000: written to RUN_DIR/snapshots/model-STEP.pt at the end of the first
    iteration whose step count reaches STEP; read with evaluate/export --at STEP and sensorppo.load(at=STEP)."""
    progress: bool = True
    """Print a progress line (steps, steps/s, recent return, time left) each iteration."""
    tensorboard: bool = True
    """Write TensorBoard event files under RUN_DIR/tb."""
    device: str = "cpu"
    """Where the PPO update runs: cpu, cuda, cuda:N, or auto (CUDA when present). MuJoCo stays on the CPU;
    checkpoints carry no device, so a run moves freely between machines."""
    rollout_device: str = "auto"
    """Where the rollout policy runs: auto (per encoder: see docs/devices.md), cpu (a CPU copy of the weights,
    synced after each update), or device (the update's device)."""
    check_finite: bool = False
    """Also check the policy's mean, value and action for NaN/inf at every rollout step (env observations
    and rewards are always checked); a seed that fails is frozen, the others go on."""
    precision: Literal["fp32", "bf16"] = "fp32"
    """Encoder arithmetic: fp32, or bf16 autocast around the encoders in rollout and update (heads, losses,
    log-probs, advantages and optimizer state stay fp32)."""

    # ---- pipeline and policy ----
    normalize: Literal["cleanrl-continuous", "none"] = "cleanrl-continuous"
    """Observation and reward normalization: cleanrl-continuous (CleanRL ppo_continuous_action's running
    observation and return normalization, clipped to +-obs_clip / +-reward_clip; kept for Discrete action
    spaces too) or none (raw observations and rewards, as CleanRL's discrete ppo.py; still clipped)."""
    obs_clip: float = 10.0
    """Clip normalized observations to +-obs_clip."""
    reward_clip: float = 10.0
    """Clip normalized rewards to +-reward_clip."""
    init_log_std: float = 0.0
    """Initial state-independent log std of the Gaussian policy."""

    # ---- encoder ----
    arch: Annotated[EncoderConfig, tyro.conf.arg(name="")] = field(default_factory=EncoderConfig)
    """Encoder architecture settings."""

    def __post_init__(self) -> None:
        # The command line gives the kwargs as JSON text and the imports as a sequence: stored as dict and tuple.
        if isinstance(self.env_kwargs, str):
            object.__setattr__(self, "env_kwargs", parse_env_kwargs(self.env_kwargs))
        if self.env_kwargs == {}:  # no kwargs, written one way
            object.__setattr__(self, "env_kwargs", None)
        if isinstance(self.env_imports, list | tuple):
            object.__setattr__(self, "env_imports", tuple(self.env_imports))
        if isinstance(self.keep_models_at, str):  # "200000,500000" from Python or a spec
            object.__setattr__(self, "keep_models_at", parse_steps(self.keep_models_at, "keep_models_at"))
        if isinstance(self.keep_models_at, list):
            object.__setattr__(self, "keep_models_at", tuple(self.keep_models_at))
        if isinstance(self.failure, str):
            check_condition_name(self.failure)  # before it names a file to read
        if self.failure_file is None and is_condition_file(self.failure.split("+")[0]):
            object.__setattr__(self, "failure_file", read_condition_file(self.failure.split("+")[0]).to_record())
        validate(self)

    # ---- derived ----
    @property
    def seeds(self) -> list[int]:
        return list(range(self.seed, self.seed + self.num_seeds))

    @property
    def num_iterations(self) -> int:
        return self.total_steps // self.num_steps

    @property
    def env_spec(self) -> EnvSpec:
        """How to make this run's env: its id, the modules imported first and the constructor's kwargs."""
        return EnvSpec(self.env, self.env_imports, self.env_kwargs or {})

    @property
    def failure_settings(self) -> FailureSettings:
        """The training failure process: the condition, its overrides, the start mode, the fault mode and
        whether the mask is visible."""
        return FailureSettings(preset=self.failure, start=self.failure_start, env=self.env, fault=self.fault,
                               fault_scale=self.fault_scale, drift_kind=self.drift_kind,
                               drift_reset=self.drift_reset, mask_visible=self.mask_appended,
                               file=None if self.failure_file is None else ConditionFile.from_record(self.failure_file),
                               **{name: getattr(self, name) for name in OVERRIDE_NAMES})

    @property
    def mask_appended(self) -> bool:
        """Whether the policy sees the mask bits: append_mask, --no-mask-visible and a condition's +hidden
        must agree where given; by default True for the paper preset, False for cleanrl."""
        return resolve_mask_visible(default=self.preset == "paper", append_mask=self.append_mask,
                                    mask_visible=None if self.mask_visible else False,
                                    condition=parse_condition(self.failure).mask_visible)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        del d["trust_checkpoint"]  # a decision of the command, never part of what a run records
        # Written only when set, so a run with the default fault and visibility keeps the config.json it had
        # before these fields existed (and readers that predate them still load it).
        for name in OPTIONAL_FIELDS:
            if d[name] == _FIELD_DEFAULTS[name]:
                del d[name]
        return d

    def comparable(self) -> dict[str, Any]:
        """The fields that define the experiment (a resumed or rerun run must match these)."""
        d = self.to_dict()
        for key in ("resume", "force", "progress", "run_dir", "tensorboard", "checkpoint_every", "fast_env",
                    "device", "rollout_device", "check_finite", "adam_kernel"):
            d.pop(key)
        d.pop("env_workers", None)  # where the envs are stepped, not what they compute (absent when 1)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        """A config from plain values (config.json, a checkpoint, a grid job), each key's type checked."""
        d = dict(d)
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown config keys {sorted(unknown)}; known: {sorted(known)}")
        arch = d.pop("arch", {}) or {}
        _check_types(d, _hints(cls), "")
        if isinstance(arch, dict):
            arch_known = {f.name for f in dataclasses.fields(EncoderConfig)}
            bad = set(arch) - arch_known
            if bad:
                raise ValueError(f"unknown encoder settings {sorted(bad)}; known: {sorted(arch_known)}")
            _check_types(arch, _hints(EncoderConfig), "arch.")
            arch = EncoderConfig(**arch)
        elif not isinstance(arch, EncoderConfig):
            raise ValueError(f"key 'arch' must be an object of encoder settings, got {json.dumps(arch)[:60]}")
        return cls(arch=arch, **d)

    def save(self, path: Path) -> None:
        """Write the config as JSON, atomically (a reader sees the old file or the new one)."""
        from sensorppo.rundir import write_json

        write_json(path, self.to_dict(), sort_keys=True)

    @classmethod
    def from_record(cls, d: dict[str, Any]) -> TrainConfig:
        """A config as a run recorded it (config.json, a checkpoint): keys added later take the value such a
        run actually used (``adam_kernel``: foreach, the only kernel before the key existed).

        A record never makes sensorppo read a local file: a ``failure`` that names a condition file must
        come with the file's content (``failure_file``), as every run records it."""
        if not isinstance(d, dict):
            raise ValueError(f"a run's config must be a JSON object, got {type(d).__name__}")
        failure = d.get("failure", "paper")
        if isinstance(failure, str):
            check_condition_name(failure)
        if isinstance(failure, str) and is_condition_file(failure.split("+")[0]) and not d.get("failure_file"):
            raise ValueError(f"the record names the condition file {printable(failure, 80)!r} but holds no "
                             f"failure_file content; sensorppo does not read a local file because a record names "
                             f"it (the run is damaged or was not written by sensorppo)")
        return cls.from_dict({**RECORD_DEFAULTS, **d})

    @classmethod
    def load(cls, path: Path) -> TrainConfig:
        """The config in ``path`` (config.json); a torn file or a wrong-typed key is one error naming both."""
        return read_config(path)


@functools.lru_cache(maxsize=4)
def _hints(cls: type) -> dict[str, Any]:
    hints = typing.get_type_hints(cls, include_extras=False)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


def _check_types(values: dict[str, Any], hints: dict[str, Any], prefix: str) -> None:
    """A value of the wrong type (``"num_steps": "2048"``) is named with its key before anything uses it."""
    for key, value in values.items():
        if key in hints and not type_ok(value, hints[key]):
            raise ValueError(f"key '{prefix}{key}' must be {describe(hints[key])}, got {json.dumps(value)[:60]}")


MAX_SEEDS = 10_000
"""The most seeds one run trains (a larger count is a typo, or a file written to exhaust memory)."""
MAX_SEED = 2**31
"""Seeds (and seed + num_seeds) stay below this: every generator takes a 32-bit seed."""
MAX_TOTAL_STEPS = 10**12
MAX_NUM_STEPS = 1_000_000
MAX_ARCH_INT = 65_536
"""The largest integer encoder setting (hidden size, layers, heads, window, ...)."""

RECORD_DEFAULTS = {"adam_kernel": "foreach"}
"""Values of fields a recorded run predates (see ``TrainConfig.from_record``)."""
OPTIONAL_FIELDS = ("fault", "fault_scale", "drift_kind", "drift_reset", "mask_visible", "nan_as_failure",
                   "old_logprob", "failure_file",
                   "env_imports", "env_kwargs", "action_space", "normalize", "keep_models_at", "env_workers")
"""Fields left out of ``to_dict`` at their defaults (see there)."""
_FIELD_DEFAULTS = {f.name: f.default for f in dataclasses.fields(TrainConfig) if f.name in OPTIONAL_FIELDS}


def read_config(path: str | Path) -> TrainConfig:
    """A run's config from ``config.json`` (a run directory or the file), each key's type checked; a torn
    file or a wrong-typed key is one :class:`~sensorppo.rundir.RunDirError` naming the file and the key."""
    from sensorppo.rundir import CONFIG, RunDirError, read_json_object

    path = Path(path)
    if path.is_dir() or not path.name.endswith(".json"):
        path = path / CONFIG
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist (is {path.parent} a run directory written by "
                                f"sensorppo train or sensorppo grid?)")
    try:
        return TrainConfig.from_record(read_json_object(path))
    except RunDirError:
        raise
    except (TypeError, ValueError) as err:
        raise RunDirError(f"{path}: {err}") from None


_SHELL_CHARACTERS = set(";|&$`<>*?!\"'\\{}()[]#\n\r\t")


def check_condition_name(name: str, field_name: str = "failure") -> None:
    """A failure condition's name (a preset with modifiers, or a condition file's path): printable, with no
    shell characters, since it becomes file names (traces), table cells and suggested commands."""
    bad = sorted({c for c in name if not c.isprintable() or c in _SHELL_CHARACTERS})
    _check(not bad and len(name) <= 512,
           f"{field_name} {printable(name, 80)!r} holds characters a condition name never has "
           f"({' '.join(repr(c) for c in bad[:6]) or 'too long'}); allowed: letters, digits and . _ - + / @ : = , ~ "
           f"and spaces (a preset such as paper+hold, or a condition file's path)")


def parse_steps(text: str, name: str) -> tuple[int, ...]:
    """``"200000,500000"`` (commas or spaces) as a tuple of step counts; an error names ``name``."""
    parts = [p for p in re.split(r"[,\s]+", text.strip()) if p]
    try:
        return tuple(int(p.replace("_", "")) for p in parts)
    except ValueError:
        raise ValueError(f"{name} must be step counts separated by commas, e.g. 200000,500000; "
                         f"got {text!r}") from None


def check_snapshot_steps(steps: tuple[int, ...], total_steps: int) -> None:
    """``keep_models_at``: integers in [1, total_steps), strictly increasing (each names one snapshot)."""
    _check(isinstance(steps, tuple) and all(isinstance(s, int) and not isinstance(s, bool) for s in steps),
           f"keep_models_at (--keep-models-at) must be a list of step counts, got {steps!r}")
    for s in steps:
        _check(1 <= s < total_steps, f"keep_models_at (--keep-models-at) step {s} must be in [1, total_steps) = "
                                     f"[1, {total_steps}); the final model is model.pt")
    _check(list(steps) == sorted(set(steps)),
           f"keep_models_at (--keep-models-at) must list each step once, increasing; got {list(steps)}")


def _check(ok: bool, message: str) -> None:
    if not ok:
        raise ValueError(message)


def validate(cfg: TrainConfig) -> None:
    """Reject bad settings before any work starts, naming the field, its value and what is allowed."""
    _check(isinstance(cfg.env_imports, tuple) and all(isinstance(m, str) for m in cfg.env_imports),
           f"env_imports must be a list of module names, got {cfg.env_imports!r}")
    check_env_names(cfg.env, cfg.env_imports, cfg.env_kwargs)  # their shape; the env itself is made by train
    _check(isinstance(cfg.mask_visible, bool), f"mask_visible must be True or False, got {cfg.mask_visible!r}")
    _check(isinstance(cfg.nan_as_failure, bool),
           f"nan_as_failure (--nan-as-failure) must be True or False, got {cfg.nan_as_failure!r}")
    _check(isinstance(cfg.failure, str), f"failure must be a condition name, got {cfg.failure!r}")
    check_condition_name(cfg.failure)
    _ = cfg.failure_settings  # validates the condition, the overrides, the start, fault and visibility
    _check(cfg.seed >= 0, f"seed ({flag('seed')}) must be >= 0, got {cfg.seed} (seeds are non-negative integers)")
    _check(cfg.num_seeds >= 1, f"num_seeds must be >= 1, got {cfg.num_seeds}")
    _check(isinstance(cfg.env_workers, int) and 1 <= cfg.env_workers <= cfg.num_seeds,
           f"env_workers ({flag('env_workers')}) must be between 1 and num_seeds ({cfg.num_seeds}): each worker "
           f"process steps at least one seed's env; got {cfg.env_workers!r}")
    # Bounded before anything is sized from them (a record from elsewhere may hold any number).
    _check(cfg.num_seeds <= MAX_SEEDS, f"num_seeds ({flag('num_seeds')}) must be <= {MAX_SEEDS:,}, got "
                                       f"{cfg.num_seeds:,} (one process holds every seed's env and weights)")
    _check(cfg.seed + cfg.num_seeds <= MAX_SEED, f"seed ({flag('seed')}) + num_seeds must be <= {MAX_SEED:,}, got "
                                                 f"{cfg.seed:,} + {cfg.num_seeds:,} (seeds are 32-bit here)")
    _check(cfg.total_steps <= MAX_TOTAL_STEPS, f"total_steps ({flag('total_steps')}) must be <= "
                                               f"{MAX_TOTAL_STEPS:,}, got {cfg.total_steps:,}")
    _check(cfg.num_steps <= MAX_NUM_STEPS, f"num_steps ({flag('num_steps')}) must be <= {MAX_NUM_STEPS:,} per "
                                           f"rollout, got {cfg.num_steps:,} (the rollout buffer is sized from it)")
    _check(cfg.num_steps >= 1, f"num_steps must be >= 1, got {cfg.num_steps}")
    _check(
        cfg.total_steps >= cfg.num_steps,
        f"total_steps ({cfg.total_steps}) must be at least one rollout (num_steps = {cfg.num_steps})",
    )
    validate_ppo(cfg)
    _check(DEVICE_PATTERN.fullmatch(cfg.device) is not None,
           f"device must be cpu, cuda, cuda:N or auto, got {cfg.device!r}")
    _check(cfg.rollout_device in ("auto", "cpu", "device"),
           f"rollout_device must be auto, cpu or device, got {cfg.rollout_device!r}")
    _check(cfg.checkpoint_every >= 1, f"checkpoint_every must be >= 1, got {cfg.checkpoint_every}")
    check_snapshot_steps(cfg.keep_models_at, cfg.total_steps)
    for name, low in (("obs_clip", 0.0), ("reward_clip", 0.0)):
        value = getattr(cfg, name)
        _check(math.isfinite(value) and value > low,
               f"{name} ({flag(name)}) must be a finite number > {low:g}, got {value} (it clips normalized values "
               f"to +-{name})")
    _check(math.isfinite(cfg.init_log_std) and -20.0 <= cfg.init_log_std <= 5.0,
           f"init_log_std ({flag('init_log_std')}) must be a finite number in [-20, 5], got {cfg.init_log_std}")
    # Encoder sizes and rates are checked by the encoder's own config below; NaN, inf and sizes no network
    # here has (weights are allocated from them) by name here.
    for f in dataclasses.fields(cfg.arch):
        value = getattr(cfg.arch, f.name)
        if isinstance(value, float) and not math.isfinite(value):
            raise ValueError(f"arch.{f.name} ({flag(f.name)}) must be a finite number, got {value}")
        if isinstance(value, int) and not isinstance(value, bool) and abs(value) > MAX_ARCH_INT:
            raise ValueError(f"arch.{f.name} ({flag(f.name)}) must be at most {MAX_ARCH_INT:,}, got {value:,}")
    # Only the chosen encoder's knobs are checked (its config's own check); the encoder checks what depends
    # on the input size, and reports an unknown name with the known ones, when it is built.
    if cfg.encoder in known_encoders():
        encoder_config(cfg.encoder, cfg.arch).check()

"""Grid specs: TOML files describing a study, their validation, and their expansion into jobs.

A spec names the axes (``envs``, ``encoders``, ``failures``, ``seeds``), how many seeds share a
process (``seeds_per_job``), the training length (``total_steps``), any TrainConfig overrides
(``[train]``, with ``[train.arch]`` for the encoder), the evaluation (``[eval]``) and what each job
declares to its backend (``[resources]``: CPUs and GPUs per job). Everything is checked before any job
runs: unknown keys, unknown envs/encoders/failure presets, empty axes, wrongly typed values, and every
job's TrainConfig is constructed once. See docs/grid.md.
"""

from __future__ import annotations

import dataclasses
import difflib
import tomllib
import typing
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any

from sensorppo.grid.jobs import Job
from sensorppo.grid.spec_values import (  # the value checks of a spec's keys, and its error
    SpecError,
    _gpus,
    _int,
    _levels,
    _order,
    _per_encoder_ints,
    _steps,
    _str_list,
)
from sensorppo.typecheck import describe as _describe
from sensorppo.typecheck import type_ok as _type_ok

SPEC_KEYS = ("name", "description", "envs", "encoders", "failures", "seeds", "seed_start", "seeds_per_job",
             "seeds_per_job_by_encoder", "total_steps", "order", "train", "eval", "resources")
EVAL_KEYS = ("episodes", "failures", "seed", "sweep_availability", "at_steps", "at_episodes", "at_failures")
RESOURCE_KEYS = ("cpus_per_job", "gpus_per_job")
# TrainConfig fields the grid itself sets for every job.
GRID_OWNED = {
    "env": "the grid sets it from the envs axis",
    "encoder": "the grid sets it from the encoders axis",
    "failure": "the grid sets it from the failures axis",
    "seed": "the grid sets it from seeds / seed_start",
    "num_seeds": "the grid sets it from seeds_per_job",
    "total_steps": "set total_steps at the top level of the spec",
    "run_dir": "the grid sets it from --out",
    "resume": "the grid resumes interrupted jobs by itself",
    "force": "delete a job's directory to start it over",
    "trust_checkpoint": "pass sensorppo grid --trust-checkpoint (a decision of the command, never of the spec)",
}


MAX_SEEDS = 10_000
"""The most seeds a grid takes (a larger count is a typo, and would not fit in memory as a job list)."""


@dataclass(frozen=True)
class GridSpec:
    """A validated-shape grid: axes, per-job seed count, training overrides and evaluation."""

    name: str
    envs: tuple[str, ...]
    encoders: tuple[str, ...]
    failures: tuple[str, ...]
    seeds: tuple[int, ...]
    seeds_per_job: int = 1
    total_steps: int = 1_000_000
    seeds_per_job_by_encoder: dict[str, int] = field(default_factory=dict)
    """Per-encoder replacements of ``seeds_per_job`` (a slow encoder in smaller jobs that fit a time slot)."""
    train: dict[str, Any] = field(default_factory=dict)
    eval_episodes: int = 100
    eval_failures: tuple[str, ...] = ("none", "paper")
    eval_seed: int = 1_000_000
    eval_sweep: tuple[float, ...] = ()
    """``[eval] sweep_availability``: also evaluate the final model along this availability sweep."""
    eval_at_steps: tuple[int, ...] = ()
    """``[eval] at_steps``: also evaluate the models kept at these steps (the spec's ``[train] keep_models_at``)."""
    eval_at_episodes: int = 50
    eval_at_failures: tuple[str, ...] = ("none", "paper")
    order: str = "env"
    """Job order (:data:`ORDERS`)."""
    description: str = ""
    cpus_per_job: int = 1
    """CPUs each job declares (Ray num_cpus, Slurm cpus_per_task)."""
    gpus_per_job: float = 0.0
    """GPUs each job declares (Ray num_gpus, fractions share a GPU; Slurm GPUs per task, whole numbers)."""


# ---------------------------------------------------------------- loading


def shipped_specs() -> list[str]:
    """Names of the specs that ship with the package (``sensorppo/grid/specs/*.toml``)."""
    root = resources.files("sensorppo.grid") / "specs"
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".toml"))


def load_spec(spec: str | Path) -> GridSpec:
    """Load a shipped spec by name (``smoke``, ``paper``, ``laptop``) or a TOML file by path."""
    text_spec = str(spec)
    if text_spec in shipped_specs():
        text = (resources.files("sensorppo.grid") / "specs" / f"{text_spec}.toml").read_text()
        source = f"shipped spec {text_spec!r}"
        default_name = text_spec
    else:
        path = Path(text_spec)
        if not path.is_file():
            raise SpecError(f"spec {text_spec!r} is neither a shipped spec ({', '.join(shipped_specs())}) "
                            "nor an existing TOML file")
        text, source, default_name = path.read_text(), str(path), path.stem
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise SpecError(f"{source}: invalid TOML: {err}") from None
    return parse_spec(data, source=source, default_name=default_name)


def parse_seeds(value: Any, start: int = 1, source: str = "spec") -> tuple[int, ...]:
    """Seeds from a count (``8`` -> start..start+7), a list, or a CLI string ``"8"``, ``"1-8"``, ``"1,3"``."""
    if isinstance(value, str):
        text = value.strip()
        try:
            if "," in text:
                value = [int(v) for v in text.split(",") if v.strip()]
            elif "-" in text.lstrip("-"):
                lo, hi = (int(v) for v in text.split("-", 1))
                if hi < lo:
                    raise SpecError(f"{source}: seed range {text!r} is empty")
                _check_seed_count(hi - lo + 1, source)
                value = list(range(lo, hi + 1))
            else:
                value = int(text)
        except SpecError:
            raise
        except ValueError:
            raise SpecError(f"{source}: seeds {value!r} is not a count ('8'), a range ('1-8') or a list "
                            "('1,2,3')") from None
    if isinstance(value, int) and not isinstance(value, bool):
        if value < 1:
            raise SpecError(f"{source}: axis seeds is empty (count {value}); give a count >= 1 or a list")
        _check_seed_count(value, source)
        return tuple(range(start, start + value))
    if isinstance(value, list) and all(isinstance(v, int) and not isinstance(v, bool) for v in value):
        if not value:
            raise SpecError(f"{source}: axis seeds is empty; give a count >= 1 or a list of seeds")
        _check_seed_count(len(value), source)
        if len(set(value)) != len(value):
            raise SpecError(f"{source}: seeds lists a seed twice: {value}")
        negative = [v for v in value if v < 0]
        if negative:
            raise SpecError(f"{source}: seeds must be integers >= 0 (as train's --seed), got {negative[:5]}")
        return tuple(sorted(value))
    raise SpecError(f"{source}: seeds must be a count or a list of integers, got {value!r}")


def _check_seed_count(count: int, source: str) -> None:
    """Refuse a seed count no grid runs before any list of that size is built."""
    if count > MAX_SEEDS:
        raise SpecError(f"{source}: {count:,} seeds is more than a grid takes (at most {MAX_SEEDS:,}); "
                        "give a count such as 8, a range such as 1-8 or a list")


def check_name(name: Any, source: str) -> str:
    """A spec name is one path component (the default grid directory is runs/grid-<name>)."""
    if not isinstance(name, str) or not name.strip() or name in (".", "..") or any(c in name for c in "/\\\0"):
        raise SpecError(f"{source}: name must be one path component (letters, digits, '-', '_', '.'; no '/' "
                        f"and not '..'), got {name!r}")
    return name


def parse_spec(data: dict[str, Any], source: str = "spec", default_name: str = "grid") -> GridSpec:
    """Check a spec's keys and value shapes and build a :class:`GridSpec` (names are checked later)."""
    unknown = sorted(set(data) - set(SPEC_KEYS))
    if unknown:
        raise SpecError(f"{source}: unknown key(s) {unknown}; known top-level keys: {', '.join(SPEC_KEYS)}")
    for axis in ("envs", "encoders", "failures", "seeds"):
        if axis not in data:
            raise SpecError(f"{source}: missing axis {axis!r}")
    train = data.get("train", {})
    if not isinstance(train, dict):
        raise SpecError(f"{source}: [train] must be a table of TrainConfig fields, got {train!r}")
    ev = data.get("eval", {})
    if not isinstance(ev, dict):
        raise SpecError(f"{source}: [eval] must be a table, got {ev!r}")
    bad_eval = sorted(set(ev) - set(EVAL_KEYS))
    if bad_eval:
        raise SpecError(f"{source}: unknown [eval] key(s) {bad_eval}; known: {', '.join(EVAL_KEYS)}")
    res = data.get("resources", {})
    if not isinstance(res, dict):
        raise SpecError(f"{source}: [resources] must be a table ({', '.join(RESOURCE_KEYS)}), got {res!r}")
    bad_res = sorted(set(res) - set(RESOURCE_KEYS))
    if bad_res:
        raise SpecError(f"{source}: unknown [resources] key(s) {bad_res}; known: {', '.join(RESOURCE_KEYS)}")
    return GridSpec(
        name=check_name(data.get("name", default_name), source),
        description=str(data.get("description", "")),
        envs=_str_list(data["envs"], "envs", source),
        encoders=_str_list(data["encoders"], "encoders", source),
        failures=_str_list(data["failures"], "failures", source),
        seeds=parse_seeds(data["seeds"], _int(data.get("seed_start", 1), "seed_start", source, 0), source),
        seeds_per_job=_int(data.get("seeds_per_job", 1), "seeds_per_job", source, 1),
        total_steps=_int(data.get("total_steps", 1_000_000), "total_steps", source, 1),
        seeds_per_job_by_encoder=_per_encoder_ints(data.get("seeds_per_job_by_encoder", {}),
                                                   "seeds_per_job_by_encoder", source),
        train=_check_train_table(train, source),
        eval_episodes=_int(ev.get("episodes", 100), "eval.episodes", source, 0),
        eval_failures=_str_list(ev.get("failures", ["none", "paper"]), "eval.failures", source),
        eval_seed=_int(ev.get("seed", 1_000_000), "eval.seed", source, 0),
        eval_sweep=_levels(ev.get("sweep_availability", []), "eval.sweep_availability", source),
        eval_at_steps=_steps(ev.get("at_steps", []), "eval.at_steps", source,
                             train.get("keep_models_at", [])),
        eval_at_episodes=_int(ev.get("at_episodes", 50), "eval.at_episodes", source, 1),
        eval_at_failures=_str_list(ev.get("at_failures", ["none", "paper"]), "eval.at_failures", source),
        order=_order(data.get("order", "env"), source),
        cpus_per_job=_int(res.get("cpus_per_job", 1), "resources.cpus_per_job", source, 1),
        gpus_per_job=_gpus(res.get("gpus_per_job", 0), "resources.gpus_per_job", source),
    )


# ---------------------------------------------------------------- train table checks


def _train_fields() -> tuple[dict[str, Any], dict[str, Any]]:
    """Resolved type hints of TrainConfig and EncoderConfig fields."""
    from sensorppo.config import TrainConfig
    from sensorppo.encoders import EncoderConfig

    hints = typing.get_type_hints(TrainConfig)
    arch_hints = typing.get_type_hints(EncoderConfig)
    return ({f.name: hints[f.name] for f in dataclasses.fields(TrainConfig)},
            {f.name: arch_hints[f.name] for f in dataclasses.fields(EncoderConfig)})


def _check_train_table(train: dict[str, Any], source: str) -> dict[str, Any]:
    """Reject unknown or grid-owned keys and wrongly typed values of ``[train]``/``[train.arch]``."""
    fields, arch_fields = _train_fields()
    for key, value in train.items():
        if key in GRID_OWNED:
            raise SpecError(f"{source}: [train] cannot set {key!r}: {GRID_OWNED[key]}")
        if key not in fields:
            known = sorted(set(fields) - set(GRID_OWNED))
            raise SpecError(f"{source}: unknown [train] key {key!r}{_close(key, known)}; "
                            f"known: {', '.join(known)}")
        if key == "arch":
            if not isinstance(value, dict):
                raise SpecError(f"{source}: [train.arch] must be a table of EncoderConfig fields")
            for akey, avalue in value.items():
                if akey not in arch_fields:
                    hint = _close(akey, arch_fields)
                    raise SpecError(f"{source}: unknown [train.arch] key {akey!r}{hint}; "
                                    f"known: {', '.join(sorted(arch_fields))}")
                if not _type_ok(avalue, arch_fields[akey]):
                    raise SpecError(f"{source}: train.arch.{akey} = {avalue!r} is not "
                                    f"{_describe(arch_fields[akey])}")
        elif not _type_ok(value, fields[key]):
            raise SpecError(f"{source}: train.{key} = {value!r} is not {_describe(fields[key])}")
    return train


def _close(word: str, options: Iterable[str]) -> str:
    match = difflib.get_close_matches(word, list(options), n=1)
    return f" (did you mean {match[0]!r}?)" if match else ""


# ---------------------------------------------------------------- overrides


def parse_set(item: str) -> tuple[list[str], Any]:
    """``key=value`` -> (key path, value); the value is read as TOML (numbers, booleans, lists) or text."""
    if "=" not in item:
        raise SpecError(f"--set {item!r}: expected key=value, e.g. learning_rate=1e-4 or arch.hidden_size=64")
    key, text = item.split("=", 1)
    path = [p for p in key.strip().split(".") if p]
    if path and path[0] == "train":
        path = path[1:]
    if not path:
        raise SpecError(f"--set {item!r}: empty key")
    try:
        value = tomllib.loads(f"v = {text.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = text.strip()
    return path, value


def with_overrides(
    spec: GridSpec,
    *,
    envs: Sequence[str] | None = None,
    encoders: Sequence[str] | None = None,
    failures: Sequence[str] | None = None,
    seeds: str | int | list[int] | None = None,
    seeds_per_job: int | None = None,
    total_steps: int | None = None,
    sets: Sequence[str] = (),
    cpus_per_job: int | None = None,
    gpus_per_job: float | None = None,
) -> GridSpec:
    """Apply command-line overrides (axes and resources replace the spec's; ``sets`` edit [train]/[eval])."""
    src = "command line"

    def split(values: Sequence[str]) -> list[str]:  # accept both "--envs a b" and "--envs a,b"
        return [v.strip() for item in values for v in item.split(",") if v.strip()]

    changes: dict[str, Any] = {}
    if envs is not None:
        changes["envs"] = _str_list(split(envs), "--envs", src)
    if encoders is not None:
        changes["encoders"] = _str_list(split(encoders), "--encoders", src)
    if failures is not None:
        changes["failures"] = _str_list(split(failures), "--failures", src)
    if seeds is not None:
        start = spec.seeds[0] if spec.seeds else 1
        changes["seeds"] = parse_seeds(seeds, start, src)
    if seeds_per_job is not None:  # one size for every encoder
        changes["seeds_per_job"] = _int(seeds_per_job, "--seeds-per-job", src, 1)
        changes["seeds_per_job_by_encoder"] = {}
    if total_steps is not None:
        changes["total_steps"] = _int(total_steps, "--total-steps", src, 1)
    if cpus_per_job is not None:
        changes["cpus_per_job"] = _int(cpus_per_job, "--cpus-per-job", src, 1)
    if gpus_per_job is not None:
        changes["gpus_per_job"] = _gpus(gpus_per_job, "--gpus-per-job", src)
    train = {k: (dict(v) if isinstance(v, dict) else v) for k, v in spec.train.items()}
    for item in sets:
        path, value = parse_set(item)
        if path[0] == "eval":
            if len(path) != 2 or path[1] not in EVAL_KEYS:
                raise SpecError(f"--set {item!r}: eval keys are {', '.join('eval.' + k for k in EVAL_KEYS)}")
            key = {"episodes": "eval_episodes", "failures": "eval_failures", "seed": "eval_seed"}[path[1]]
            if path[1] == "failures":
                changes[key] = _str_list(value if isinstance(value, list) else split([str(value)]),
                                         "eval.failures", src)
            else:
                changes[key] = _int(value, f"eval.{path[1]}", src, 0)
        elif len(path) == 1:
            train[path[0]] = value
        elif len(path) == 2 and path[0] == "arch":
            train.setdefault("arch", {})
            if not isinstance(train["arch"], dict):
                raise SpecError(f"--set {item!r}: train.arch is not a table")
            train["arch"][path[1]] = value
        else:
            raise SpecError(f"--set {item!r}: keys are TrainConfig fields, arch.<field> or eval.<field>")
    changes["train"] = _check_train_table(train, f"{src} --set")
    return replace(spec, **changes)


# ---------------------------------------------------------------- names and expansion


def known_failures() -> list[str]:
    """Names of the failure presets (``sensorppo.failure.presets.preset_names``); a failures entry is a
    condition ``PRESET[+MODIFIER...]`` such as ``paper+hold`` (``sensorppo.failure.settings.parse_condition``)."""
    from sensorppo.failure.presets import preset_names

    return preset_names()


def check_names(spec: GridSpec) -> None:
    """Every env is registered in gymnasium (after ``[train] env_imports`` and a ``MODULE:ENV_ID`` env's
    module are imported), every encoder and failure preset exists."""
    from sensorppo.encoders import known_encoders
    from sensorppo.envs.custom import EnvSpec, allow_spec, check_env_names, resolve_env

    imports = spec.train.get("env_imports", [])
    if not isinstance(imports, list | tuple) or not all(isinstance(m, str) for m in imports):
        raise SpecError(f"train.env_imports = {imports!r} is not a list of module names (e.g. [\"my_robot_env\"])")
    for env in spec.envs:
        try:
            check_env_names(env, imports, spec.train.get("env_kwargs"))
            allow_spec(EnvSpec(env, tuple(imports)))  # the spec is the user's own file
            resolve_env(EnvSpec(env, tuple(imports)), import_flag="[train] env_imports =")
        except ValueError as err:
            raise SpecError(str(err)) from None
    encoders = known_encoders()
    for enc in (*spec.encoders, *spec.seeds_per_job_by_encoder):
        if enc not in encoders:
            raise SpecError(f"unknown encoder {enc!r}; known encoders: {', '.join(encoders)}")
    from sensorppo.failure.condition_file import is_condition_file
    from sensorppo.failure.settings import FailureSettings

    presets = known_failures()
    for what, names in (("failure", spec.failures),
                        ("eval failure", tuple(_training_side(n) for n in spec.eval_failures)),
                        ("eval at_failure", tuple(_training_side(n) for n in spec.eval_at_failures))):
        for name in names:
            if name.split("+")[0] not in presets and not is_condition_file(name.split("+")[0]):
                raise SpecError(f"unknown {what} preset {name!r}; known presets: {', '.join(presets)}")
            for env in spec.envs:  # parses the modifiers; checks presets defined by an env's layout
                try:
                    FailureSettings(preset=name, env=env)
                except ValueError as err:
                    raise SpecError(f"{what} condition {name!r}: {err}") from None


UNANNOUNCED = "unannounced"
"""The evaluation-side modifier (mask bits fed as ones): allowed in [eval] failures, never in training."""


def _training_side(condition: str) -> str:
    """``paper+hold`` for ``paper+hold+unannounced``: the part of an evaluation condition training knows."""
    return "+".join(p for p in condition.split("+") if p != UNANNOUNCED)


def seeds_per_job(spec: GridSpec, encoder: str) -> int:
    """How many seeds one job of ``encoder`` trains (``seeds_per_job_by_encoder``, else ``seeds_per_job``)."""
    return spec.seeds_per_job_by_encoder.get(encoder, spec.seeds_per_job)


def seed_chunks(seeds: Sequence[int], per_job: int) -> list[tuple[int, int]]:
    """Split seeds into contiguous (first, count) runs of at most ``per_job`` (a job trains a seed range)."""
    chunks: list[list[int]] = []
    for s in sorted(seeds):
        if chunks and len(chunks[-1]) < per_job and s == chunks[-1][-1] + 1:
            chunks[-1].append(s)
        else:
            chunks.append([s])
    return [(c[0], len(c)) for c in chunks]


def expand_jobs(spec: GridSpec, out: str | Path, check: bool = True) -> list[Job]:
    """All jobs of ``spec`` under grid directory ``out``, each with a constructed (validated) TrainConfig."""
    from sensorppo.config import TrainConfig

    if check:
        check_names(spec)
    out = Path(out)
    jobs = []
    if spec.order == "failure":
        cells = [(env, enc, fail) for fail in spec.failures for env in spec.envs for enc in spec.encoders]
    else:
        cells = [(env, enc, fail) for env in spec.envs for enc in spec.encoders for fail in spec.failures]
    for env, encoder, failure in cells:
        env_dir = env.replace("/", "_").replace(":", "_")
        for first, count in seed_chunks(spec.seeds, seeds_per_job(spec, encoder)):
            failure_dir = failure.replace("/", "_").replace("\\", "_")  # a condition file's path
            name = f"{env_dir}/{encoder}/{failure_dir}/seeds-{first}-{first + count - 1}"
            values = {**spec.train, "env": env, "encoder": encoder, "failure": failure,
                      "seed": first, "num_seeds": count, "total_steps": spec.total_steps,
                      "run_dir": str(out / name)}
            try:
                cfg = TrainConfig.from_dict(values)
            except (TypeError, ValueError) as err:
                raise SpecError(f"job {name}: invalid training config: {err}") from None
            for condition in (*spec.eval_failures, *spec.eval_at_failures):  # +hidden on a policy that sees the mask
                try:
                    if condition.split("+").count(UNANNOUNCED) and not cfg.mask_appended:
                        raise ValueError("+unannounced needs a policy that sees the mask bits")
                    cfg.failure_settings.under(_training_side(condition))
                except ValueError as err:
                    raise SpecError(f"job {name}: eval failure {condition!r}: {err}") from None
            jobs.append(Job(name=name, run_dir=str(out / name), config=cfg.to_dict(),
                            eval_failures=spec.eval_failures, eval_episodes=spec.eval_episodes,
                            eval_seed=spec.eval_seed, eval_sweep=spec.eval_sweep,
                            eval_at_steps=spec.eval_at_steps, eval_at_episodes=spec.eval_at_episodes,
                            eval_at_failures=spec.eval_at_failures))
    return jobs

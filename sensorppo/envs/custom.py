"""Envs of the user's own: ``MODULE:ENV_ID`` names, modules imported first, constructor keyword arguments.

An env is named in one of two ways, everywhere sensorppo takes one (train, evaluate, grid specs, bound,
``sensorppo failure --env``, the policy API):

- a registered gymnasium id (``Hopper-v4``), possibly registered by a module imported first
  (``--env-import MODULE``, repeatable: a module that calls ``gymnasium.register`` on import);
- gymnasium's own ``MODULE:ENV_ID`` form: ``MODULE`` is imported, then ``ENV_ID`` is made.

``--env-kwargs`` (a JSON object) is passed to the env's constructor, ``gymnasium.make(ENV_ID, **kwargs)``.
A run records the three in its config.json (``env``, ``env_imports``, ``env_kwargs``), and every command
that makes the run's env again does the same imports with the same arguments (:class:`EnvSpec`).
The modules must be importable where the env is made (installed, or their folder on ``PYTHONPATH``).

A record never makes sensorppo import a module: importing runs the module's code, and a run directory may
come from anyone. A module is imported only once the user has named it in this process
(:func:`allow_env_imports`: ``--env-import MODULE`` or ``MODULE:ENV_ID`` on the command line, a config built in
Python, ``env_imports=`` in the policy API); a recorded one that was not named is refused with the flag to add.
"""

from __future__ import annotations

import difflib
import importlib
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import tyro

GUIDE = "docs/custom-envs.md"
"""Where the custom-env workflow is documented (named in the errors)."""

ENV_KWARGS_FLAG = tyro.constructors.PrimitiveConstructorSpec(
    nargs=1, metavar="JSON", instance_from_str=lambda args: args[0],  # parsed by the config, with a clear error
    is_instance=lambda value: value is None or isinstance(value, dict | str),
    str_from_instance=lambda value: [value if isinstance(value, str) else json.dumps(value) if value else "None"])
"""``--env-kwargs JSON``: the flag takes JSON text, which the config parses (:func:`parse_env_kwargs`) into
the object it stores."""


@dataclass(frozen=True)
class EnvSpec:
    """How to make an env: its ``id`` (a registered id or ``MODULE:ENV_ID``), the ``imports`` done first
    and the constructor's keyword arguments ``kwargs``. ``str(spec)`` is the id, for messages."""

    id: str
    imports: tuple[str, ...] = ()
    kwargs: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "imports", tuple(self.imports))
        object.__setattr__(self, "kwargs", dict(self.kwargs or {}))

    def __str__(self) -> str:
        return self.id

    def __hash__(self) -> int:  # kwargs is a dict: hash its JSON (kwargs are JSON values by construction)
        return hash((self.id, self.imports, json.dumps(self.kwargs, sort_keys=True, default=repr)))

    @classmethod
    def of(cls, env: str | EnvSpec) -> EnvSpec:
        """``env`` as a spec (a plain id has no imports and no kwargs)."""
        return env if isinstance(env, EnvSpec) else cls(env)

    @property
    def module(self) -> str | None:
        """The ``MODULE`` of a ``MODULE:ENV_ID`` id, else None."""
        return self.id.split(":", 1)[0] if ":" in self.id else None

    @property
    def registered_id(self) -> str:
        """The id gymnasium's registry holds (``ENV_ID`` of ``MODULE:ENV_ID``)."""
        return self.id.split(":", 1)[1] if ":" in self.id else self.id


def _module_name_ok(name: str) -> bool:
    return isinstance(name, str) and bool(name) and all(part.isidentifier() for part in name.split("."))


def check_env_names(env: str, imports: Sequence[str] = (), kwargs: Any = None) -> None:
    """The shape of an env's name, imports and kwargs, without importing anything (config validation)."""
    if not isinstance(env, str) or not env.strip():
        raise ValueError(f"env must be a gymnasium env id (e.g. Hopper-v4) or MODULE:ENV_ID, got {env!r}")
    if ":" in env:
        module, _, env_id = env.partition(":")
        if not _module_name_ok(module) or not env_id or ":" in env_id:
            raise ValueError(f"env {env!r}: the MODULE:ENV_ID form needs a module name (dotted identifiers, "
                             f"e.g. my_robot_env) and one env id after the ':' (e.g. my_robot_env:MyRobot-v0)")
    for name in imports:
        if not _module_name_ok(name):
            raise ValueError(f"env_imports (--env-import): {name!r} is not a module name (dotted identifiers, "
                             f"e.g. my_robot_env or my_package.envs)")
    if kwargs is not None:
        check_kwargs(kwargs)


def check_kwargs(kwargs: Any, flag: str = "env_kwargs (--env-kwargs)") -> dict[str, Any]:
    """``kwargs`` as constructor keyword arguments: a JSON object whose values config.json can hold."""
    if not isinstance(kwargs, dict):
        raise ValueError(f"{flag} must be a JSON object of the env constructor's keyword arguments "
                         f"(e.g. '{{\"mass\": 2.0}}'), got {type(kwargs).__name__} {_short(kwargs)}")
    bad = [k for k in kwargs if not isinstance(k, str) or not k.isidentifier()]
    if bad:
        raise ValueError(f"{flag}: keys must be keyword-argument names, got {bad[0]!r}")
    try:  # it goes into config.json, which must read back as the same values (no NaN, no objects)
        json.dumps(kwargs, allow_nan=False)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{flag} must hold JSON values only (numbers, strings, booleans, null, lists, "
                         f"objects; no NaN or inf): {err}") from None
    return kwargs


def parse_env_kwargs(text: str, flag: str = "--env-kwargs") -> dict[str, Any]:
    """The JSON object ``text`` (a command-line value) as a dict; one clear error for bad JSON or a non-object."""
    try:
        value = json.loads(text, parse_constant=_no_constant)
    except json.JSONDecodeError as err:
        raise ValueError(f"{flag} must be a JSON object, e.g. '{{\"mass\": 2.0}}'; {_short(text)} is not JSON "
                         f"({err.msg} at character {err.pos})") from None
    except ValueError as err:
        raise ValueError(f"{flag}: {err}") from None
    return check_kwargs(value, flag)


def _no_constant(name: str) -> float:
    raise ValueError(f"{name} is not a JSON number (config.json could not hold it)")


def _short(value: Any, limit: int = 60) -> str:
    text = value if isinstance(value, str) else json.dumps(value, default=repr)
    text = repr(text) if isinstance(value, str) else text
    return text if len(text) <= limit else text[: limit - 3] + "..."


_ALLOWED_IMPORTS: set[str] = set()
"""Modules the user named in this process (see the module docstring)."""


class EnvImportRefused(ValueError):
    """An env needs a module the user has not named: sensorppo does not import it on a record's word."""


def allow_env_imports(names: Sequence[str] | str | None) -> None:
    """Let this process import ``names`` (modules the user named, or the ``MODULE`` of a ``MODULE:ENV_ID``)."""
    if names is None:
        return
    for name in [names] if isinstance(names, str) else names:
        if _module_name_ok(name):
            _ALLOWED_IMPORTS.add(name)


def allow_spec(spec: str | EnvSpec) -> None:
    """Allow what ``spec`` imports: for a spec the user gave (flags, a grid spec, a config made in Python)."""
    spec = EnvSpec.of(spec)
    allow_env_imports(spec.imports)
    allow_env_imports(spec.module)


def needed_imports(spec: str | EnvSpec) -> list[str]:
    """The modules making ``spec`` imports: its ``imports``, then the ``MODULE`` of ``MODULE:ENV_ID``."""
    spec = EnvSpec.of(spec)
    return [*spec.imports, *([spec.module] if spec.module else [])]


def check_imports_named(spec: str | EnvSpec, import_flag: str = "--env-import") -> None:
    """:class:`EnvImportRefused` when ``spec`` would import a module the user has not named in this process."""
    missing = [m for m in needed_imports(spec) if m not in _ALLOWED_IMPORTS]
    if missing:
        flags = " ".join(f"{import_flag} {m}" for m in missing)
        raise EnvImportRefused(
            f"env {EnvSpec.of(spec).id}: the run records that its env needs the module(s) {', '.join(missing)}; "
            f"sensorppo does not import a module because a file says so (importing runs its code). If you trust "
            f"it, add {flags} (Python: env_imports={missing!r})")


def import_env_module(name: str, how: str) -> None:
    """Import ``name`` (``how`` says who asked: a flag or the env id); its failure is one line naming it."""
    try:
        importlib.import_module(name)
    except Exception as err:  # a module that fails to import, for any reason, is the user's input to fix
        first = str(err).strip().splitlines()[0] if str(err).strip() else ""
        hint = ""
        if isinstance(err, ModuleNotFoundError) and err.name is not None and name.startswith(err.name):
            hint = " (is it installed, or is the folder that holds it on PYTHONPATH?)"
        raise ValueError(f"could not import env module {name!r} ({how}): {type(err).__name__}: {first}{hint}") from None


def resolve_env(env: str | EnvSpec, import_flag: str = "--env-import") -> str:
    """Do ``env``'s imports and return the registered id to make; an id still unknown is an error listing
    close matches and how to register it (``import_flag``: how the caller's user names imports)."""
    spec = EnvSpec.of(env)
    check_imports_named(spec, import_flag)
    for name in spec.imports:
        import_env_module(name, f"{import_flag} {name}")
    if spec.module is not None:
        import_env_module(spec.module, f"from env {spec.id}")
    env_id = spec.registered_id
    if env_id not in gym.envs.registry:
        raise ValueError(unknown_env_message(spec, import_flag))
    return env_id


def unknown_env_message(spec: EnvSpec, import_flag: str = "--env-import") -> str:
    """Why ``spec``'s id is not registered, with the close matches and the two ways to register one."""
    env_id = spec.registered_id
    close = difflib.get_close_matches(env_id, list(gym.envs.registry), n=3, cutoff=0.6)
    similar = f" (did you mean {close[0]!r}?)" if close else ""
    similar += f" (also close: {', '.join(close[1:])})" if len(close) > 1 else ""
    imported = [*spec.imports, *([spec.module] if spec.module else [])]
    after = f" after importing {', '.join(imported)}" if imported else ""
    return (f"unknown env {env_id!r}{similar}: not registered with gymnasium{after} (e.g. Hopper-v4, "
            f"HalfCheetah-v4, Walker2d-v4, Ant-v4); for an env of your own, import the module that registers it "
            f"({import_flag} MODULE) or name it MODULE:ENV_ID ({GUIDE})")


def make_gym_env(env: str | EnvSpec, **extra: Any) -> gym.Env:
    """``gymnasium.make`` of ``env`` after its imports, with its kwargs (and ``extra``, e.g. ``render_mode``)."""
    spec = EnvSpec.of(env)
    env_id = resolve_env(spec)
    kwargs = {**spec.kwargs, **extra}
    try:
        made = gym.make(env_id, **kwargs)
    except Exception as err:
        # The user's kwargs are the likely cause of any error: name the env, the kwargs and the flag.
        # Without kwargs only a ValueError (a value the env refuses) is named; anything else keeps its traceback.
        if not spec.kwargs and not isinstance(err, ValueError):
            raise
        first = (str(err).strip().splitlines() or [""])[0]
        kwargs = json.dumps(spec.kwargs)
        if isinstance(err, TypeError):  # a keyword it does not take
            raise ValueError(f"env {spec.id}: its constructor refused env_kwargs (--env-kwargs) {kwargs}: "
                             f"{first}") from None
        given = f"with env_kwargs (--env-kwargs) {kwargs}" if spec.kwargs else "without env_kwargs (--env-kwargs)"
        raise ValueError(f"env {spec.id}: its constructor raised {type(err).__name__} {given}: {first}") from None
    try:
        check_observation_space(made.observation_space, spec.id)
    except ValueError:
        made.close()
        raise
    return made


def check_observation_space(space: gym.Space, env_id: str) -> None:
    """A flat (1-D) Box observation, else one line naming the space and how to flatten it."""
    if isinstance(space, gym.spaces.Box) and len(space.shape) == 1:
        return
    kind = type(space).__name__ if not isinstance(space, gym.spaces.Box) else f"Box of shape {space.shape}"
    hint = ""
    if isinstance(space, gym.spaces.Dict | gym.spaces.Tuple | gym.spaces.Box):
        hint = (": flatten it with gymnasium.wrappers.FlattenObservation, e.g. register an entry point that "
                "returns FlattenObservation(YourEnv(**kwargs)) (docs/training.md, custom envs)")
    shown = str(space) if len(str(space)) <= 100 else str(space)[:97] + "..."
    raise ValueError(f"env {env_id}: observation space must be a flat Box, got a {kind} ({shown}){hint}")


def record_fields(spec: EnvSpec) -> dict[str, Any]:
    """What a file records of ``spec`` beyond its id (``env_imports``, ``env_kwargs``; nothing for a plain id)."""
    out: dict[str, Any] = {}
    if spec.imports:
        out["env_imports"] = list(spec.imports)
    if spec.kwargs:
        out["env_kwargs"] = dict(spec.kwargs)
    return out


__all__ = ["EnvImportRefused", "EnvSpec", "allow_env_imports", "allow_spec", "check_env_names",
           "check_imports_named", "check_kwargs", "check_observation_space", "import_env_module", "make_gym_env",
           "needed_imports", "parse_env_kwargs", "record_fields", "resolve_env", "unknown_env_message"]

"""Command-line parsing with tyro, every usage error reported as one line (exit status 2).

tyro draws its parse errors (unknown flag, bad value, missing argument) in boxed panels. The ``sensorppo``
command reports every error as one line, ``sensorppo COMMAND: error: ...``: :func:`parse` turns tyro's
parse failures into :class:`UsageError` with such a line, and :func:`sensorppo.cli.main` prints it.
``--help`` is tyro's, untouched.

The hook into tyro's errors (``tyro._errors.on_parse_error``) is marked experimental by tyro; where it
is missing, tyro's own panel is printed instead (still exit status 2).
"""

from __future__ import annotations

import contextlib
import difflib
import io
import re
from collections.abc import Iterator, Sequence
from typing import Any, TypeVar

import tyro

T = TypeVar("T")


def empty_default_hint(label: str) -> str:
    """The help's default note: ``(default: LABEL)``, or ``(optional)`` for an empty default, where tyro
    would print ``(default: )``."""
    return f"(default: {label})" if label else "(optional)"


EMPTY_DEFAULT = tyro.conf.arg(help_behavior_hint=empty_default_hint)
"""``Annotated`` marker for a list-valued flag whose default is empty (see :func:`empty_default_hint`)."""


class UsageError(Exception):
    """Bad command-line input, as one line; ``sensorppo`` prints it and exits with status 2."""


def parse(cls: type[T], args: Sequence[str], prog: str, default: T | None = None) -> T:
    """``tyro.cli(cls, args=args, prog=prog)``, raising :class:`UsageError` (one line) on bad input.

    ``default``: an instance whose values stand where a flag is not given (a stored run's config)."""
    args = list(args)
    with _on_parse_error(lambda event: _raise_usage(event, cls, prog)):
        if default is not None:
            return tyro.cli(cls, args=args, prog=prog, default=default)
        return tyro.cli(cls, args=args, prog=prog)


def flag_given(args: Sequence[str], flag: str) -> bool:
    """Whether ``flag`` (``--env-import``) is among ``args``, as ``--flag``, ``--flag=VALUE`` or with
    underscores (``--env_import``)."""
    want = flag.replace("_", "-")
    return any(a.split("=", 1)[0].replace("_", "-") == want for a in args if a.startswith("--"))


@contextlib.contextmanager
def _on_parse_error(hook: Any) -> Iterator[None]:
    try:
        from tyro._errors import on_parse_error
    except ImportError:  # a tyro without the hook: its own panels, still exit status 2
        yield
        return
    with on_parse_error(hook):
        yield


def _raise_usage(event: Any, cls: type, prog: str) -> None:
    text = describe(event, cls, prog)
    if _value_rejected(event):  # a setting's own check said what is wrong and allowed: no hint to add
        raise UsageError(text)
    raise UsageError(f"{text}; `{prog} --help` lists the options")


def _value_rejected(event: Any) -> bool:
    """A parsed value refused by the dataclass's validation (a condition file's mistakes, a range), not a
    flag misused: a bad number is a misused flag, any other message is the validation's own."""
    from tyro import _errors as e

    if not isinstance(event, e.InstantiationFailure):
        return False
    message = " ".join(str(event.message).split())
    return not (event.argument is not None and _BAD_NUMBER.match(message))


_BAD_NUMBER = re.compile(r"(?:invalid literal for (\w+)\(\)(?: with base \d+)?|could not convert string "
                         r"to (\w+)): (.*)")


def _name(arg: Any) -> str:
    """An argument as the user writes it: its flag(s), or a positional's metavar (RUN_DIR)."""
    if arg.is_positional():
        return str(arg.lowered.metavar or arg.display_name())
    return str(arg.display_name())


def describe(event: Any, cls: type, prog: str) -> str:
    """One line for a tyro parse-error event."""
    from tyro import _errors as e

    if isinstance(event, e.MissingArgs):
        names = [_name(a.arg) for a in event.missing_arguments]
        text = f"missing required argument{'s' if len(names) != 1 else ''} {', '.join(names)}"
        if event.unrecognized_tokens:
            text += f"; unrecognized: {' '.join(event.unrecognized_tokens)}"
        return text
    if isinstance(event, e.UnrecognizedArgs):
        flags = [t for t in event.tokens if t.startswith("-")] or list(event.tokens)
        known = _known_flags(cls, prog)
        hints = [f"{t} (did you mean {', '.join(m)}?)" if (m := difflib.get_close_matches(t.split("=")[0], known,
                                                                                           n=2, cutoff=0.8))
                 else t for t in flags]
        return f"unrecognized argument{'s' if len(flags) != 1 else ''}: {', '.join(hints)}"
    if isinstance(event, e.InvalidChoice):
        return f"{_name(event.argument)}: invalid choice {event.value!r}; choose from {', '.join(event.choices)}"
    if isinstance(event, e.BadValue):
        if event.offending_value is not None:
            return f"{_name(event.argument)} takes no value here, got {event.offending_value!r}"
        return f"{_name(event.argument)} expects a value"
    if isinstance(event, e.InstantiationFailure):
        message = " ".join(str(event.message).split())
        bad_number = _BAD_NUMBER.match(message)
        if bad_number and event.argument is not None:
            kind = {"int": "an integer", "float": "a number"}.get(bad_number[1] or bad_number[2], "a number")
            return f"{_name(event.argument)} expects {kind}, got {bad_number[3]}"
        return f"{_name(event.argument)}: {message}" if event.argument is not None else message
    if isinstance(event, e.MutexConflict):
        return f"{event.first_token} and {event.second_token} cannot be given together"
    return _rendered(event)


def _rendered(event: Any) -> str:
    """Any other event: tyro's own text, flattened to one line."""
    from tyro import _errors as e

    title, contents = e._render(event)
    lines = []
    for item in contents:
        lines += item.render(200) if hasattr(item, "render") else [str(item)]
    words = " ".join(re.sub(r"\x1b\[[0-9;]*m", "", line) for line in lines).split()
    return f"{title.lower()}: {' '.join(words)}" if words else title.lower()


def _known_flags(cls: type, prog: str) -> list[str]:
    """The flags ``cls`` takes, read from its help (for 'did you mean')."""
    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.suppress(SystemExit):
        tyro.cli(cls, args=["--help"], prog=prog)
    return sorted(set(re.findall(r"--[A-Za-z0-9][A-Za-z0-9_.:-]*", out.getvalue())))

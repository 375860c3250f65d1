"""A command line the flag parser rejects, said in one line.

tyro reports a bad command line in a box of several lines (the problem, the flag's help, a
pointer to ``--help``). :func:`one_line_errors` turns the common cases into one line that
names the flag and the problem: a flag the command does not have (with the nearest one it
does), a value of the wrong type, a value outside a flag's choices, a missing argument.
``main`` prints it as ``dare-jax: error: ...`` and exits with status 2.

It listens through tyro's parse-error hook (``tyro._errors.on_parse_error``, tyro 1.0.17
and later; private to tyro, hence the narrow range in ``pyproject.toml``). Any case it does
not recognise, or a tyro without the hook, keeps tyro's own box.
"""

from __future__ import annotations

import contextlib
import difflib
import inspect
import re
import typing
from typing import Callable, Iterator

__all__ = ["UsageError", "flags_of", "one_line_errors"]


class UsageError(Exception):
    """A command line the parser rejected, as one line (exit status 2)."""


def flags_of(fn: Callable) -> tuple[list[str], set[str]]:
    """The ``--flags`` tyro makes of a command function's parameters, and those of them that
    are switches: a parameter's name with dashes (or the name its ``tyro.conf.arg`` gives), a
    switch also as ``--no-...``, and the aliases ``tyro.conf.arg`` gives; a
    ``tyro.conf.Positional`` parameter has none."""
    hints = typing.get_type_hints(fn, include_extras=True)
    flags, switches = [], set()
    for name in inspect.signature(fn).parameters:
        hint = hints.get(name)
        meta = getattr(hint, "__metadata__", ())
        if any("Positional" in repr(m) for m in meta):
            continue
        name = next((m.name for m in meta if getattr(m, "name", None)), name).replace("_", "-")
        flags.append("--" + name)
        flags.extend(a for m in meta for a in (getattr(m, "aliases", None) or ()))
        if getattr(hint, "__origin__", hint) is bool:
            flags.append("--no-" + name)
            switches.update(("--" + name, "--no-" + name))
    return flags, switches


_NUMBER = re.compile(r"-\d+(\.\d*)?([eE][-+]?\d+)?")  # a negative value, not a flag
_NOT_A = ((re.compile(r"invalid literal for int\(\) with base 10: ('.*')"), "a whole number"),
          (re.compile(r"could not convert string to float: ('.*')"), "a number"))


def _name(arg) -> str:
    """A flag as typed (``--max-steps``), a positional argument as its help shows it (``PATH``)."""
    return str(arg.lowered.metavar) if arg.is_positional() else arg.display_name()


def _nearest(token: str, flags: list[str]) -> str | None:
    """The command's flag nearest to a mistyped one, compared without the dashes."""
    bare = {f.lstrip("-"): f for f in flags}
    near = difflib.get_close_matches(token.split("=")[0].lstrip("-"), list(bare), n=1, cutoff=0.8)
    return bare[near[0]] if near else None


def _not_a_flag(token: str, prog: str, flags: list[str]) -> str:
    near = _nearest(token, flags)
    hint = f" (did you mean {near}?)" if near else f" (`{prog} --help` lists them)"
    return f"{token} is not a flag of {prog}{hint}"


def _unknown_flag(args: list[str], flags: list[str]) -> str | None:
    """The first of ``args`` that looks like a flag the command lacks (not a negative number)."""
    for a in args:
        if a.startswith("-") and a.split("=")[0] not in flags and not _NUMBER.fullmatch(a):
            return a
    return None


def _describe(event, prog: str, args: list[str], fn: Callable | None, subcommands: tuple[str, ...]) -> str | None:
    """One line for a parse-error event, or None for tyro's own box."""
    from tyro import _errors as te

    flags, switches = flags_of(fn) if fn is not None else ([], set())
    # a missing argument beside a mistyped flag: the flag is the mistake to name
    unknown = _unknown_flag(args, flags) if fn is not None else None
    if unknown is not None and (isinstance(event, te.MissingArgs)
                                or (isinstance(event, te.BadValue) and event.reason == "too_few_values")):
        return _not_a_flag(unknown, prog, flags)
    if isinstance(event, te.UnrecognizedArgs):
        named = [t for t in event.tokens if t.startswith("-")]
        if named:  # an unknown flag (the words after it are its values: not named)
            return _not_a_flag(named[0], prog, flags)
        word = event.tokens[0]
        at = args.index(word) if word in args else -1
        if at > 0 and args[at - 1] in switches:
            return f"{args[at - 1]} is a switch and takes no value (got {word!r})"
        for a in args:
            if a.split("=")[0] in switches and "=" in a:
                return f"{a.split('=')[0]} is a switch and takes no value (got {word!r})"
        if subcommands and args and word == args[0]:  # "demos inf": the command has sub-commands
            return f"{prog} takes no argument {word!r}; its sub-commands: {', '.join(subcommands)}"
        return f"{prog} takes no argument {word!r}"
    if isinstance(event, te.InvalidChoice):
        return f"{_name(event.argument)} {event.value!r} is not one of {', '.join(map(str, event.choices))}"
    if isinstance(event, te.BadValue):
        if event.reason == "too_few_values":
            if event.argument.is_positional():
                return f"{prog} needs {_name(event.argument)} (`{prog} --help`)"
            return f"{_name(event.argument)} needs a value"
        return None
    if isinstance(event, te.InstantiationFailure) and event.argument is not None:
        flag = _name(event.argument)
        for pattern, kind in _NOT_A:
            m = pattern.search(event.message)
            if m:
                return f"{flag} {m.group(1)} is not {kind}"
        return f"{flag}: {' '.join(event.message.split())}"
    if isinstance(event, te.MissingArgs):
        names = [_name(a.arg) for a in event.missing_arguments]
        return f"{prog} needs {', '.join(names)} (`{prog} --help`)"
    if isinstance(event, te.MissingSubcommand):
        return f"{prog} needs a command: {', '.join(event.subcommand_spec.parser_from_name)}"
    return None


@contextlib.contextmanager
def one_line_errors(prog: str, args: list[str], fn: Callable | None,
                    subcommands: tuple[str, ...] = ()) -> Iterator[None]:
    """Within this block, a command line ``args`` of ``prog`` that tyro rejects raises
    :class:`UsageError` with one line; ``fn`` is the command's function (None while tyro is
    still to choose it among a group's), whose flags name the nearest to a mistyped one;
    ``subcommands`` the commands under it (``demos info`` under ``demos``), named when the
    first word is not one of them."""
    try:
        from tyro._errors import on_parse_error
    except ImportError:  # a tyro without the hook: its own box
        yield
        return

    def hook(event) -> None:
        try:
            line = _describe(event, prog, args, fn, subcommands)
        except Exception:  # noqa: BLE001 - an event of another shape: tyro's own box says it
            line = None
        if line is not None:
            raise UsageError(line)

    with on_parse_error(hook):
        yield

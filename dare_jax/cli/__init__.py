"""The ``dare-jax`` command: ``dare-jax GROUP COMMAND`` or ``dare-jax COMMAND``.

Each command is a typed function; tyro builds its flags from the signature. Library logic
lives in the packages; the command functions only parse, call and print. Layout:

- ``commands.py``: the command table (``COMMANDS``), the one list of every command and
  group, and the text of ``dare-jax --help``.
- ``maps.py``: ``maps generate``, ``maps info``.
- ``bench.py``: ``bench env``, ``planners``, ``expert``, ``rl``, ``onboard``, ``train``, ``infer``.
- ``corpus.py``: ``demos``, ``demos info``.
- ``train.py``: ``train``, ``sweep``, ``export``, ``train-rl``, ``export-rl``.
- ``evaluate.py``: ``evaluate``, ``demo``.
- this module: :func:`main`, which sets up the process (CPU devices, and for the commands
  that use JAX the compilation cache) and dispatches.
"""

from __future__ import annotations

import os
import signal
import sys

import tyro

from dare_jax.cli.commands import Command, first_words, groups, top_level, usage
from dare_jax.cli.flags import checked
from dare_jax.cli.parse_errors import UsageError, one_line_errors
from dare_jax.core.errors import DareError
from dare_jax.runs.runtime import configure_cpu_devices

__all__ = ["entry", "main"]

HELP_FLAGS = ("-h", "--help")


def _asks_help(args: list[str]) -> bool:
    """Whether tyro will print help for these arguments (and run nothing)."""
    head = args[:args.index("--")] if "--" in args else args
    return any(a in HELP_FLAGS for a in head)


def _setup(command: Command) -> None:
    """The process set-up of one command, before it parses its flags and runs: its ``prepare``,
    then (for the commands that use JAX) the persistent compilation cache."""
    if command.prepare is not None:
        command.prepare()
    if command.jax:
        from dare_jax.runs.runtime import enable_compilation_cache

        enable_compilation_cache()


def main(argv: list[str] | None = None) -> int:
    """Run one command line; returns the exit status: 0; 1 for a DareError, printed as one
    ``dare-jax: error: ...`` line; 2 for an unknown command or a command line the flag parser
    rejects (one such line where :mod:`~dare_jax.cli.parse_errors` knows the case, else
    tyro's box and SystemExit(2)); 130 when interrupted. ``--help`` of a command ends in
    tyro's SystemExit(0)."""
    configure_cpu_devices()  # before anything imports jax
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in HELP_FLAGS:
        print(usage())
        return 0 if argv else 2
    if argv[0] == "--version":
        from dare_jax import __version__

        print(f"dare-jax {__version__}")
        return 0
    head, rest = argv[0], argv[1:]
    top, grouped = top_level(), groups()
    try:
        if head in grouped and head not in top:  # a group: tyro picks the command (and prints the group's help)
            command = grouped[head].get(rest[0]) if rest else None
            if command is None and rest and not rest[0].startswith("-"):
                raise UsageError(f"{rest[0]!r} is not a command of dare-jax {head}; choose from "
                                 f"{', '.join(grouped[head])}")
            if command is not None and not _asks_help(rest[1:]):
                _setup(command)
            errors = (one_line_errors(f"dare-jax {head} {rest[0]}", rest[1:], command.run) if command is not None
                      else one_line_errors(f"dare-jax {head}", rest, None))
            with errors:
                tyro.extras.subcommand_cli_from_dict({n: checked(c.run) for n, c in grouped[head].items()},
                                                     prog=f"dare-jax {head}", args=rest)
        elif head in grouped and rest and rest[0] in grouped[head]:  # "demos info" beside "demos"
            command = grouped[head][rest[0]]
            if not _asks_help(rest[1:]):
                _setup(command)
            with one_line_errors(f"dare-jax {head} {rest[0]}", rest[1:], command.run):
                tyro.cli(checked(command.run), prog=f"dare-jax {head} {rest[0]}", args=rest[1:])
        elif head in top:
            command = top[head]
            if not _asks_help(rest):
                _setup(command)
            with one_line_errors(f"dare-jax {head}", rest, command.run,
                                 tuple(f"dare-jax {head} {s}" for s in grouped.get(head, {}))):
                tyro.cli(checked(command.run), prog=f"dare-jax {head}", args=rest)
        else:
            print(f"dare-jax: unknown command {head!r}; choose from {', '.join(first_words())}", file=sys.stderr)
            return 2
    except DareError as e:
        print(f"dare-jax: error: {e}", file=sys.stderr)
        return 1
    except UsageError as e:
        print(f"dare-jax: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("dare-jax: interrupted", file=sys.stderr)
        return 130
    return 0


def entry() -> None:
    """The ``dare-jax`` executable: :func:`main` with SIGTERM read as Ctrl-C from the first
    instruction on (a scheduler's stop during the imports or the first compile exits 130 with
    "interrupted", like one during training, which saves its step first).

    An interrupted command leaves through ``os._exit(130)`` once its output is flushed: the
    run's state is on disk by then, and the interpreter's teardown of XLA, with a compile or
    a prefetch thread still going, is what crashed such exits (134, 139) on a busy machine.

    Where tcmalloc is installed, the command first re-executes itself on it (same PID and
    arguments; ``DARE_JAX_MALLOC=system`` keeps glibc's malloc): see
    :func:`~dare_jax.runs.runtime.preload_environment`."""

    from dare_jax.core.stop import interrupt, stop_requested
    from dare_jax.runs.runtime import reexec_with_tcmalloc

    try:
        reexec_with_tcmalloc()
    except DareError as e:
        print(f"dare-jax: error: {e}", file=sys.stderr)
        sys.exit(1)

    signal.signal(signal.SIGTERM, interrupt)
    signal.signal(signal.SIGINT, interrupt)
    try:
        code = main()
        if code == 0 and stop_requested():  # the interrupt was swallowed on its way, but it came
            code = 130
            print("dare-jax: interrupted", file=sys.stderr)
    except KeyboardInterrupt:  # outside main's own handling (an interrupt while it prints)
        code = 130
        print("dare-jax: interrupted", file=sys.stderr)
    except BrokenPipeError:  # the reader went away (``dare-jax --help | head``): not an error of ours
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        code = 0
    if code == 130:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(130)
    sys.exit(code)

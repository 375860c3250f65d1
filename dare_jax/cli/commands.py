"""The command table: every ``dare-jax`` command, its group, and what it needs before it runs.

``COMMANDS`` is the one list of commands; ``dare-jax --help``, the dispatch in
:func:`dare_jax.cli.main` and the tests read it. It is built by plain imports of the command
modules, so a command module that fails to import makes the whole command line fail to
import (nothing is dropped silently). The command modules import only light modules at
their top (tyro, the standard library, ``dare_jax.core.errors``); JAX and the pipeline load
inside the command functions.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from dare_jax.cli import bench, corpus, deploy, evaluate, maps, train


@dataclass(frozen=True)
class Command:
    """One command: ``dare-jax NAME`` or, within a group, ``dare-jax GROUP NAME``.

    ``run`` is the typed function tyro builds the flags from. ``jax``: main() turns on the
    JAX compilation cache before the command runs (JAX loads then). ``prepare``: what runs
    before that set-up, while NumPy and JAX are not loaded yet."""

    name: str
    run: Callable[..., None]
    group: str | None = None
    jax: bool = True
    prepare: Callable[[], None] | None = None

    @property
    def words(self) -> str:
        """What the user types: ``"bench env"``, ``"train"``."""
        return f"{self.group} {self.name}" if self.group else self.name

    @property
    def summary(self) -> str:
        """The first sentence of the command's docstring, over as many lines as it takes (its
        line in ``dare-jax --help``)."""
        doc = (self.run.__doc__ or "").strip()
        para = " ".join(line.strip() for line in doc.split("\n\n")[0].splitlines())
        end = para.find(". ")
        return para if end < 0 else para[:end + 1]


COMMANDS: tuple[Command, ...] = (
    Command("generate", maps.generate, group="maps"),
    Command("info", maps.info, group="maps", jax=False),
    Command("env", bench.env, group="bench"),
    Command("planners", bench.planners, group="bench"),
    Command("expert", bench.expert, group="bench"),
    Command("rl", bench.rl, group="bench"),
    Command("onboard", bench.onboard, group="bench", prepare=bench.one_thread),
    Command("train", bench.train, group="bench"),
    Command("infer", bench.infer, group="bench"),
    Command("demos", corpus.demos),
    Command("info", corpus.info, group="demos", jax=False),
    Command("train", train.train),
    Command("distill", train.distill),
    Command("sweep", train.sweep),
    Command("export", train.export),
    Command("train-rl", train.train_rl),
    Command("export-rl", train.export_rl),
    Command("evaluate", evaluate.evaluate),
    Command("demo", evaluate.demo),
    Command("export-onboard", deploy.export_onboard, jax=False),
    Command("replay", deploy.replay, group="onboard", jax=False, prepare=bench.one_thread),
)


def top_level() -> dict[str, Command]:
    """The commands without a group, by name."""
    return {c.name: c for c in COMMANDS if c.group is None}


def groups() -> dict[str, dict[str, Command]]:
    """The commands of each group, by group and name (in table order). A group may share its
    name with a top-level command (``demos`` and ``demos info``)."""
    out: dict[str, dict[str, Command]] = {}
    for c in COMMANDS:
        if c.group is not None:
            out.setdefault(c.group, {})[c.name] = c
    return out


def first_words() -> list[str]:
    """What may follow ``dare-jax``: the groups (those that are not also a command), then the commands."""
    top = top_level()
    return sorted(g for g in groups() if g not in top) + sorted(top)


def usage() -> str:
    """The text of ``dare-jax --help``: the first words, then every command with its summary
    (the groups first, then the commands, each sub-command under its command)."""
    top, grouped = top_level(), groups()
    rows = [c for g in sorted(grouped) if g not in top for c in grouped[g].values()]
    for name in sorted(top):
        rows += [top[name], *grouped.get(name, {}).values()]
    width = max(16, *(len(c.words) for c in rows))
    lines = ["usage: dare-jax {" + ",".join(first_words()) + "} ...", "       dare-jax --version", ""]
    lines += [f"  {c.words:{width}s} {c.summary}" for c in rows]
    return "\n".join(lines)

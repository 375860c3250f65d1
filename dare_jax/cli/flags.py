"""The range of every numeric flag, checked in one place before a command runs.

``RANGES`` maps a parameter name to the values it may take, for every command (the same
name means the same idea everywhere: ``--limit`` is always "the first N maps", ``--batch``
always a batch size). :func:`checked` wraps a command function: before it runs, each
numeric argument is checked against its rule, and a value out of range is a
:class:`~dare_jax.core.errors.DareError` naming the flag, which ``dare-jax`` prints as one
``dare-jax: error: ...`` line (exit 1). A numeric parameter without a rule is a bug of the
command table; a test walks every command's signature to keep it that way.
"""

from __future__ import annotations

import functools
import inspect
import math
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Literal

from dare_jax.core.errors import DareError
from dare_jax.core.model_config import PRESETS
from dare_jax.rl.config import PRESETS as RL_PRESETS

# the choices of --config, from the preset tables (tyro lists them in --help and refuses others)
Preset = Literal[tuple(PRESETS)]
RLPreset = Literal[tuple(RL_PRESETS)]

INT32_MAX = 2**31 - 1


@dataclass(frozen=True)
class Range:
    """``lo <= value <= hi`` (``lo < value`` with ``open_lo``); ``None`` is no bound."""

    lo: float | None = None
    hi: float | None = None
    open_lo: bool = False

    def problem(self, value) -> str | None:
        """Why ``value`` is out of range (None when it is in it)."""
        if isinstance(value, float) and not math.isfinite(value):
            return f"must be a finite number, got {value}"
        if self.lo is not None and (value <= self.lo if self.open_lo else value < self.lo):
            return f"must be {'>' if self.open_lo else '>='} {_num(self.lo)}, got {_num(value)}"
        if self.hi is not None and value > self.hi:
            return f"must be <= {_num(self.hi)}, got {_num(value)}"
        return None


def _num(x) -> str:
    return f"{x:g}" if isinstance(x, float) else str(x)


COUNT = Range(1, INT32_MAX)  # a number of things: at least one
OFFSET = Range(0, INT32_MAX)  # a number to skip or an index: zero or more
MAX_STEPS = 10_000  # an episode's step cap (traces and tables are sized by it)

RANGES: dict[str, Range] = {
    # maps and episodes
    "n": COUNT, "n_maps": COUNT, "limit": COUNT, "skip_maps": OFFSET, "episodes": COUNT,
    "first_episode": OFFSET, "max_steps": Range(1, MAX_STEPS), "max_frontiers": Range(1, 100_000),
    "sensor_footprint": Range(1, 3), "gif_limit": OFFSET,
    # batching and work
    "batch": Range(1, 65_536), "n_envs": Range(1, 65_536), "workers": Range(1, 256),
    "shard_episodes": COUNT, "calls": COUNT, "iters": COUNT, "pre_iters": OFFSET, "repeats": Range(1, 100),
    # randomness
    "seed": Range(0, INT32_MAX),
    # training
    "steps": COUNT, "stop_at": COUNT, "rollout_every": OFFSET, "lr": Range(0.0, 10.0, open_lo=True),
    "takeover_max": Range(1, MAX_STEPS), "noise_layers": Range(1, 1000), "encoder_layers": Range(1, 1000),
    "diffusion_batch": Range(1, 1000), "hop_loss": Range(0.0, 1000.0),
    # the DARE sampler
    "ddim_steps": Range(1, 1000), "teacher_steps": Range(1, 1000), "votes": Range(1, 1000), "temperature": Range(0.0, 100.0),
    "hot_after": Range(0, INT32_MAX),
}


def flag(name: str) -> str:
    """The command-line spelling of a parameter: ``max_steps`` -> ``--max-steps``."""
    return "--" + name.replace("_", "-")


def _is_numeric(tp) -> bool:
    """Whether an annotation holds an int or a float (alone, optional, in a tuple or list)."""
    if tp is bool:
        return False
    if tp in (int, float):
        return True
    if typing.get_origin(tp) is typing.Annotated:
        return _is_numeric(typing.get_args(tp)[0])
    return any(_is_numeric(a) for a in typing.get_args(tp) if a is not Ellipsis)


def numeric_params(fn: Callable) -> list[str]:
    """The parameters of a command function that take numbers."""
    hints = typing.get_type_hints(fn, include_extras=True)
    return [n for n in inspect.signature(fn).parameters if _is_numeric(hints.get(n))]


def check(name: str, value) -> None:
    """Raise a DareError naming ``--name`` when ``value`` (or an item of it) is out of range."""
    rule = RANGES.get(name)
    if rule is None or value is None or isinstance(value, bool):
        return
    for v in value if isinstance(value, (tuple, list)) else (value,):
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            why = rule.problem(v)
            if why:
                raise DareError(f"{flag(name)} {why}")


# what a command's ``out`` names, where it is not a folder: a file to write, or (``None``)
# something the command checks itself (replay's OUT, a new bag)
OUT_KINDS = {"export": "file", "export_rl": "file", "replay": None}


def check_out(command: str, out) -> None:
    """Raise a DareError naming ``--out`` when it cannot be written as the command's output:
    a folder where a file is written, a file where a folder is, or a file among its parents."""
    kind = OUT_KINDS.get(command, "folder")
    if out is None or kind is None:
        return
    out = Path(out)
    if kind == "file":
        if out.is_dir():
            raise DareError(f"--out {out} is a folder; it names the file to write")
    elif out.exists() and not out.is_dir():
        raise DareError(f"--out {out} is a file, not a folder")
    for parent in out.parents:
        if parent.exists():
            if not parent.is_dir():
                raise DareError(f"--out {out}: {parent} is a file, not a folder")
            break


def checked(fn: Callable) -> Callable:
    """``fn`` with its numeric arguments range-checked first, and its ``--out`` (``check_out``)
    (same signature, for tyro)."""

    @functools.wraps(fn)
    def run(*args, **kwargs):
        bound = inspect.signature(fn).bind(*args, **kwargs)
        for name, value in bound.arguments.items():
            check(name, value)
        check_out(fn.__name__, bound.arguments.get("out"))
        return fn(*args, **kwargs)

    return run

"""A stop request (Ctrl-C or SIGTERM) that survives being swallowed on its way.

The signal handlers of ``dare-jax`` call :func:`request_stop` before raising
KeyboardInterrupt. A signal that arrives inside XLA (a compile) is handled once XLA
returns, and the exception raised there can be lost on its way back through it; the long
loops (training, RL training, demonstrations) call :func:`check_stop` at each step, so the
request is honoured at the next one, and the command line exits 130 even when the command
ran to its end.
"""

from __future__ import annotations

import threading

_STOP = threading.Event()


def request_stop() -> None:
    """Note that Ctrl-C or SIGTERM arrived."""
    _STOP.set()


def stop_requested() -> bool:
    return _STOP.is_set()


def check_stop() -> None:
    """Raise KeyboardInterrupt if a stop was requested."""
    if _STOP.is_set():
        raise KeyboardInterrupt


def interrupt(signum, frame) -> None:
    """The signal handler of Ctrl-C and SIGTERM: note the stop, then raise KeyboardInterrupt."""
    request_stop()
    raise KeyboardInterrupt

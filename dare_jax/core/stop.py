"""A stop request (Ctrl-C or SIGTERM) that survives being swallowed on its way.

The signal handlers of ``dare-jax`` call :func:`request_stop` before raising
KeyboardInterrupt. A signal that arrives inside XLA (a compile) is handled once XLA
returns, and the exception raised there can be lost on its way back through it; the long
loops (training, RL training, demonstrations) call :func:`check_stop` at each step, so the
request is honoured at the next one, and the command line exits 130 even when the command
ran to its end.
"""

from __future__ import annotations

import signal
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


_RETRY_S = 0.05  # how soon a stop that arrived inside an import is raised again


def _importing(frame) -> bool:
    """Whether ``frame`` or a caller of it runs the import machinery."""
    while frame is not None:
        if frame.f_code.co_filename.startswith("<frozen importlib"):
            return True
        frame = frame.f_back
    return False


def interrupt(signum, frame) -> None:
    """The signal handler of Ctrl-C and SIGTERM: note the stop, then raise KeyboardInterrupt,
    except inside an import: a KeyboardInterrupt raised halfway through the import of an
    extension module (JAX's, at start-up) left it half made, and the process crashed
    (SIGSEGV) instead of exiting 130. There the stop is noted and raised again by SIGALRM
    every 50 ms until the import has returned."""
    request_stop()
    if _importing(frame):
        signal.signal(signal.SIGALRM, interrupt)
        signal.setitimer(signal.ITIMER_REAL, _RETRY_S)
        return
    raise KeyboardInterrupt

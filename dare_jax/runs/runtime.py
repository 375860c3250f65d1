"""Process-level settings: the memory allocator, CPU devices, the persistent compilation
cache, stop signals."""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
from pathlib import Path

from dare_jax.core.errors import DareError
from dare_jax.core.stop import interrupt


ALLOCATOR_ENV = "DARE_JAX_MALLOC"  # "system": keep the C library's malloc; unset or "tcmalloc": preload it
TCMALLOC = ("tcmalloc_minimal", "tcmalloc")  # library names, as ctypes.util.find_library takes them
_PRELOADED = "DARE_JAX_MALLOC_PRELOADED"  # set in the re-executed process: never exec twice


def allocator_in_use(maps: str | None = None) -> str:
    """The malloc this process runs on, from its mapped libraries: tcmalloc, jemalloc or system."""
    if maps is None:
        try:
            maps = Path("/proc/self/maps").read_text()
        except OSError:
            return "system"
    for name in ("tcmalloc", "jemalloc"):
        if f"lib{name}" in maps:
            return name
    return "system"


def preload_environment(environ: dict[str, str], in_use: str, find=None) -> dict[str, str] | None:
    """The environment to re-execute ``dare-jax`` in so that it runs on tcmalloc, or None to go
    on as it is: already on another allocator, ``DARE_JAX_MALLOC=system``, re-executed once
    already, or no tcmalloc installed (Debian/Ubuntu: ``libtcmalloc-minimal4``).

    Why: XLA's CPU executables allocate and free their large temporaries on every call, and
    glibc's malloc hands such blocks back to the kernel and faults them in again each time;
    tcmalloc keeps them, and a ``cpu`` training step takes about two thirds of the time."""
    choice = environ.get(ALLOCATOR_ENV, "tcmalloc").strip().lower()
    if choice not in ("tcmalloc", "system"):
        raise DareError(f"{ALLOCATOR_ENV}={environ[ALLOCATOR_ENV]!r}: expected tcmalloc or system")
    if choice == "system" or in_use != "system" or environ.get(_PRELOADED):
        return None
    if find is None:
        import ctypes.util

        find = ctypes.util.find_library
    lib = next((found for name in TCMALLOC if (found := find(name))), None)
    if lib is None:
        return None
    env = dict(environ)
    env["LD_PRELOAD"] = " ".join(x for x in (lib, environ.get("LD_PRELOAD", "")) if x)
    env[_PRELOADED] = "1"
    env.setdefault("TCMALLOC_LARGE_ALLOC_REPORT_THRESHOLD", str(1 << 60))  # no "large alloc" lines on stderr
    return env


def reexec_with_tcmalloc() -> None:
    """Replace this process (same PID, same command line) by one running on tcmalloc, where
    :func:`preload_environment` says so; Linux only, before anything else has run."""
    if not sys.platform.startswith("linux"):
        return
    env = preload_environment(dict(os.environ), allocator_in_use())
    if env is not None:
        sys.stdout.flush()
        sys.stderr.flush()
        os.execve(sys.executable, [sys.executable, *sys.orig_argv[1:]], env)


def configure_cpu_devices() -> None:
    """``DARE_JAX_CPU_DEVICES=N`` splits the host CPU into N XLA devices (one thread each), so
    batched work shards over cores with ``jax.sharding`` (must run before jax is imported)."""
    n = os.environ.get("DARE_JAX_CPU_DEVICES")
    if not n:
        return
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags:
        flags += f" --xla_force_host_platform_device_count={int(n)}"
    os.environ["XLA_FLAGS"] = flags.strip()


def batch_sharding():
    """A NamedSharding that splits axis 0 over all local devices (None for one device)."""
    import jax
    from jax.sharding import NamedSharding, PartitionSpec

    if len(jax.devices()) == 1:
        return None
    return NamedSharding(_mesh(), PartitionSpec("batch"))


def _mesh():
    """The devices of every process along one ``batch`` axis."""
    import jax
    from jax.sharding import AxisType

    return jax.make_mesh((len(jax.devices()),), ("batch",), axis_types=(AxisType.Auto,))


CACHE_OFF = ("off", "0", "none", "false")
CACHE_ON = ("on", "1", "true", "yes")  # the default folder, not a folder named "on"


def enable_compilation_cache(path: str | os.PathLike | None = None) -> Path | None:
    """Turn on JAX's persistent compilation cache (``$DARE_JAX_CACHE`` or ~/.cache/dare-jax/xla).

    ``DARE_JAX_CACHE=off`` turns it off instead (returns None), whatever ``path`` says; ``=on``
    means the default folder. The test suite runs with it off (see tests/conftest.py)."""
    import jax

    env = os.environ.get("DARE_JAX_CACHE", "").strip()
    if env.lower() in CACHE_OFF:
        jax.config.update("jax_enable_compilation_cache", False)
        return None
    path = Path(path or (env if env.lower() not in CACHE_ON else "") or Path.home() / ".cache" / "dare-jax" / "xla")
    path.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path


DISTRIBUTED_VARS = ("DARE_JAX_COORDINATOR", "DARE_JAX_NUM_PROCESSES", "DARE_JAX_PROCESS_ID")


def maybe_initialize_distributed() -> bool:
    """Multi-process training: with ``DARE_JAX_DISTRIBUTED=1`` call ``jax.distributed.initialize()``.

    ``DARE_JAX_COORDINATOR=HOST:PORT``, ``DARE_JAX_NUM_PROCESSES=N`` and ``DARE_JAX_PROCESS_ID=I``
    say where process 0 listens, how many processes there are and which one this is (a plain
    list of hosts); without them JAX finds them in the cluster's environment (SLURM, Open
    MPI, ...). CPU processes exchange their collectives over TCP (gloo). Returns whether it
    initialised."""
    if os.environ.get("DARE_JAX_DISTRIBUTED", "") not in ("1", "true", "yes"):
        return False
    import jax

    given = {v: os.environ[v] for v in DISTRIBUTED_VARS if os.environ.get(v)}
    kw = {}
    if given:
        if len(given) != len(DISTRIBUTED_VARS):
            raise DareError(f"DARE_JAX_DISTRIBUTED: set all of {', '.join(DISTRIBUTED_VARS)} (or none, to let JAX "
                            f"read the cluster's environment); missing {', '.join(sorted(set(DISTRIBUTED_VARS) - set(given)))}")
        try:
            n, i = int(given["DARE_JAX_NUM_PROCESSES"]), int(given["DARE_JAX_PROCESS_ID"])
        except ValueError:
            raise DareError("DARE_JAX_NUM_PROCESSES and DARE_JAX_PROCESS_ID must be integers, got "
                            f"{given['DARE_JAX_NUM_PROCESSES']!r} and {given['DARE_JAX_PROCESS_ID']!r}") from None
        if not (n >= 1 and 0 <= i < n):
            raise DareError(f"DARE_JAX_PROCESS_ID must lie in 0..{n - 1} (DARE_JAX_NUM_PROCESSES={n}), got {i}")
        kw = {"coordinator_address": given["DARE_JAX_COORDINATOR"], "num_processes": n, "process_id": i}
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(**kw)
    return True


def is_primary() -> bool:
    """Whether this is process 0, the one that writes a run's logs, plots and config (every
    process writes its part of the checkpoints)."""
    import jax

    return jax.process_index() == 0


def sync_processes(name: str) -> None:
    """A barrier across the processes of a multi-process run (nothing with one process)."""
    import jax

    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def replicated_sharding():
    """A NamedSharding holding a whole array on every device of every process."""
    from jax.sharding import NamedSharding, PartitionSpec

    return NamedSharding(_mesh(), PartitionSpec())


def state_sharding():
    """Where a run's state lives: the one device, or with several devices (of one process or
    many) all of them, replicated. Fresh states and restored checkpoints both go there, so a
    resumed run calls the compiled step a fresh one compiled (an array committed to a device
    and one not committed compile apart)."""
    import jax
    from jax.sharding import SingleDeviceSharding

    return replicated_sharding() if len(jax.devices()) > 1 else SingleDeviceSharding(jax.local_devices()[0])


def place_state(tree):
    """``tree`` (the same values in every process) committed to ``state_sharding()``: with
    several processes, arrays replicated over all devices of all processes, what a step
    sharded over them takes."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    if jax.process_count() == 1:
        return jax.device_put(tree, state_sharding())
    rep = replicated_sharding()

    def one(x):
        if not hasattr(x, "dtype"):
            return x
        if jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
            impl = jax.random.key_impl(x)
            data = jax.make_array_from_process_local_data(rep, np.asarray(jax.random.key_data(x)))
            return jax.jit(lambda k: jax.random.wrap_key_data(k, impl=impl), out_shardings=rep)(data)
        return jax.make_array_from_process_local_data(rep, np.asarray(x))

    return jax.tree_util.tree_map(one, tree)


def process_local(tree):
    """Replicated arrays of a multi-process run as NumPy copies this process can use alone
    (e.g. for a closed-loop check on one process); unchanged with one process."""
    import jax
    import numpy as np

    if jax.process_count() == 1:
        return tree
    return jax.tree_util.tree_map(np.asarray, tree)


def sigterm_as_interrupt():
    """Make SIGTERM (``kill``, a scheduler's stop) raise KeyboardInterrupt as Ctrl-C does, so
    a training loop saves its current step on either. Returns what restores the old handler
    (a no-op outside the main thread, where signal handlers cannot be set)."""
    if threading.current_thread() is not threading.main_thread():
        return lambda: None

    old = signal.signal(signal.SIGTERM, interrupt)
    return lambda: signal.signal(signal.SIGTERM, old)


@contextlib.contextmanager
def interrupts_held(what: str):
    """While an interrupted run writes its last checkpoint: a second Ctrl-C or SIGTERM prints
    that the save is under way instead of aborting it (which would lose the steps since the
    previous checkpoint). Main thread only; the old handlers come back afterwards."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        print(f"still saving {what}; it stops when that is written", file=sys.stderr, flush=True)

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)

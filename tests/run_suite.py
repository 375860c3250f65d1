"""Run the test suite one pytest process per test file, two at a time (``make test``).

Why not one process: with jax 0.10.2 on CPU, the full suite in one pytest process
segfaulted inside XLA late in the run (at a compile, at ``executable.serialize()`` and at a
cache read, in tests/test_train.py after all the files before it; every file passes on its
own). A process per file keeps XLA's state small, and two at a time use both cores
(compiles are mostly single-threaded); the short files share processes, a few to each, since
starting one costs seconds. Arguments after the script go to every pytest call
(e.g. ``-m slow``); the exit status is non-zero when any file fails.

The processes of one run share a scratch folder, made empty for the run and removed after
it: JAX's persistent compilation cache (a function compiled by one file, e.g. a planner's
rollout on the test world, is read back by the next) and the generated test maps
(``tests/helpers.py``). ``DARE_JAX_TEST_CACHE=off`` runs without the compilation cache.

    python -m tests.run_suite [PYTEST ARGS ...]
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
NO_TESTS = 5  # pytest: no tests collected (e.g. every test of the file deselected)
# files whose programs run longer than they compile (the map generator on 256 full-size maps):
# these keep XLA's default optimisation level (below)
RUN_BOUND = {"test_generator.py"}
# About how long each file takes in a run (seconds, 2 CPU cores, the run's compilation cache; this
# script prints the times of a run): the order of the queue, longest first. Files not listed
# are short and go last.
COST_S = {"test_train.py": 165, "test_rl.py": 155, "test_rl_train.py": 110, "test_generator.py": 80,
          "test_onboard.py": 100, "test_planners.py": 100, "test_graph_parity.py": 80, "test_model.py": 70,
          "test_cli.py": 55, "test_expert.py": 65, "test_stats_harness.py": 45, "test_properties.py": 30,
          "test_env_parity.py": 25, "test_tour.py": 25, "test_packaging.py": 25, "test_growing_graph.py": 25,
          "test_observation.py": 20, "test_deploy.py": 15, "test_corpus.py": 15, "test_distill.py": 35,
          "test_head_tools.py": 60}


SMALL_S = 70  # files expected to take at most this long share a pytest process ...
SMALL_GROUP_S = 140  # ... in groups of about this much work (each process start costs 7-9 s)


def _run(paths: list[Path], args: list[str], env: dict) -> tuple[list[Path], int, str, float]:
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "--durations=3",
                        *(str(p.relative_to(ROOT)) for p in paths), *args], cwd=ROOT, capture_output=True, text=True,
                       env=env)
    return paths, r.returncode, r.stdout + r.stderr, time.perf_counter() - t0


def jobs_of(files: list[Path]) -> list[list[Path]]:
    """The pytest processes of a run, longest first (so the two workers finish together): a
    long file alone, short ones grouped (a file not in COST_S counts as short)."""
    big = [[f] for f in files if COST_S.get(f.name, 0) > SMALL_S or f.name in RUN_BOUND]
    groups: list[list[Path]] = []
    load = 0.0
    for f in (f for f in files if [f] not in big):
        if not groups or load + COST_S.get(f.name, 10) > SMALL_GROUP_S:
            groups.append([])
            load = 0.0
        groups[-1].append(f)
        load += COST_S.get(f.name, 10)
    return sorted(big + groups, key=lambda job: -sum(COST_S.get(f.name, 10) for f in job))  # longest first


def main(argv: list[str]) -> int:
    # the longest files first (then the rest by name), so the two workers finish together
    files = sorted((ROOT / "tests").glob("test_*.py"), key=lambda p: (-COST_S.get(p.name, 0), p.name))
    jobs = int(os.environ.get("DARE_JAX_TEST_JOBS", "2"))
    t0, failed = time.perf_counter(), []
    with tempfile.TemporaryDirectory(prefix="dare-jax-tests-") as shared, ThreadPoolExecutor(jobs) as pool:
        env = dict(os.environ, DARE_JAX_TEST_SHARED=shared)
        if os.environ.get("DARE_JAX_TEST_CACHE", "").lower() not in ("off", "0", "none", "false"):
            env["DARE_JAX_TEST_CACHE"] = os.environ.get("DARE_JAX_TEST_CACHE") or str(Path(shared) / "xla")
        else:
            env.pop("DARE_JAX_TEST_CACHE", None)
        # The suite's time is mostly XLA compiling small programs once: at LLVM optimisation level
        # 0 they compile in about half the time and run a little slower, which the tests do not
        # notice (DARE_JAX_TEST_XLA_FLAGS replaces the flag; empty for XLA's default level).
        fast = os.environ.get("DARE_JAX_TEST_XLA_FLAGS", "--xla_backend_optimization_level=0")
        fast_env = dict(env, XLA_FLAGS=f"{os.environ.get('XLA_FLAGS', '')} {fast}".strip())

        def run(paths):
            return _run(paths, argv, env if any(p.name in RUN_BOUND for p in paths) else fast_env)

        for paths, rc, out, dt in pool.map(run, jobs_of(files)):
            ok = rc in (0, NO_TESTS)
            last = out.strip().splitlines()[-1] if out.strip() else ""
            name = "+".join(p.name.removeprefix("test_").removesuffix(".py") for p in paths) \
                if len(paths) > 1 else paths[0].name
            print(f"{'ok  ' if ok else 'FAIL'} {name:32s} {dt:6.1f} s  {last}", flush=True)
            for line in out.splitlines():  # the slowest tests (pytest --durations=3)
                if re.match(r"^\d+\.\d+s (call|setup|teardown) ", line) and float(line.split("s ")[0]) >= 5:
                    print(f"       {line}", flush=True)
            if not ok:
                failed.append(name)
                print(out[-20000:], flush=True)
    print(f"{len(files)} test files in {len(jobs_of(files))} processes: "
          + ("all passed" if not failed else f"failed: {', '.join(failed)}")
          + f" in {time.perf_counter() - t0:.0f} s", flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

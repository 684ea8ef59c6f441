import os
import tempfile

# One xdist worker per core, each pinned to its own (its CLI subprocesses inherit it): XLA gives
# every process a thread pool as wide as the cores it may use, so unpinned workers oversubscribe
# the cores with each other's threads. A test compares only runs made in one worker, hence on
# one core.
_worker = os.environ.get("PYTEST_XDIST_WORKER", "")
if _worker.startswith("gw") and hasattr(os, "sched_setaffinity"):
    _cores = sorted(os.sched_getaffinity(0))
    # what a test that starts machine-wide daemons (the SLURM cluster) gives them back
    os.environ.setdefault("RLBR_TESTS_ALL_CORES", ",".join(map(str, _cores)))
    try:
        os.sched_setaffinity(0, {_cores[int(_worker[2:]) % len(_cores)]})
    except OSError:  # a sandbox that forbids it: the workers share the cores
        pass

os.environ.setdefault("MUJOCO_GL", "egl")
# Most of a tiny test run is XLA compilation of programs that other tests (and the CLI
# subprocesses, which inherit this environment) compile again; a persistent cache shared by the
# xdist workers compiles each program once per machine. It changes no result: a cached executable
# is the compiled one.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR",
                      os.path.join(tempfile.gettempdir(), f"rlbr-tests-jax-cache-{os.getuid()}"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
# Tiny runs spend most of their time compiling, little running: XLA's cheaper CPU code generation
# saves more compile time than it costs in run time. Each test compares runs made under the same
# flags; tests/test_golden.py runs under XLA's defaults, as its files were recorded.
os.environ.setdefault("XLA_FLAGS", "--xla_backend_optimization_level=0 "
                                   "--xla_llvm_disable_expensive_passes=true")

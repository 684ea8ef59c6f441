import os
import tempfile

os.environ.setdefault("MUJOCO_GL", "egl")
# Most of a tiny test run is XLA compilation of programs that other tests (and the CLI
# subprocesses, which inherit this environment) compile again; a persistent cache shared by the
# xdist workers compiles each program once per machine. It changes no result: a cached executable
# is the compiled one.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR",
                      os.path.join(tempfile.gettempdir(), f"rlbr-tests-jax-cache-{os.getuid()}"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")

"""The training loop (Algorithm 1), its configuration, run directories and checkpoints.

From Python: `train(TrainConfig(env=..., bags=..., method=...))` runs, resumes or extends one run
as `rlbr train` does and returns its summary; `load_run(run_dir)` gives a run's trained policy and
reward model. Both are imported on first use, so that importing a submodule stays light.
"""

_EXPORTS = {"TrainConfig": "rlbr.train.config", "apply_profile": "rlbr.train.config",
            "train": "rlbr.train.loop", "load_run": "rlbr.train.trained",
            "TrainedRun": "rlbr.train.trained"}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        import importlib

        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'rlbr.train' has no attribute {name!r}")

"""MuJoCo's known warnings on model files that rlbr loads but does not own (Gymnasium's
HalfCheetah, dm_control's suite), dropped while such a model compiles: they are the model
authors' to fix, and a user can do nothing about them. Any other warning still shows."""

from __future__ import annotations

import contextlib
import ctypes
import logging
import sys

import mujoco

KNOWN_WARNINGS = ("compiler attribute 'settotalmass' is deprecated",)


def known(message: str) -> bool:
    return any(text in message for text in KNOWN_WARNINGS)


class _DropKnown(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return not known(record.getMessage())


@contextlib.contextmanager
def known_warnings_dropped():
    """Within: KNOWN_WARNINGS dropped from MuJoCo's warning hook (which Gymnasium's envs leave
    to MuJoCo's default, a print) and from absl's log (where dm_control sends them)."""
    previous = mujoco.get_mju_user_warning()

    def hook(message: str) -> None:
        if known(message):
            return
        if previous is not None:
            try:
                previous(message)
            except ctypes.ArgumentError:  # a C callback (dm_control sets one) reads bytes
                previous(message.encode())
        else:
            print(f"WARNING: {message}", file=sys.stderr)

    logger, drop = logging.getLogger("absl"), _DropKnown()
    logger.addFilter(drop)
    mujoco.set_mju_user_warning(hook)
    try:
        yield
    finally:
        mujoco.set_mju_user_warning(previous)
        logger.removeFilter(drop)

"""The exceptions the CLI turns into a one-line message and an exit status instead of a traceback."""

from __future__ import annotations

import signal
from collections.abc import Sequence
from pathlib import Path


class ConfigError(ValueError):
    """A problem the user can fix (a config value, a file, a dataset); the message names it and the fix."""


class RewardFunctionError(ConfigError):
    """A reward function raised, ran past ``reward_timeout``, or returned something that is not one finite number (or None) per
    sample. ``frames``: where in the user's own code it raised, as traceback lines, which the CLI prints under the message."""

    def __init__(self, message: str, frames: Sequence[str] = ()):
        super().__init__(message)
        self.frames = list(frames)


class EnvironmentFailure(ConfigError):
    """An LM-mode environment's reset or step raised; the message names the environment, the row and the turn."""


class CallbackError(ConfigError):
    """A ``TrainerCallback`` given as ``callbacks=`` raised; the message names its class and the event, and the step."""


class NonFiniteLossError(ConfigError):
    """Too many optimizer updates in a row had a NaN or inf loss or gradient, so each was skipped.

    A ConfigError because the fix is the user's (learning rate, clipping, reward scale, dtype), and
    the run stops with exit status 2 like any other such problem, its last checkpoint intact.
    """


class TrainingInterrupted(Exception):
    """SIGINT or SIGTERM arrived; a checkpoint was saved at the step boundary, so ``--resume`` continues.

    Not a ConfigError: nothing is wrong, and the exit status is the shell's convention for a death
    by that signal, 128 + its number (130 for SIGINT, 143 for SIGTERM).
    """

    def __init__(self, signum: int, step: int, checkpoint: Path, unit: str = "step"):
        """``unit`` is what the run counts ``step`` in: LM mode's steps, classic-control mode's updates."""
        self.signum = signum
        self.exit_status = 128 + signum
        super().__init__(f"stopped by {signal.Signals(signum).name} after {unit} {step}; checkpoint saved to {checkpoint}, "
                         "continue with --resume")

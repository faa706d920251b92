"""mope's user-facing error types: a wrong input, named in one line.

``train.py`` prints any :class:`MopeError` as one line (``mope: <message>``) and exits with status
2; every other exception is a bug and keeps its traceback. Each type also subclasses the builtin
it refines (``ValueError`` / ``RuntimeError``), so ``except ValueError`` keeps catching it.
"""

from __future__ import annotations


class MopeError(Exception):
    """A wrong input (a config value, a file, a folder): the message names it and says what to do."""


class ConfigError(MopeError, ValueError):
    """A config value is wrong. The message names the key, what was wrong and what to do."""


class DatasetError(MopeError, ValueError):
    """A dataset on disk is missing, truncated, holds non-finite values or does not match what is asked of it."""


class CheckpointError(MopeError, ValueError):
    """A checkpoint or results file cannot be used (unreadable, not mope's format, or holding code)."""


class LockError(MopeError, RuntimeError):
    """Another run owns the output folder."""


class TrainingError(MopeError, RuntimeError):
    """Training produced a non-finite loss; the message names the step and the loss key."""

"""User-facing errors.

Every error the toolkit raises for bad input is an :class:`AvoXaiError` whose message is one
line naming the offending file (or value) and what to do about it. The CLI prints that line and
exits non-zero; library users catch the class.
"""

from __future__ import annotations


class AvoXaiError(Exception):
    """Bad input or state the user can fix; the message is one line."""

    exit_code = 1

    def __init__(self, message: str) -> None:
        super().__init__(" ".join(str(message).split()))


class DataError(AvoXaiError):
    """A data set, image, pose, calibration or mask file is missing or malformed."""


class CheckpointError(AvoXaiError):
    """A checkpoint is missing, corrupt, or belongs to another architecture/configuration."""


class ResultError(AvoXaiError):
    """A result folder is missing, incomplete or of the wrong kind."""


class OutputError(ResultError):
    """An output path cannot be written, or writing it would destroy something that is not an
    avo-xai result (an input, a foreign folder)."""


class NumericalError(AvoXaiError):
    """A computation produced NaN or infinity."""

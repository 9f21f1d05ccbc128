"""Typed exceptions raised by the library; only the CLI turns them into messages and exit codes."""

from __future__ import annotations

__all__ = [
    "AlignmentError",
    "ChamelionError",
    "ChamelionWarning",
    "CheckpointError",
    "ClusterError",
    "InputError",
    "NoOverlapError",
    "OutputError",
    "OutputExistsError",
    "PoseError",
    "ReplaceRefusedError",
    "TopicError",
]


class ChamelionError(Exception):
    """Base of every error the CLI reports as one line with exit code 2."""

    exit_code = 2


class InputError(ChamelionError):
    """An input file or directory is missing, unreadable, truncated or malformed."""


class TopicError(InputError):
    """The requested topic does not exist, has the wrong type, or no unique topic can be chosen."""


class PoseError(InputError):
    """Poses are missing, malformed, ambiguous, or do not cover the scans."""


class NoOverlapError(InputError):
    """The scans and the prior map do not overlap (for example, different frames)."""


class OutputExistsError(ChamelionError):
    """The output exists and ``--force`` was not given."""


class ReplaceRefusedError(OutputExistsError):
    """The output names something that even ``--force`` may not replace: an input of the call, a
    folder holding one, the current directory or one above it, or anything that is not a previous
    output of the same command."""


class OutputError(ChamelionError):
    """An output cannot be created or written: no space left, a read-only or refusing folder, no
    permission, a file where a folder should be. The old output, if any, is left as it was.

    ``path`` is the output (or the file inside it) that failed, ``reason`` the cause in words.
    """

    def __init__(self, path: object, reason: str) -> None:
        super().__init__(f"cannot write {path}: {reason}")
        self.path = str(path)
        self.reason = reason


class CheckpointError(ChamelionError):
    """A model checkpoint is unreadable or its metadata/hash does not match."""


class AlignmentError(ChamelionError):
    """Registration of a session against the prior map failed."""


class ClusterError(ChamelionError):
    """Work across processes or machines cannot start or go on: the optional extra that provides
    Ray is not installed, the cluster named cannot be joined, or a scan failed on every worker."""


class ChamelionWarning(UserWarning):
    """Something the user must know while the run goes on correctly (scans skipped, for example);
    the CLI prints it as one line ``chamelion: warning: ...`` on stderr."""

"""The one error hierarchy of cdpr.

Every problem a user can cause (a bad file, a bad option, a filter that diverges) is raised as a
:class:`CdprError` subclass with a one-line message that names the file, the place in it (line,
message, time, key) and what is wrong, optionally with a hint. The command-line entry point catches
these once and turns them into ``cdpr: error: ...`` with exit code 2; nothing else prints them.
"""

from __future__ import annotations

import warnings
from os import PathLike


class CdprError(Exception):
    """Base class: an error caused by input, configuration or data, never by a bug in cdpr."""

    exit_code = 2

    def __init__(
        self,
        what: str,
        *,
        path: str | PathLike[str] | None = None,
        where: str | None = None,
        hint: str | None = None,
    ) -> None:
        self.what = what
        self.path = None if path is None else str(path)
        self.where = where
        self.hint = hint
        super().__init__(self.message)

    @property
    def message(self) -> str:
        parts = [p for p in (self.path, self.where) if p]
        head = ": ".join([*parts, self.what])
        return f"{head} (hint: {self.hint})" if self.hint else head

    def __str__(self) -> str:
        return self.message


class InputError(CdprError):
    """A file that cannot be read, or whose content is not usable."""


class LogFormatError(InputError):
    """A log file that is not in the format it claims (corrupt, truncated, wrong schema)."""


class ConfigError(CdprError):
    """A robot/tuning file or a command-line setting that is invalid or inconsistent."""


class DivergenceError(CdprError):
    """A numerical process (filter, simulation) that left its valid regime; names the time it happened."""


class CdprWarning(UserWarning):
    """A problem that leaves the result valid but that the user must know about."""


def warn(message: str) -> None:
    """Emit a :class:`CdprWarning` (printed as one line on stderr by the CLI)."""
    warnings.warn(message, CdprWarning, stacklevel=2)

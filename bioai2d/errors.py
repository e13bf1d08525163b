"""One exception tree for everything a user can get wrong or a stage can break.

The CLI catches :class:`Bioai2dError` and prints ``str(err)`` (one line per
problem, ``FILE:LINE: message`` where a place is known) with exit code 2; any
other exception is a bug and keeps its traceback.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class Problem:
    """One located problem: a file, a 1-based line (0 when unknown), a message."""

    file: str
    line: int
    message: str

    def __str__(self) -> str:
        if self.line:
            return f"{self.file}:{self.line}: {self.message}"
        return f"{self.file}: {self.message}" if self.file else self.message


class Bioai2dError(Exception):
    """Base of every error bioai2d raises on purpose."""


class UserError(Bioai2dError):
    """A mistake in something the user gave us: a config, a recording, a flag.

    Carries one or more :class:`Problem`; ``str()`` is one line per problem.
    """

    def __init__(self, problems: list[Problem] | Problem | str):
        if isinstance(problems, str):
            problems = [Problem("", 0, problems)]
        elif isinstance(problems, Problem):
            problems = [problems]
        self.problems = list(problems)
        super().__init__("\n".join(str(p) for p in self.problems))

    @classmethod
    def at(cls, file: str | Path, line: int, message: str) -> "UserError":
        return cls(Problem(str(file), line, message))


class ConfigError(UserError):
    """The graph config (or a --set override) is invalid."""


class InputError(UserError):
    """A recording or other input file is missing, unreadable or malformed."""


class PluginError(Bioai2dError):
    """A plugin could not be found, loaded, or does not honour the contract."""


class StageError(Bioai2dError):
    """A stage failed at run time (reported on ``status``; the stage is restarted)."""

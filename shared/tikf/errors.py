"""The project's few error types. Their messages name the input and say what is wrong."""

from __future__ import annotations


class TikfError(Exception):
    """Base of every error tikf reports to a user (the CLI prints it without a traceback)."""


class DataError(TikfError):
    """A data file or directory is unusable: names the path, the line where known, and the fault."""

    def __init__(self, path: object, problem: str, line: int | None = None):
        self.path = str(path)
        self.line = line
        self.problem = problem
        where = f"{self.path}:{line}" if line is not None else self.path
        super().__init__(f"{where}: {problem}")


class ModelError(TikfError):
    """A model file is missing, malformed, of another schema version, or inconsistent."""


class ConfigError(TikfError):
    """A flag, environment variable or configuration file holds a value that cannot be used."""


class OutputError(TikfError):
    """A file or folder that cannot be written: names it (after the flag it came from, where known) and why."""

    def __init__(self, path: object, problem: str, what: str | None = None):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{what + ' ' if what else ''}{self.path}: {problem}")

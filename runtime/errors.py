"""The exception types for user mistakes: the CLI prints their message as a single line."""

from __future__ import annotations

import errno


class UserError(Exception):
    """Bad input a user can fix (a path, a file, an option); the message names it."""


class ParameterError(UserError, ValueError):
    """A bad value of a named parameter of the runtime's API (`threads`, `splat`, ...).

    `template` names the parameter as `{name}`: the library's message says `threads must be >= 1`,
    and a front end that calls the parameter something else (the CLI's `--threads`) renders it with
    its own name through `message_for`.

    `python` is how the library's own message writes the parameter where its bare name would not read
    as Python (`overwrite=True` for a flag that must be set); the CLI still renders its flag.
    """

    def __init__(self, param: str, template: str, python: str | None = None):
        self.param = param
        self.template = template if "{name}" in template else "{name} " + template
        super().__init__(self.message_for(python or param))

    def message_for(self, name: str) -> str:
        return self.template.replace("{name}", name)


class WriteError(UserError):
    """A file that could not be written (`errno` says why); `stops` when no later write there can succeed
    either (no space, quota, a read-only filesystem): a batch ends at the first such failure."""

    STOP_ERRNOS = frozenset(getattr(errno, n) for n in ("ENOSPC", "EDQUOT", "EROFS", "EFBIG") if hasattr(errno, n))

    def __init__(self, message: str, errno_: int | None = None):
        super().__init__(message)
        self.errno = errno_

    @property
    def stops(self) -> bool:
        return self.errno in self.STOP_ERRNOS

    @classmethod
    def of(cls, path, e: OSError, what: str = "cannot write") -> WriteError:
        """`PATH: cannot write (No space left on device)` for an OSError `e` met writing `path`."""
        return cls(f"{path}: {what} ({e.strerror or e})", e.errno)


class GbevWarning(UserWarning):
    """Something a user should know that does not stop the work (a camera folder the calibration
    ignores, a cached file regenerated); the CLI prints it as one `warning:` line."""


def warn(message: str) -> None:
    """Warn once per message and call site (Python's default warning filter), without a traceback."""
    import warnings

    warnings.warn(message, GbevWarning, stacklevel=3)


def install_hint(extra: str) -> str:
    """How to install an optional extra, in one line.

    The project is on no package index, so naming the extra on the project name alone does not
    resolve; a checkout installs its extras from `.`, a wheel from its own file name.
    """
    from .version import runtime_version

    return (f"install the {extra} extra: pip install -e '.[{extra}]' from a checkout, "
            f"or pip install 'gaussianbev-{runtime_version()}-py3-none-any.whl[{extra}]' from a wheel")

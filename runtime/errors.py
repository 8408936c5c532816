"""The exception types for user mistakes: the CLI prints their message as a single line."""

from __future__ import annotations


class UserError(Exception):
    """Bad input a user can fix (a path, a file, an option); the message names it."""


class ParameterError(UserError, ValueError):
    """A bad value of a named parameter of the runtime's API (`threads`, `splat`, ...).

    `template` names the parameter as `{name}`: the library's message says `threads must be >= 1`,
    and a front end that calls the parameter something else (the CLI's `--threads`) renders it with
    its own name through `message_for`.
    """

    def __init__(self, param: str, template: str):
        self.param = param
        self.template = template if "{name}" in template else "{name} " + template
        super().__init__(self.message_for(param))

    def message_for(self, name: str) -> str:
        return self.template.replace("{name}", name)

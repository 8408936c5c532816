"""The one exception type for user mistakes: the CLI prints its message as a single line."""


class UserError(Exception):
    """Bad input a user can fix (a path, a file, an option); the message names it."""

"""User-facing errors: the CLI prints their message as one line, never a traceback."""


class ScvlaError(Exception):
    """Something the user can fix: the message says what is wrong and what to do."""

"""Errors shared by the command-line entry points."""


class CliError(Exception):
    """A user-facing error: printed as one line, exit status 2."""

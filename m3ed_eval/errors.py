"""Exceptions that the CLI turns into one-line messages and exit codes.

`InputError` is bad input or bad usage (exit 2); `RunFailed` a run that stopped part-way (exit 1).
"""


class InputError(Exception):
    """Bad input file, dataset or option. The message names the file and what was expected."""

    exit_code = 2


class RunFailed(Exception):
    """A run that failed part-way; partial outputs were kept and marked incomplete."""

    exit_code = 1

"""The one exception type for bad input.

`InputError` is raised at the public boundary (files, CLI arguments, JSON records) when what the
user gave is wrong.  Its message is one line that says what was wrong and where; the CLI prints it
and exits with status 2.  Internal bugs stay ordinary exceptions with tracebacks.
"""

__all__ = ["InputError"]


class InputError(ValueError):
    """Bad user input: the message names what was wrong and where (one line)."""

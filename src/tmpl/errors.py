"""The one exception type for bad input, and the JSON-file reader that raises it.

`InputError` is raised at the public boundary (files, CLI arguments, JSON records) when what the
user gave is wrong.  Its message is one line that says what was wrong and where; the CLI prints it
and exits with status 2.  Internal bugs stay ordinary exceptions with tracebacks.
"""

__all__ = ["InputError", "read_json", "read_text"]


class InputError(ValueError):
    """Bad user input: the message names what was wrong and where (one line)."""


def read_text(path, what):
    """The text of a file; InputError (one line naming the file) when missing or unreadable."""
    from pathlib import Path

    path = Path(path)
    try:
        return path.read_text()
    except FileNotFoundError:
        raise InputError(f"{path}: {what} not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: cannot read {what} ({e})") from None


def read_json(path, what):
    """The parsed content of a JSON file.

    Parameters
    ----------
    path : path-like
    what : str
        What the file should be, for the message (e.g. "camera file").

    Raises
    ------
    InputError
        One line naming the file: missing, unreadable, or not JSON.
    """
    import json
    from pathlib import Path

    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"{path}: {what} not found") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(f"{path}: not a readable JSON {what} ({e})") from None

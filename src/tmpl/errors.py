"""The one exception type for bad input, and the JSON-file reader that raises it.

`InputError` is raised at the public boundary (files, CLI arguments, JSON records) when what the
user gave is wrong.  Its message is one line that says what was wrong and where; the CLI prints it
and exits with status 2.  Internal bugs stay ordinary exceptions with tracebacks.
"""

__all__ = ["InputError", "input_file", "read_text", "read_json", "parse_json", "one_line"]


class InputError(ValueError):
    """Bad user input: the message names what was wrong and where (one line)."""


def input_file(path, what):
    """`path` as a Path when it names a file to read (a regular file or a pipe), else InputError:
    missing, a directory, or a device (``/dev/zero`` would be read forever)."""
    import stat
    from pathlib import Path

    path = Path(path)
    try:
        mode = path.stat().st_mode
    except FileNotFoundError:
        raise InputError(f"{path}: {what} not found") from None
    except OSError as e:
        raise InputError(f"{path}: cannot read {what} ({one_line(e.strerror or e)})") from None
    if stat.S_ISDIR(mode):
        raise InputError(f"{path}: is a directory, not a {what}")
    if not (stat.S_ISREG(mode) or stat.S_ISFIFO(mode)):
        raise InputError(f"{path}: is not a regular file (expected a {what})")
    if stat.S_ISREG(mode):  # say "permission denied" here, not "not an HDF5 file" from a parser
        try:
            open(path, "rb").close()
        except OSError as e:
            raise InputError(f"{path}: cannot read {what} ({one_line(e.strerror or e)})") from None
    return path


def read_text(path, what, unreadable=None):
    """The text of a file (UTF-8, a byte-order mark allowed).

    `unreadable` words the message for a file that exists but cannot be read as text (default
    ``"cannot read <what>"``).

    Raises
    ------
    InputError
        One line naming the file: missing, not a regular file, unreadable, or not text.
    """
    path = input_file(path, what)
    try:
        return path.read_text(encoding="utf-8-sig")  # a BOM (Windows editors) is not an error
    except FileNotFoundError:
        raise InputError(f"{path}: {what} not found") from None
    except (OSError, UnicodeDecodeError, MemoryError) as e:
        raise InputError(f"{path}: {unreadable or f'cannot read {what}'} ({one_line(e)})") from None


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
    text = read_text(path, what, f"not a readable JSON {what}")
    return parse_json(text, f"{path}", f"a readable JSON {what}")


def parse_json(text, where, what="a readable JSON file"):
    """``json.loads(text)``, with every way text can fail to be JSON as one InputError.

    Beyond syntax errors: nesting too deep for the parser (RecursionError), integers too long to
    convert (ValueError), text too large for memory.
    """
    import json

    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise InputError(f"{where}: not {what} ({e.msg} at line {e.lineno} column {e.colno})") from None
    except RecursionError:
        raise InputError(f"{where}: not {what} (nested too deeply)") from None
    except (ValueError, MemoryError) as e:
        raise InputError(f"{where}: not {what} ({one_line(e)})") from None


def one_line(e, limit=200):
    """An exception's message (or a string) on one line, at most `limit` characters; an exception
    without a message gives its type's name."""
    text = " ".join(str(e).split()) or (type(e).__name__ if isinstance(e, BaseException) else "")
    return text if len(text) <= limit else text[:limit] + "..."

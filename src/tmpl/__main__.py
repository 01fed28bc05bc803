"""The ``tmpl`` console script and ``python -m tmpl``: signal handling first, then the CLI.

Importing the CLI (typer, click) takes a moment; installing the handlers before it means a Ctrl-C
in that moment too ends with one line and status 130, not a traceback.
"""

import sys

from . import interrupt


def main():
    """Console-script entry point."""
    interrupt.install()
    try:
        from .cli import main as cli_main
    except interrupt.Interrupted as e:
        interrupt.settle()
        print(e.message, file=sys.stderr)
        sys.exit(e.exit_status)
    cli_main()


if __name__ == "__main__":
    main()

"""How the command line reports an error: bad input in one line, a bug in one line too, never a traceback
(unless asked for with VITADRAKE_TRACEBACK=1)."""

from __future__ import annotations

import os
import sys
from typing import Callable, Tuple, Type

# What bad input raises: a value or a scenario field (ValueError), a missing or unreadable file (OSError),
# a mesh whose grids cannot be allocated (MemoryError).
INPUT_ERRORS: Tuple[Type[BaseException], ...] = (ValueError, OSError, MemoryError)


def run_reporting_errors(prog: str, run: Callable[[], int], input_errors=INPUT_ERRORS) -> int:
    """``run()``, with ``input_errors`` as one line on stderr and exit code 2, anything else (a bug) as
    one line and exit code 1, the traceback only with VITADRAKE_TRACEBACK=1; Ctrl-C as one line and exit
    code 130 (the shell's for an interrupted command)."""
    try:
        return run()
    except KeyboardInterrupt:
        print(f"\n{prog}: interrupted", file=sys.stderr)
        return 130
    except input_errors as error:
        if os.environ.get("VITADRAKE_TRACEBACK"):
            raise
        print(f"{prog}: {one_line(error)}", file=sys.stderr)
        return 2
    except Exception as error:  # noqa: BLE001 - never a traceback for the user
        if os.environ.get("VITADRAKE_TRACEBACK"):
            raise
        print(f"{prog}: internal error, please report it: {type(error).__name__}: {one_line(error)} "
              "(VITADRAKE_TRACEBACK=1 shows the traceback)", file=sys.stderr)
        return 1


def one_line(error: BaseException) -> str:
    return " ".join(str(error).split()) or type(error).__name__

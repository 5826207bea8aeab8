"""How the command line reports an error: bad input in one line, a bug in one line too, never a traceback
(unless asked for with VITADRAKE_TRACEBACK=1)."""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
from typing import Callable, Tuple, Type

# What bad input raises: a value or a scenario field (ValueError), a missing or unreadable file (OSError),
# a mesh whose grids cannot be allocated (MemoryError).
INPUT_ERRORS: Tuple[Type[BaseException], ...] = (ValueError, OSError, MemoryError)


# The KeyboardInterrupt that a termination request (SIGTERM) raises under ``terminating_as_interrupt``.
SIGTERM_INTERRUPT = ("SIGTERM",)


def _terminated(signum, frame):
    raise KeyboardInterrupt(*SIGTERM_INTERRUPT)


@contextlib.contextmanager
def terminating_as_interrupt():
    """Within it, a termination request (a scheduler's or ``timeout``'s SIGTERM) raises
    ``KeyboardInterrupt("SIGTERM")``, so that it ends the work as Ctrl-C does: what is finished is kept,
    worker processes are stopped, and the message names the signal. Outside the main thread (where
    Python cannot set a handler) it changes nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


class StopRequest:
    """What :func:`stopping_at_a_boundary` saw: ``requested`` is None, or the first signal's name
    ("SIGINT", "SIGTERM")."""

    def __init__(self):
        self.requested: str | None = None


@contextlib.contextmanager
def stopping_at_a_boundary():
    """Within it, the first Ctrl-C (SIGINT, while Python's default handler has it) and the first SIGTERM
    that ``terminating_as_interrupt`` turns into an interrupt raise nothing: they set the yielded
    StopRequest's ``requested``, for a loop to stop at its next clean boundary. (A KeyboardInterrupt raised
    wherever the main thread happens to be would stop a Drake Simulator in the middle of an instant's
    events: one system's update done and another's not, one log written and another not.) A second signal
    raises KeyboardInterrupt as before (``KeyboardInterrupt("SIGTERM")`` for SIGTERM), for a loop that does
    not come back. Outside the main thread it changes nothing."""
    request = StopRequest()
    if threading.current_thread() is not threading.main_thread():
        yield request
        return
    previous = {}

    def asked(signum, frame):
        if request.requested is None:
            request.requested = signal.Signals(signum).name
            return
        raise KeyboardInterrupt(*(SIGTERM_INTERRUPT if signum == signal.SIGTERM else ()))

    for signum, interrupting in ((signal.SIGINT, signal.default_int_handler), (signal.SIGTERM, _terminated)):
        if signal.getsignal(signum) is interrupting:
            previous[signum] = signal.signal(signum, asked)
    try:
        yield request
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


def run_reporting_errors(prog: str, run: Callable[[], int], input_errors=INPUT_ERRORS,
                         interrupted_note: str | Callable[[], str] = "") -> int:
    """``run()``, with ``input_errors`` as one line on stderr and exit code 2, anything else (a bug) as
    one line and exit code 1, the traceback only with VITADRAKE_TRACEBACK=1; Ctrl-C as one line and exit
    code 130 (the shell's for an interrupted command), SIGTERM under ``terminating_as_interrupt`` as one
    line and exit code 143 (the shell's for a terminated one). ``interrupted_note``: what the user should
    know after an interruption (what was kept), added to its line; a callable is asked after the
    interruption (when what was kept depends on how far the work got)."""
    try:
        return run()
    except KeyboardInterrupt as error:
        terminated = error.args == SIGTERM_INTERRUPT
        note = interrupted_note() if callable(interrupted_note) else interrupted_note
        note = f"; {note}" if note else ""
        print(f"\n{prog}: {'terminated (SIGTERM)' if terminated else 'interrupted'}{note}", file=sys.stderr)
        return 143 if terminated else 130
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


def run_all(*steps: Callable[[], object]) -> None:
    """Calls every step, even when one raises (a second Ctrl-C during a shutdown, a full disk), then
    raises the first error: cleanup that stops at its first failure leaves devices open and temporary
    folders behind."""
    first = None
    for step in steps:
        try:
            step()
        except BaseException as error:  # noqa: BLE001 - re-raised below, after the other steps
            first = first or error
    if first is not None:
        raise first

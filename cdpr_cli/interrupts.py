"""Ctrl-C (SIGINT) and SIGTERM: at any moment of a run, exit 128 + the signal with one line and no
temporary output left.

Three things make that hold whatever the moment:

* :func:`install` is the first thing cdpr runs (before the command line is even imported): SIGTERM raises
  :class:`Terminated`, a KeyboardInterrupt, so both signals unwind through the same ``finally`` clauses
  that remove unfinished outputs. An inherited *ignored* SIGINT stays ignored (a background job of a
  script, which the shell shields from the terminal's Ctrl-C), as the classic ``if (signal(SIGINT,
  SIG_IGN) != SIG_IGN)`` idiom does.
* :func:`critical` holds a signal back while a temporary output is created and remembered for removal
  (a KeyboardInterrupt between ``mkdtemp`` and the ``try`` that removes it would leave it behind); it is
  raised when the section ends.
* :func:`received` remembers every signal: one raised inside a finaliser or a callback, where Python only
  prints "Exception ignored" and carries on, still ends the run with its exit code (the entry point asks
  :func:`pending` once the command has returned). After the command, :func:`teardown` makes a signal
  end the process at once (its outputs are complete; nothing is left to clean).

:func:`phase` is a test hook at the boundaries of a run's phases (startup, reading, filtering, writing,
teardown, exit: the interpreter's exit steps done; a sweep's listing, journal, results): with
``CDPR_TEST_SIGNAL=SIGTERM@writing`` the process that reaches that phase sends the signal to the cdpr process
(``@group``: to its process group, as a terminal's Ctrl-C) and waits there for it, so a test interrupts each
phase deterministically rather than after a sleep.
``CDPR_TEST_BARRIER=FILE``: only the first process to create FILE sends it (a batch's workers all reach
``writing``), and the file tells the test the phase was reached.
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
import time
from collections.abc import Iterator

from cdpr_cli.errors import CdprError

ENV_SIGNAL = "CDPR_TEST_SIGNAL"
ENV_BARRIER = "CDPR_TEST_BARRIER"
_ENV_MAIN = "CDPR_MAIN_PID"  # the cdpr process a test signal goes to (inherited by a pool's workers)
_HOOK_WAIT_S = 10.0  # the longest the hook waits for its signal to take effect (a bug, not a hang)


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where SIGINT raises KeyboardInterrupt: the same cleanup, exit code 143."""

    signum = signal.SIGTERM


_state = {"received": 0, "deferred": 0, "depth": 0, "raised": False, "more": 0, "teardown": False,
          "reported": False, "fired": False}


def exit_code(exc: BaseException | None = None) -> int:
    """128 + the signal of ``exc`` (a KeyboardInterrupt or Terminated), or of the first signal received."""
    signum = getattr(exc, "signum", None) or _state["received"] or signal.SIGINT
    return 128 + int(signum)


def _exception(signum: int) -> KeyboardInterrupt:
    _state["raised"] = True
    return Terminated() if signum == signal.SIGTERM else KeyboardInterrupt()


def _release() -> None:
    """Raise the signal held back by a :func:`critical` block, unless an earlier one is already unwinding."""
    signum, _state["deferred"] = _state["deferred"], 0
    if signum and not _more():
        raise _exception(signum)


def _more() -> bool:
    """A signal while the run unwinds from an earlier one: it lets the cleanup finish (True); a third one
    ends the process at once."""
    if not _state["raised"]:
        return False
    _state["more"] += 1
    if _state["more"] >= 2:
        if not _state["reported"]:
            os.write(2, interrupted_line(exit_code() - 128).encode())
        os._exit(exit_code())
    return True


class Interrupted(CdprError):
    """A run stopped by a signal, reported in its command's own words (a sweep: how many cells finished)."""

    def __init__(self, what: str, *, signum: int, **kw: str) -> None:
        super().__init__(what, **kw)
        self.exit_code = 128 + int(signum)


def _handler(signum: int, frame: object) -> None:
    if not _state["received"]:
        _state["received"] = signum
    if _state["teardown"]:  # the command is over: its outputs are complete, nothing to unwind
        if not _state["reported"]:
            os.write(2, interrupted_line(signum).encode())
        os._exit(128 + signum if not _state["reported"] else exit_code())
    if _state["depth"]:
        _state["deferred"] = _state["deferred"] or signum
        return
    if not _more():
        raise _exception(signum)


def interrupted_line(signum: int) -> str:
    return f"cdpr: interrupted ({signal.Signals(signum).name}); unfinished outputs were removed\n"


def die(exc: BaseException) -> None:
    """Say the interrupt and end the process now (it came before the command line existed: nothing to clean);
    a second signal is blocked meanwhile (one line)."""
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
    os.write(2, interrupted_line(exit_code(exc) - 128).encode())
    os._exit(exit_code(exc))


def install() -> None:
    """SIGINT and SIGTERM raise (main thread only: Python runs handlers there); an ignored SIGINT stays so."""
    if threading.current_thread() is not threading.main_thread():
        return
    os.environ[_ENV_MAIN] = str(os.getpid())  # (a pool's workers inherit it; they do not install)
    if signal.getsignal(signal.SIGINT) is not signal.SIG_IGN:
        signal.signal(signal.SIGINT, _handler)
    signal.signal(signal.SIGTERM, _handler)


def pending() -> int:
    """A signal received but never reported (raised where Python swallowed it): the run must still end with it."""
    return 0 if _state["reported"] else _state["received"]


def reported() -> None:
    """The interrupt was reported (its one line printed): a later signal adds no second line."""
    _state["reported"] = True


def teardown() -> None:
    """From now on a signal ends the process at once, with its line unless one was printed."""
    _state["teardown"] = True


@contextlib.contextmanager
def critical() -> Iterator[None]:
    """Hold SIGINT/SIGTERM back inside the block (main thread); one that came is raised as the block ends."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _state["depth"] += 1
    try:
        yield
    finally:
        _state["depth"] -= 1
    if not _state["depth"]:
        _release()


def held(signum: int) -> bool:
    """For a handler of a process without cdpr's (a batch's worker): in a :func:`critical` block the signal is
    held for the block's end, where it is raised (True); else it may raise now (False)."""
    if not _state["depth"]:
        return False
    _state["deferred"] = _state["deferred"] or signum
    return True


@contextlib.contextmanager
def allowed() -> Iterator[None]:
    """Inside a :func:`critical` block, a block where signals raise again (a command inside the parsing)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    depth, _state["depth"] = _state["depth"], 0
    try:
        _release()
        yield
    finally:
        _state["depth"] = depth


# ----------------------------------------------------------------------------------------------- test hook

def phase(name: str) -> None:
    """The test hook (module docstring); nothing unless ``CDPR_TEST_SIGNAL`` names this phase."""
    spec = os.environ.get(ENV_SIGNAL)
    if not spec:
        return
    sig_name, _, rest = spec.partition("@")
    at, _, to = rest.partition("@")
    if at != name or _state["fired"]:
        return
    _state["fired"] = True
    barrier = os.environ.get(ENV_BARRIER)
    if barrier:
        try:
            os.close(os.open(barrier, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
        except FileExistsError:
            return
    signum = signal.Signals[sig_name]
    if to == "group":
        os.killpg(os.getpgrp(), signum)
    else:
        os.kill(int(os.environ.get(_ENV_MAIN, os.getpid())), signum)
    deadline = time.monotonic() + _HOOK_WAIT_S
    while time.monotonic() < deadline:  # the handler raises here (or a pool worker is stopped here)
        time.sleep(0.01)

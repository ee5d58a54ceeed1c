"""Interrupts: SIGINT (Ctrl-C) and SIGTERM (``kill``) stop long work cleanly.

:func:`handling_signals` makes SIGINT (Ctrl-C) and SIGTERM (``kill``) raise
:class:`Interrupted` in the main thread, so a command stops within a few seconds with exit
status 128 + the signal (130, 143) and one line. Code that must not be cut in half (a pair of
files that belong together, one IPOPT solve) runs in :func:`deferred`: a signal there is only
recorded and raised when the block ends. Two facts shape this:

- IPOPT inside CasADi polls Python's signal handlers during a solve; the exception raised
  there is swallowed (CasADi warns ``KeyboardInterruptException``, the solve returns
  ``NonIpopt_Exception_Thrown`` within an iteration) and the caller used to go on as if the
  solve had merely failed. :mod:`mjdrift.primitives.trajopt` takes that return status for the
  interrupt, drops the warning and raises :func:`interrupt`; :func:`is_interrupt` recognises
  an interrupt that surfaced as another exception out of a C extension (a SystemError whose
  cause is the KeyboardInterrupt).
- Worker processes must not react to the interrupt themselves (a terminal's Ctrl-C reaches
  the whole process group): the command stops them. While the guard is active, processes
  started by ``multiprocessing`` with *spawn* inherit SIGINT ignored (their SIGTERM stays the
  default, which is how ``Pool.terminate`` stops them), and *forked* ones reset both on fork.

A third signal while a command is already stopping ends the process at once. And since
Python runs signal handlers only between bytecodes, a main thread stuck in a long C call that
never checks for signals (CasADi building a solver takes seconds) would not react at all: a
watchdog thread, woken by the signal itself (``signal.set_wakeup_fd``), ends the process with
the right exit status and one line if the handler has not run within :data:`GRACE_S`
seconds (nothing is half-written then either: every result file is written atomically).
"""


from __future__ import annotations

import contextlib
import multiprocessing.util
import os
import signal
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass

SIGNALS = (signal.SIGINT, signal.SIGTERM)
_FORCE_AFTER = 3  # the third signal while stopping kills the process outright
GRACE_S = 3.0  # s the main thread has to run the handler before the watchdog ends the process
# s a raised interrupt has to end the command: C code that calls back into Python (CasADi
# building a solver) may print and drop the exception, and the work would go on unstopped
SWALLOWED_S = 3.0


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM arrived while a command was working."""

    def __init__(self, signum: int):
        self.signum = int(signum)
        super().__init__(self.name)

    @property
    def name(self) -> str:
        return signal_name(self.signum)

    @property
    def exit_status(self) -> int:
        return 128 + self.signum


def signal_name(signum: int | None) -> str:
    """``"SIGINT"`` for 2; a KeyboardInterrupt without a known signal is reported as SIGINT."""
    try:
        return signal.Signals(signum if signum is not None else signal.SIGINT).name
    except ValueError:
        return f"signal {signum}"


def exit_status(exc: BaseException | None = None) -> int:
    """128 + the signal that stopped the command (130 for a plain KeyboardInterrupt)."""
    signum = _state.received
    if signum is None and isinstance(exc, Interrupted):
        signum = exc.signum
    return 128 + (signum if signum is not None else signal.SIGINT)


@dataclass
class _State:
    active: bool = False
    owner: int = 0  # the pid that installed the handlers
    received: int | None = None  # the first signal received
    count: int = 0  # signals received
    depth: int = 0  # nesting of deferred()
    raised: bool = False  # the interrupt has been raised to the program once
    taken: bool = False  # the program took it to stop by itself (take())
    prog: str = "mjdrift"  # the command as typed, for the watchdog's line
    resume: str = ""  # how to go on after a forced stop, for the watchdog's line
    delivered: int = 0  # signals the watchdog was woken for
    locks: tuple = ()  # lock files held (the watchdog removes them)


_state = _State()


def _handler(signum, frame) -> None:
    if os.getpid() != _state.owner:  # a child forked without the at-fork hook: default
        _reset_child()
        os.kill(os.getpid(), signum)
        return
    _state.count += 1
    if _state.received is None:
        _state.received = signum
    if _state.count >= _FORCE_AFTER:
        signal.signal(signum, signal.SIG_DFL)  # asked three times: stop now
        os.kill(os.getpid(), signum)
        return
    if _state.depth or _state.raised:
        return  # recorded; raised when the deferred block ends (or already stopping)
    _state.raised = True
    raise Interrupted(_state.received)


def _reset_child() -> None:
    """In a child process: the parent owns the interrupt."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        signal.set_wakeup_fd(-1)
    _state.active = False


def _watchdog(read_fd: int, owner: int) -> None:
    """Woken by each signal (the wakeup fd): if the main thread has not run the handler
    within GRACE_S, it is stuck in C code: end the process now, as the handler would have."""
    while True:
        try:
            data = os.read(read_fd, 64)
        except OSError:
            return
        if not data:
            return  # the guard closed the pipe
        signums = [b for b in data if b in SIGNALS]
        if not signums or os.getpid() != owner:
            continue
        _state.delivered += len(signums)
        time.sleep(GRACE_S)
        if _state.active and _state.count < _state.delivered:
            _exit_now(signums[0], "inside a computation that does not check for interrupts")
        if _state.active and _state.raised and not _state.taken:
            time.sleep(SWALLOWED_S)
            if _state.active and _state.depth == 0 and not _state.taken:
                _exit_now(signums[0], "after a computation dropped the interrupt")


def _exit_now(fallback: int, where: str) -> None:
    """End the process as the handler would have: locks removed, one line, 128 + signal."""
    signum = _state.received if _state.received is not None else fallback
    for lock in _state.locks:
        with contextlib.suppress(OSError):
            os.unlink(lock)
    resume = f"; {_state.resume}" if _state.resume else ""
    line = (f"{_state.prog}: interrupted by {signal_name(signum)}; stopped at once {where} "
            f"(finished results are kept{resume})\n")
    # Straight to file descriptor 2: the main thread may be inside contextlib.redirect_stderr
    # (an IPOPT solve captures CasADi's warnings), where sys.stderr is a StringIO that
    # os._exit would discard with the line.
    with contextlib.suppress(Exception):  # what the real stderr holds goes first
        sys.__stderr__.flush()
    with contextlib.suppress(OSError):
        os.write(2, line.encode(errors="replace"))
    os._exit(128 + signum)


def _after_fork_child() -> None:
    if _state.active:
        _reset_child()


os.register_at_fork(after_in_child=_after_fork_child)

_spawnv_passfds = multiprocessing.util.spawnv_passfds


def _spawnv_ignoring_sigint(*args, **kwargs):
    """multiprocessing's spawn with SIGINT ignored across the fork and exec: the new
    interpreter keeps it ignored (Python installs its KeyboardInterrupt handler only over the
    default disposition). A SIGINT arriving within these microseconds is lost. From another
    thread (Dask's nanny starts its worker processes in its event loop's thread), where the
    disposition cannot be changed, SIGINT is blocked in that thread across the fork and exec
    instead, as multiprocessing's resource tracker does: the new interpreter inherits the
    mask and never receives it."""
    if threading.current_thread() is not threading.main_thread():
        mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
        try:
            return _spawnv_passfds(*args, **kwargs)
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, mask)
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        return _spawnv_passfds(*args, **kwargs)
    finally:
        signal.signal(signal.SIGINT, previous)


@contextlib.contextmanager
def handling_signals(prog: str = "mjdrift", resume: str = "") -> Iterator[None]:
    """SIGINT and SIGTERM raise :class:`Interrupted` while the block runs (see the module
    doc; ``prog``, the command as typed, names it in the watchdog's line, and ``resume``, if
    given, tells there how to go on, e.g. "run the same command again to resume"); the
    previous handlers are restored afterwards. Nested use and use outside the main thread
    change nothing."""
    if _state.active or threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.getsignal(s) for s in SIGNALS}
    _state.__init__(active=True, owner=os.getpid(), prog=prog, resume=resume)
    read_fd, write_fd = os.pipe()
    os.set_blocking(write_fd, False)
    previous_wakeup = signal.set_wakeup_fd(write_fd, warn_on_full_buffer=False)
    threading.Thread(target=_watchdog, args=(read_fd, os.getpid()), daemon=True,
                     name="mjdrift-interrupt-watchdog").start()
    for s in SIGNALS:
        signal.signal(s, _handler)
    multiprocessing.util.spawnv_passfds = _spawnv_ignoring_sigint
    try:
        yield
    finally:
        multiprocessing.util.spawnv_passfds = _spawnv_passfds
        for s, handler in previous.items():
            signal.signal(s, handler if handler is not None else signal.SIG_DFL)
        signal.set_wakeup_fd(previous_wakeup)
        _state.__init__()
        os.close(write_fd)  # the watchdog reads EOF and ends
        os.close(read_fd)


def active() -> bool:
    """Whether a command's signal handling is installed in this process."""
    return _state.active and os.getpid() == _state.owner


def pending() -> int | None:
    """The signal received, if any (None without an active guard)."""
    return _state.received if active() else None


def take() -> int | None:
    """The signal received, if any, marked as raised: the caller stops the work itself (the
    run loop ends its episode with a summary) instead of letting :class:`Interrupted` fly."""
    signum = pending()
    if signum is not None:
        _state.raised = True
        _state.taken = True
    return signum


def check() -> None:
    """Raise :class:`Interrupted` now if a signal has been received and not yet raised."""
    if active() and _state.received is not None and not _state.raised:
        _state.raised = True
        raise Interrupted(_state.received)


@contextlib.contextmanager
def deferred() -> Iterator[None]:
    """Signals during the block are recorded, and raised as :class:`Interrupted` when it
    ends normally (not if it raises, and only once per command). Nestable; a no-op without
    an active guard."""
    _state.depth += 1
    try:
        yield
    finally:
        _state.depth -= 1
    if not _state.depth:
        check()


@contextlib.contextmanager
def stopping() -> Iterator[None]:
    """For the few writes a command makes after it was interrupted (a summary saying so):
    further signals are recorded, not raised (a third one still kills the process)."""
    _state.raised = True
    _state.depth += 1
    try:
        yield
    finally:
        _state.depth -= 1


def is_interrupt(exc: BaseException) -> bool:
    """Whether ``exc`` is, or was caused by, an interrupt (an exception raised in a C
    extension's callback while a KeyboardInterrupt was pending arrives as its cause, e.g. a
    SystemError from CasADi), or a signal has been received."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, KeyboardInterrupt):
            return True
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return pending() is not None


def interrupt(message: str = "interrupted") -> KeyboardInterrupt:
    """The exception to raise for an interrupt detected after the fact (e.g. IPOPT's return
    status): :class:`Interrupted` with the signal received under a command's handling, else
    a plain KeyboardInterrupt."""
    signum = pending()
    if signum is not None:
        _state.raised = True
        return Interrupted(signum)
    return KeyboardInterrupt(message)


# --------------------------------------------------------------------------------------------
# Output folders
# --------------------------------------------------------------------------------------------


def hold_lock(path: str) -> None:
    """Record a lock file this process holds (a forced exit removes it)."""
    _state.locks = (*_state.locks, path)


def release_lock(path: str) -> None:
    """Forget a lock file this process has released."""
    _state.locks = tuple(lock for lock in _state.locks if lock != path)

"""What every command does around its work: interrupts and output folders.

Interrupts. :func:`handling_signals` makes SIGINT (Ctrl-C) and SIGTERM (``kill``) raise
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

Output folders. :class:`OutputFolder` and :class:`OutputFile` check an output location before
any work (creatable, writable, not a file where a folder is wanted, no outputs of an earlier
run unless ``--overwrite``), hold a lock (``.mjdrift.lock``, ``flock``) while the command
writes so that two processes never write one folder, and with ``overwrite`` delete the
earlier outputs first. The policy is the README's "Commands" section.
"""

from __future__ import annotations

import contextlib
import fnmatch
import multiprocessing.util
import os
import re
import shutil
import signal
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from mjdrift.cli import UsageError
from mjdrift.files import is_partial

SIGNALS = (signal.SIGINT, signal.SIGTERM)
LOCK_NAME = ".mjdrift.lock"
_FORCE_AFTER = 3  # the third signal while stopping kills the process outright
GRACE_S = 3.0  # s the main thread has to run the handler before the watchdog ends the process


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
    prog: str = "mjdrift"  # the command as typed, for the watchdog's line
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
            signum = _state.received if _state.received is not None else signums[0]
            for lock in _state.locks:
                with contextlib.suppress(OSError):
                    os.unlink(lock)
            with contextlib.suppress(Exception):
                sys.stderr.write(f"{_state.prog}: interrupted by {signal_name(signum)}; "
                                 f"stopped at once inside a computation that does not check "
                                 f"for interrupts (finished results are kept)\n")
                sys.stderr.flush()
            os._exit(128 + signum)


def _after_fork_child() -> None:
    if _state.active:
        _reset_child()


os.register_at_fork(after_in_child=_after_fork_child)

_spawnv_passfds = multiprocessing.util.spawnv_passfds


def _spawnv_ignoring_sigint(*args, **kwargs):
    """multiprocessing's spawn with SIGINT ignored across the fork and exec: the new
    interpreter keeps it ignored (Python installs its KeyboardInterrupt handler only over the
    default disposition). A SIGINT arriving within these microseconds is lost."""
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        return _spawnv_passfds(*args, **kwargs)
    finally:
        signal.signal(signal.SIGINT, previous)


@contextlib.contextmanager
def handling_signals(prog: str = "mjdrift") -> Iterator[None]:
    """SIGINT and SIGTERM raise :class:`Interrupted` while the block runs (see the module
    doc; ``prog``, the command as typed, names it in the watchdog's line); the previous
    handlers are restored afterwards. Nested use and use outside the main thread change
    nothing."""
    if _state.active or threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.getsignal(s) for s in SIGNALS}
    _state.__init__(active=True, owner=os.getpid(), prog=prog)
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

def path_arg(text: str) -> Path:
    """argparse ``type`` of a path option: an empty name is an error (``Path("")`` would be the
    current directory)."""
    if not text.strip():
        raise ValueError("empty path")
    if "\0" in text:
        raise ValueError("path contains a NUL byte")
    return Path(text)


path_arg.__name__ = "path"  # argparse names the type in its message: "invalid path value"


def safe_name(name: str, limit: int = 60) -> str:
    """``name`` (e.g. a task's, from a task file) as one harmless path component: letters,
    digits, ``._-`` kept, anything else ``_``, no leading dot, at most ``limit`` characters."""
    text = re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("._") or "task"
    return text[:limit]


def _nearest_existing(path: Path) -> Path:
    for parent in (path, *path.parents):
        if os.path.lexists(parent):
            return parent
    return Path(".")


def _check_creatable(path: Path, option: str) -> None:
    """UsageError unless ``path`` (a folder) exists as a writable folder or can be created."""
    shown = f"{option} {path}"
    if os.path.lexists(path) and not path.exists():
        raise UsageError(f"{shown}: a broken symbolic link or a symlink loop")
    if path.exists():
        if not path.is_dir():
            raise UsageError(f"{shown}: exists and is not a directory")
        if not os.access(path, os.W_OK | os.X_OK):
            raise UsageError(f"{shown}: not writable (permission denied)")
        return
    base = _nearest_existing(path.parent)
    if not base.is_dir():
        raise UsageError(f"{shown}: cannot be created: {base} is not a directory")
    if not os.access(base, os.W_OK | os.X_OK):
        raise UsageError(f"{shown}: cannot be created: {base} is not writable "
                         f"(permission denied)")


def _inside_package(path: Path) -> bool:
    from mjdrift.resources import is_installed_copy

    if not is_installed_copy():
        return False
    package = Path(__file__).resolve().parents[1]
    return path.resolve().is_relative_to(package)


# What each command writes into its output folder (fnmatch patterns; "name/" a sub-folder
# whose content is the command's too, see SUB_OUTPUTS), and the names that identify a folder as
# that command's (SIGNATURES: no other command writes into such a folder).
RUN_FILES = ("summary.json", "log.csv", "log.npz", "log.columns.json", "path.png",
             "errors.png", "inertia.png", "video.mp4")
OUTPUTS: dict[str, tuple[str, ...]] = {
    "run": RUN_FILES,
    "compare": ("comparison.json", "comparison.png", "planner/", "no_planner/",
                "model_inversion/"),
    "evaluate": ("inertia_report.json", "average.png", "tracking.png"),
    "identify": ("identification.json", "identification.png"),
    "calibrate": ("manifest.json", "README.md", "calibration_state.json",
                  "calibration_report.json", "calibration.png", "ideal/", "real/", "table/"),
}
SUB_OUTPUTS: dict[str, tuple[str, ...]] = {"compare": (*RUN_FILES, "error.txt"),
                                           "calibrate": ("*",)}
SIGNATURES: dict[str, tuple[str, ...]] = {
    "run": ("summary.json",), "compare": ("comparison.json",),
    "evaluate": ("inertia_report.json",), "identify": ("identification.json",),
    "calibrate": ("manifest.json", "calibration_state.json"),
}
RESUMABLE = ("calibrate",)  # its folder is continued (a library build resumes)


class OutputFolder:
    """The output folder of ``command`` (a key of :data:`OUTPUTS`; module doc). Use
    :meth:`check` before any work, then ``with folder:`` around the writing (creates, locks,
    clears with ``overwrite``); the lock is released and its file removed afterwards.

    Refused: a folder with another command's outputs (:data:`SIGNATURES`), always; one with
    this command's earlier outputs unless ``overwrite`` (they are deleted first, nothing
    else in the folder is) or the command is :data:`RESUMABLE` (it continues them)."""

    def __init__(self, command: str, path: str | Path, *, option: str = "--out",
                 overwrite: bool = False):
        self.command = command
        self.path = Path(path)
        self.outputs = OUTPUTS[command]
        self.sub_outputs = SUB_OUTPUTS.get(command, ())
        self.option = option
        self.overwrite = overwrite
        self._fd: int | None = None

    # --- what is there ----------------------------------------------------------------------
    def _matches(self, name: str, patterns: tuple[str, ...]) -> bool:
        return is_partial(name) or any(fnmatch.fnmatchcase(name, p) for p in patterns
                                       if not p.endswith("/"))

    def earlier_outputs(self) -> list[str]:
        """Names in the folder that an earlier run of the command wrote (sorted)."""
        if not self.path.is_dir():
            return []
        found = []
        subs = {p[:-1] for p in self.outputs if p.endswith("/")}
        for entry in sorted(os.listdir(self.path)):
            full = self.path / entry
            if entry in subs and full.is_dir() and not full.is_symlink():
                if any(self._matches(n, self.sub_outputs) for n in os.listdir(full)):
                    found.append(entry + "/")
            elif entry != LOCK_NAME and self._matches(entry, self.outputs) and (
                    full.is_file() or full.is_symlink()):
                found.append(entry)
        return found

    def foreign_outputs(self) -> tuple[str, list[str]] | None:
        """(command, names) of another command's outputs in the folder, if any."""
        for other, names in SIGNATURES.items():
            if other != self.command:
                present = [n for n in names if (self.path / n).is_file()]
                if present:
                    return other, present
        return None

    def check(self) -> None:
        """UsageError (exit 2) if the command cannot or must not write here (module doc)."""
        _check_creatable(self.path, self.option)
        if _inside_package(self.path):
            raise UsageError(f"{self.option} {self.path}: inside the installed mjdrift package; "
                             f"choose a folder of your own")
        self._refuse_earlier()

    def _refuse_earlier(self) -> None:
        foreign = self.foreign_outputs()
        if foreign is not None:
            raise UsageError(f"{self.option} {self.path} holds the outputs of `{foreign[0]}` "
                             f"({', '.join(foreign[1])}); choose another folder")
        if self.overwrite or self.command in RESUMABLE:
            return
        earlier = self.earlier_outputs()
        if earlier:
            shown = ", ".join(earlier[:6]) + (", ..." if len(earlier) > 6 else "")
            raise UsageError(f"{self.option} {self.path} already holds the outputs of an "
                             f"earlier run ({shown}); pass --overwrite to replace them, or "
                             f"choose another folder")

    # --- the lock ---------------------------------------------------------------------------
    def __enter__(self) -> OutputFolder:
        try:
            self.path.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise UsageError(f"{self.option} {self.path}: cannot create "
                             f"({exc.strerror or exc})") from None
        self._fd = lock_folder(self.path, self.option)
        try:
            self._refuse_earlier()  # another process may have written since check()
            if self.overwrite:
                self.clear()
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def __exit__(self, *exc) -> None:
        if self._fd is not None:
            unlock_folder(self.path, self._fd)
            self._fd = None

    def clear(self) -> list[str]:
        """Delete the earlier outputs (only the command's own names); returns them."""
        removed = self.earlier_outputs()
        with deferred():  # all of them, or (interrupted before) none
            for name in removed:
                full = self.path / name.rstrip("/")
                if name.endswith("/"):
                    for inner in os.listdir(full):
                        if self._matches(inner, self.sub_outputs):
                            _remove(full / inner)
                    with contextlib.suppress(OSError):
                        full.rmdir()  # only if nothing else is left in it
                else:
                    _remove(full)
        return removed


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    else:
        path.unlink(missing_ok=True)


class OutputFile:
    """An output file (``benchmark --out FILE.json``): its folder creatable and writable, not
    a directory itself, an existing file refused unless ``overwrite``; the folder is locked
    while the command writes (``with``)."""

    def __init__(self, path: str | Path, *, option: str = "--out", overwrite: bool = False,
                 refuse_existing: bool = True):
        self.path = Path(path)
        self.option = option
        self.overwrite = overwrite
        self.refuse_existing = refuse_existing
        self._fd: int | None = None

    def check(self) -> None:
        shown = f"{self.option} {self.path}"
        if os.path.lexists(self.path) and not self.path.exists():
            raise UsageError(f"{shown}: a broken symbolic link or a symlink loop")
        if self.path.is_dir():
            raise UsageError(f"{shown}: is a directory, expected a file name")
        if self.path.exists():
            if not os.access(self.path, os.W_OK) or not os.access(self.path.parent,
                                                                   os.W_OK | os.X_OK):
                raise UsageError(f"{shown}: not writable (permission denied)")
            if self.refuse_existing and not self.overwrite:
                raise UsageError(f"{shown} already exists (an earlier run's); pass --overwrite "
                                 f"to replace it, or choose another name")
        base = _nearest_existing(self.path.parent)
        if not base.is_dir():
            raise UsageError(f"{shown}: cannot be created: {base} is not a directory")
        _check_creatable(self.path.parent, f"{self.option} folder of")
        if _inside_package(self.path):
            raise UsageError(f"{shown}: inside the installed mjdrift package; choose a file of "
                             f"your own")

    def __enter__(self) -> OutputFile:
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise UsageError(f"{self.option} {self.path}: cannot create its folder "
                             f"({exc.strerror or exc})") from None
        self._fd = lock_folder(self.path.parent, self.option)
        return self

    def __exit__(self, *exc) -> None:
        if self._fd is not None:
            unlock_folder(self.path.parent, self._fd)
            self._fd = None


def lock_folder(folder: Path, option: str = "--out") -> int:
    """An exclusive ``flock`` on ``folder/.mjdrift.lock`` (created; holds the pid), or
    UsageError naming the process that holds it. The lock file is unlinked on release, so a
    lock taken on a file that was unlinked meanwhile is retried on the new one."""
    import fcntl

    path = folder / LOCK_NAME
    while True:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise UsageError(f"{option} {folder}: cannot create its lock file "
                             f"({exc.strerror or exc})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            try:
                holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
            finally:
                os.close(fd)
            raise UsageError(f"{option} {folder} is in use by another mjdrift process (pid "
                             f"{holder}); wait for it to finish or choose another folder") \
                from None
        try:
            same = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
            _state.locks = (*_state.locks, str(path))
            return fd
        os.close(fd)  # released and unlinked by its holder in between: take the new one


def unlock_folder(folder: Path, fd: int) -> None:
    path = str(folder / LOCK_NAME)
    _state.locks = tuple(lock for lock in _state.locks if lock != path)
    with contextlib.suppress(OSError):
        os.unlink(path)
    os.close(fd)

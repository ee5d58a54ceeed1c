"""What every command does around its work: output folders (interrupts: :mod:`mjdrift.interrupts`).

Output folders. :class:`OutputFolder` and :class:`OutputFile` check an output location before
any work (creatable, writable, not a file where a folder is wanted, no outputs of an earlier
run unless ``--overwrite``), hold a lock (``.mjdrift.lock``, ``flock``) while the command
writes so that two processes never write one folder, and with ``overwrite`` delete the
earlier outputs first. The policy is the README's "Commands" section.
"""


from __future__ import annotations

import contextlib
import fnmatch
import os
import re
import shutil
from pathlib import Path

from mjdrift.cli import UsageError
from mjdrift.files import is_partial
from mjdrift.interrupts import deferred, hold_lock, release_lock

LOCK_NAME = ".mjdrift.lock"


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
                  "calibration_report.json", "calibration.png", "identification/", "ideal/",
                  "real/", "table/"),
    # sweep, robustness and ablation (one machinery; the runs' folders are named by the rows,
    # see mjdrift.cli.sweep.SweepFolder)
    "sweep": ("results.jsonl", "sweep.json", "sweep.lock", "report.md", "success.png",
              "landing.png", "envelope.png", "robustness.json", "robustness.md", "ablation.json",
              "ablation.md"),
}
SUB_OUTPUTS: dict[str, tuple[str, ...]] = {"compare": (*RUN_FILES, "error.txt"),
                                           "calibrate": ("*",), "sweep": ("*",)}
SIGNATURES: dict[str, tuple[str, ...]] = {
    "run": ("summary.json",), "compare": ("comparison.json",),
    "evaluate": ("inertia_report.json",), "identify": ("identification.json",),
    "calibrate": ("manifest.json", "calibration_state.json"),
    "sweep": ("sweep.json", "results.jsonl"),
}
# Their folder is continued (a library build resumes; a sweep resumes the same sweep, see
# mjdrift.cli.sweep.SweepFolder).
RESUMABLE = ("calibrate", "sweep")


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
            hold_lock(str(path))
            return fd
        os.close(fd)  # released and unlinked by its holder in between: take the new one


def unlock_folder(folder: Path, fd: int) -> None:
    path = str(folder / LOCK_NAME)
    release_lock(path)
    with contextlib.suppress(OSError):
        os.unlink(path)
    os.close(fd)

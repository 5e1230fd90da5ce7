"""Output directories written whole: a run fills a staging dir beside the target and
swaps it in at the end, so DIR holds the previous complete result or the new one.

* :func:`check_out` rejects an unusable ``--out`` (not creatable, not a directory,
  not writable) as a :class:`~piezoctl.config.ConfigError` before anything runs.
* :func:`staged_dir` is the context manager that does the writing. Its staging dir,
  ``.<name>.partial`` in the parent, is created with ``mkdir`` (atomic), so it is
  also the lock: a second writer of the same DIR fails with a one-line error naming
  the pid that holds it. A staging dir left by a killed process (its pid is gone) is
  removed and taken over. On an exception or Ctrl-C the staging dir is removed and
  DIR is untouched.
* Only a piezoctl output is replaced: an existing non-empty DIR must hold the marker
  file ``.piezoctl-out`` (or be recognised by the caller), so ``--out .`` cannot swap
  away a user's directory.
* The swap uses Linux ``renameat2(RENAME_EXCHANGE)`` (glibc >= 2.28, through
  ctypes: the standard library has no atomic exchange); elsewhere it falls back to
  two renames, which leave DIR missing (never mixed) for the instant between them.
"""
from __future__ import annotations

import contextlib
import ctypes
import errno
import os
import shutil
import tempfile
from pathlib import Path

from piezoctl.config import ConfigError

__all__ = ["check_out", "staged_dir", "OutLocked"]

_PID_FILE = ".piezoctl-writer"

#: SIGINTs seen by :func:`on_sigint`. A library that checks for signals itself (CasADi
#: calls PyErr_CheckSignals inside its evaluations) can swallow the KeyboardInterrupt, so
#: the record is what staged_dir consults before it swaps a result in.
INTERRUPTS: list = []


def on_sigint(signum, frame):
    """SIGINT handler of the CLI: remember the interrupt, then raise as Python's does."""
    INTERRUPTS.append(signum)
    raise KeyboardInterrupt
_AT_FDCWD, _RENAME_EXCHANGE = -100, 2


class OutLocked(ConfigError):
    """Another live process is writing the same output directory."""


def _reason(e: OSError) -> str:
    return e.strerror or str(e)


def check_out(out: str | os.PathLike, flag: str = "--out", is_file: bool = False) -> Path:
    """The absolute path of *out* if a run can write it, else ConfigError(flag, ...).

    Writes nothing that stays: for a directory, *out* must not be an existing
    non-directory; for a file (``is_file``), not an existing directory; and a file
    must be creatable in the nearest existing ancestor (a probe file, removed at once;
    the missing directories are created by the writer).
    """
    path = Path(os.path.abspath(os.fspath(out)))
    if is_file and path.is_dir():
        raise ConfigError(flag, f"{os.fspath(out)} is a directory")
    if not is_file and path.exists() and not path.is_dir():
        raise ConfigError(flag, f"{os.fspath(out)} exists and is not a directory")
    base = path.parent
    while not base.exists() and base != base.parent:
        base = base.parent
    if not base.is_dir():
        raise ConfigError(flag, f"cannot create {path}: {base} is not a directory")
    try:  # the only reliable test (root, read-only mounts, /proc): create a file there
        fd, probe = tempfile.mkstemp(prefix=".piezoctl-", suffix=".probe", dir=base)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise ConfigError(flag, f"cannot write in {base}: {_reason(e)}") from None
    return path


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _holder(stage: Path) -> int | None:
    try:
        return int((stage / _PID_FILE).read_text().strip())
    except (OSError, ValueError):
        return None


def _take_lock(stage: Path, out: Path, flag: str) -> None:
    for _ in range(3):
        try:
            os.mkdir(stage)
        except FileExistsError:
            pid = _holder(stage)
            if pid is None or _pid_alive(pid):
                who = f"pid {pid}" if pid is not None else "a process starting up"
                raise OutLocked(flag, f"{out} is being written by another "
                                      f"piezoctl ({who}); if none runs, remove {stage}") from None
            # left by a killed run: move it aside (atomic, so one taker wins), then remove
            aside = stage.with_name(f"{stage.name}.stale-{os.getpid()}")
            with contextlib.suppress(FileNotFoundError):
                os.replace(stage, aside)
                shutil.rmtree(aside, ignore_errors=True)
            continue
        except OSError as e:
            raise ConfigError(flag, f"cannot create {stage}: {_reason(e)}") from None
        (stage / _PID_FILE).write_text(f"{os.getpid()}\n")
        return
    raise OutLocked(flag, f"cannot take {stage}: it keeps reappearing")


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swap two existing paths; False if the platform cannot."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    rc = fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE)
    if rc == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP):
        return False
    raise OSError(err, os.strerror(err), os.fspath(a))


def _swap_in(stage: Path, out: Path) -> None:
    if not out.exists():
        os.replace(stage, out)
        return
    if _exchange(stage, out):   # stage now holds the previous result
        shutil.rmtree(stage, ignore_errors=True)
        return
    old = out.with_name(f".{out.name}.old-{os.getpid()}")
    os.replace(out, old)
    os.replace(stage, out)
    shutil.rmtree(old, ignore_errors=True)


MARKER = ".piezoctl-out"


def _replaceable(out: Path, owned) -> bool:
    """May *out* be replaced whole? Yes if it does not exist, is empty, holds the marker
    of a piezoctl output, or *owned* recognises it (a tree written before the marker)."""
    if not out.exists():
        return True
    names = {p.name for p in out.iterdir()}
    return not names or MARKER in names or bool(owned and owned(names))


@contextlib.contextmanager
def staged_dir(out: str | os.PathLike, flag: str = "--out", owned=None, mark: bool = True):
    """Yield a fresh empty staging directory for *out*; swap it in on success.

    An existing *out* is replaced only when it is a piezoctl output (see _replaceable;
    *owned*: set of entry names -> bool, for trees without the marker): ``--out .`` or
    ``--out ~`` must never swap away a user's directory. *mark*: leave the marker file
    in the result (off for trees compared file by file, like generated/).

    Raises ConfigError (exit 2, one line) for such a directory, and OutLocked when
    another live process writes *out*. On any exception, KeyboardInterrupt included,
    the staging dir is removed and *out* keeps its previous content.
    """
    out = check_out(out, flag)
    if not _replaceable(out, owned):
        raise ConfigError(flag, f"{out} is a non-empty directory that piezoctl did not write "
                                f"(no {MARKER}); name a new or empty directory")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ConfigError(flag, f"cannot create {out.parent}: {_reason(e)}") from None
    stage = out.with_name(f".{out.name}.partial")
    _take_lock(stage, out, flag)
    try:
        yield stage
        if INTERRUPTS:  # interrupted, and the exception lost on the way: never swap in
            raise KeyboardInterrupt
        (stage / _PID_FILE).unlink()
        if mark:
            (stage / MARKER).write_text("written by piezoctl; the next run replaces this directory whole\n")
        _swap_in(stage, out)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise

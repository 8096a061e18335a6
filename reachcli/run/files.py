"""Writing outputs safely: checked before the work, written whole or not at all, one line when it fails.

An output is built in memory (HDF5 through h5py's file-object support, checkpoints through
``torch.save`` to a buffer) and then written by plain Python to ``.NAME.tmp-HOST-PID`` beside the
target and renamed over it. A failed write (a full disk, a file-size limit) is then an ``OSError``
here, not inside the HDF5 library (which crashes when a write fails at close), and it leaves nothing
behind. The host name in the temporary name lets a later run on any node tell whose file it finds:
:func:`prepare` removes those of this host whose writer is no longer running.

Inside a stage (:func:`exclusive`), :func:`prepare` also takes an advisory lock on its output,
``.NAME.lock`` beside it, for as long as the stage runs: a second process making the same file (two
jobs, or ``make`` beside a hand-run command) stops with one line naming the holder, before it trains
into the same ``.partial``. The kernel drops the lock when its holder dies, even by SIGKILL.
"""

from __future__ import annotations

import contextlib
import fcntl
import functools
import io
import os
import socket
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TypeVar

from reachcli.errors import ReachError

HOST = socket.gethostname().replace("-", "_") or "host"
_CHUNK = 1 << 24  # bytes per write call


def tmp_path(path: Path) -> Path:
    """This process's temporary file for ``path``."""
    return path.with_name(f".{path.name}.tmp-{HOST}-{os.getpid()}")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def remove_stale(path: str | Path) -> list[Path]:
    """Delete the temporary files of ``path`` left by killed writers on this host; those of a live process,
    of another host (cluster nodes share the file system) or of an unknown form are left alone."""
    path = Path(path)
    removed = []
    if not path.parent.is_dir():
        return removed
    for tmp in path.parent.glob(f".{path.name}.tmp-*"):
        host, _, pid = tmp.name[len(path.name) + 6:].rpartition("-")
        if host == HOST and pid.isdigit() and int(pid) != os.getpid() and not _alive(int(pid)):
            with contextlib.suppress(OSError):
                tmp.unlink()
                removed.append(tmp)
    return removed


def _why(e: OSError) -> str:
    return e.strerror or type(e).__name__


def prepare(path: str | Path, folder: bool = False) -> Path:
    """Check, before any work, that ``path`` can be written (a file, or with ``folder`` a folder of files):
    not an existing folder (file) or under a file, its folder creatable and writable; and clear the stale
    temporary files of earlier killed runs. Raises a one-line ReachError naming the path."""
    path = Path(path)
    if not folder and path.is_dir():
        raise ReachError(f"{path}: is a folder; give the output a file name")
    if folder and path.exists() and not path.is_dir():
        raise ReachError(f"{path}: is a file; the output needs a folder")
    parent = path if folder else path.parent
    for anc in [parent, *parent.parents]:
        if anc.exists():
            if not anc.is_dir():
                raise ReachError(f"{path}: cannot write there: {anc} is a file, not a folder")
            break
    try:
        parent.mkdir(parents=True, exist_ok=True)
        probe = parent / f".reach-probe-{HOST}-{os.getpid()}"
        fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        os.close(fd)
        probe.unlink()
    except OSError as e:
        raise ReachError(f"{path}: cannot write there ({_why(e)})") from None
    if not folder:
        remove_stale(path)
        _claim(path)
    return path


# ---- one writer per output ------------------------------------------------------------------------
_scopes: list[list[tuple[str, Path, int]]] = []  # per open exclusive scope: (output, lock file, fd) it claimed
F = TypeVar("F", bound=Callable)


def lock_path(path: str | Path) -> Path:
    """The lock file of an output: ``.NAME.lock`` beside it."""
    path = Path(path)
    return path.with_name(f".{path.name}.lock")


def _claim(path: Path) -> None:
    """Lock ``path`` for the innermost exclusive scope (rank 0 only; nothing outside a scope). A lock held by
    another process is a ReachError naming it. Where the file system has no locks, the stage goes on without."""
    if not _scopes or os.environ.get("RANK", "0") not in ("", "0"):  # distributed.rank(), without torch
        return
    key = str(path.resolve())
    if any(key == held for scope in _scopes for held, _, _ in scope):  # this process has it already
        return
    lock = lock_path(path)
    while True:
        try:
            fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            raise ReachError(f"{path}: cannot write there ({_why(e)})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 200, 0).decode(errors="replace").strip() or "another process"
            os.close(fd)
            raise ReachError(f"{path}: {holder} is making it now; wait for that run to end, or write to another "
                             f"file (--out)") from None
        except OSError:  # no flock here (some network file systems): no guard, as before
            os.close(fd)
            return
        try:
            if os.fstat(fd).st_ino == os.stat(lock).st_ino:
                break  # else the last holder removed the file between our open and our lock: open it afresh
        except FileNotFoundError:
            pass
        os.close(fd)
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"reach (pid {os.getpid()} on {socket.gethostname()}, since "
                  f"{time.strftime('%Y-%m-%d %H:%M:%S')})\n".encode(), 0)
    _scopes[-1].append((key, lock, fd))


@contextlib.contextmanager
def exclusive_scope() -> Iterator[None]:
    """The outputs :func:`prepare` checks inside this block stay locked until it ends."""
    _scopes.append([])
    try:
        yield
    finally:
        for _, lock, fd in reversed(_scopes.pop()):
            with contextlib.suppress(OSError):
                lock.unlink()  # while still holding it: a waiter that opened it sees a new file and retries
            os.close(fd)


def exclusive(fn: F) -> F:
    """A stage whose outputs are locked against other processes while it runs (see :func:`exclusive_scope`)."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with exclusive_scope():
            return fn(*args, **kwargs)

    return wrapper  # type: ignore[return-value]


def write_bytes(path: str | Path, data: bytes | memoryview) -> Path:
    """Write ``data`` to ``path`` atomically; any failure removes the temporary file and is one ReachError."""
    path = Path(path)
    tmp = tmp_path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        view = memoryview(data)
        with open(tmp, "wb") as f:
            for i in range(0, len(view), _CHUNK):
                f.write(view[i:i + _CHUNK])
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        raise ReachError(f"{path}: cannot write it ({_why(e)}); nothing was written") from None
    finally:
        with contextlib.suppress(OSError):
            tmp.unlink()
    return path


@contextlib.contextmanager
def atomic_buffer(path: str | Path) -> Iterator[io.BytesIO]:
    """Yield an in-memory file; when the block succeeds, its bytes are written to ``path`` atomically."""
    buf = io.BytesIO()
    yield buf
    write_bytes(path, buf.getbuffer())


def append_line(path: Path, line: str) -> None:
    """Append one line to a log (the metrics of a training run); a failed write is one ReachError."""
    try:
        with path.open("a") as f:
            f.write(line + "\n")
    except OSError as e:
        raise ReachError(f"{path}: cannot write the metrics log ({_why(e)})") from None


def write_text(path: Path, text: str) -> None:
    """Write a small text file in place (a log being restarted); a failed write is one ReachError."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    except OSError as e:
        raise ReachError(f"{path}: cannot write it ({_why(e)})") from None

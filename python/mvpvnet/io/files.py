"""Atomic file writes: a temporary file in the same folder, then ``os.replace`` (a reader, a kill or a full
disk never leaves a partial file under the final name)."""
from __future__ import annotations

import os
import shutil
import tempfile

__all__ = ["atomic_write_bytes", "free_space", "process_running"]


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def atomic_write_bytes(path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that a reader (or a kill) never sees a partial file."""
    path = os.fspath(path)
    folder = os.path.dirname(path) or "."
    tmp = None
    try:
        fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(path) + ".", suffix=".tmp", dir=folder)
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the usual permissions
        os.replace(tmp, path)
    except BaseException as exc:
        if tmp is not None and os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(exc, OSError):
            raise OSError(exc.errno, f"cannot write {path}: {exc.strerror or exc} ({free_space(folder)})") from exc
        raise


def free_space(folder) -> str:
    """"N MiB free" on the file system of ``folder`` (for the message of a failed write)."""
    try:
        return f"{shutil.disk_usage(folder).free / 2 ** 20:.1f} MiB free"
    except OSError:
        return "free space unknown"


def process_running(pid: int) -> bool:
    """Whether process ``pid`` runs (the writer of a temporary file named after it: when it does not, the file
    is what a kill left)."""
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    except (OverflowError, ValueError, OSError):  # no process can have this pid
        return False
    return True

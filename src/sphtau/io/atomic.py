"""Atomic file writes: readers never see a half-written file.

The temporary file beside the target is named ``.<name>.<pid>.tmp``. A process killed while writing (SIGKILL, or
SIGTERM without a handler) cannot remove it; the next write to the same target removes every such temporary whose
process is no longer alive (those of live processes, e.g. a second writer, are left alone).
"""
from __future__ import annotations

import os
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator


def temporary_path(path: Path, pid: int | None = None) -> Path:
    """The temporary file of ``path`` written by process ``pid`` (default: this one)."""
    return path.with_name(f".{path.name}.{os.getpid() if pid is None else pid}.tmp")


def _pid_alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:      # a process of another user
        return True
    except OSError:
        return False
    return True


def remove_stale_temporaries(path) -> list[Path]:
    """Remove the temporaries ``.<name>.<pid>.tmp`` of ``path`` left by processes that are no longer alive;
    returns the removed paths."""
    path = Path(path)
    prefix, suffix = f".{path.name}.", ".tmp"
    removed = []
    try:
        entries = list(path.parent.iterdir())
    except OSError:
        return removed
    for p in entries:
        name = p.name
        if not (name.startswith(prefix) and name.endswith(suffix)):
            continue
        pid = name[len(prefix):-len(suffix)]
        if not pid.isdigit() or int(pid) == os.getpid() or _pid_alive(int(pid)):
            continue
        try:
            p.unlink()
            removed.append(p)
        except FileNotFoundError:
            pass
    return removed


@contextmanager
def atomic_write(path) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` to write to; when the block succeeds it is renamed onto ``path``
    (atomic on POSIX), when it fails (any exception, KeyboardInterrupt included) it is removed. Stale temporaries
    of ``path`` left by killed processes are removed first."""
    path = Path(path)
    remove_stale_temporaries(path)
    tmp = temporary_path(path)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        if tmp.exists():
            tmp.unlink()
        raise

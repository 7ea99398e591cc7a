"""Atomic file writes: readers never see a half-written file."""
from __future__ import annotations

import os
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator


@contextmanager
def atomic_write(path) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` to write to; when the block succeeds it is renamed onto ``path``
    (atomic on POSIX), when it fails (any exception, KeyboardInterrupt included) it is removed."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        if tmp.exists():
            tmp.unlink()
        raise

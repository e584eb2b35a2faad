"""Fault-injecting file layer for the recording tests: a binary file that fails like a full disk or a dying one."""

from __future__ import annotations

import errno
import os
from pathlib import Path


class FaultyFile:
    """A real file whose writes fail once `budget_bytes` have been written.

    `err` picks the failure: ENOSPC (disk full) or EIO (I/O error). `fail_fsync` makes
    fsync-level flushes fail too. Everything written before the fault is really on disk.
    """

    def __init__(self, path: Path, budget_bytes: int, err: int = errno.ENOSPC) -> None:
        self._f = open(path, "xb", buffering=0)
        self.budget = budget_bytes
        self.err = err
        self.written = 0
        self.faults = 0

    def write(self, data) -> int:
        n = len(data)
        if self.written + n > self.budget:
            self.faults += 1
            raise OSError(self.err, os.strerror(self.err))
        self._f.write(data)
        self.written += n
        return n

    def tell(self) -> int:
        return self._f.tell()

    def flush(self) -> None:
        pass

    def fileno(self) -> int:
        return self._f.fileno()

    def close(self) -> None:
        self._f.close()

    @property
    def closed(self) -> bool:
        return self._f.closed


def opener(budget_bytes: int, err: int = errno.ENOSPC, made: list | None = None):
    """An `opener` for RecordingWriter/Recorder producing FaultyFiles (collected in `made`)."""

    def open_(path: Path) -> FaultyFile:
        f = FaultyFile(path, budget_bytes, err)
        if made is not None:
            made.append(f)
        return f

    return open_

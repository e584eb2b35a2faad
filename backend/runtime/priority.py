"""Process CPU priority: SCHED_FIFO when permitted, else a lower niceness, else normal — one rule for the loop and the recorder."""

from __future__ import annotations

import os


def raise_priority(fifo_priority: int, nice: int) -> tuple[bool, str | None]:
    """Ask for SCHED_FIFO `fifo_priority` (root or CAP_SYS_NICE), else niceness `nice`.

    Returns (fifo granted, warning or None): the warning says what the process got instead,
    for the caller to print with its own name.
    """
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo_priority))
        return True, None
    except (PermissionError, OSError, AttributeError):
        pass
    try:
        os.setpriority(os.PRIO_PROCESS, 0, nice)
        return False, f"nice {nice} (SCHED_FIFO not permitted)"
    except (PermissionError, OSError) as exc:
        return False, f"normal (neither SCHED_FIFO nor nice {nice} permitted: {exc})"

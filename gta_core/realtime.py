"""Real-time scheduling for the threads that keep the arm's deadlines.

The control loop, the arm's feedback reader and, on the simulated cell, the simulated
firmware and its bus each wake every few milliseconds, do a little and sleep again; the
models beside them would take every core they are given. SCHED_FIFO lets such a thread run
as soon as it wakes, ahead of the models and of anything else on the machine (a browser
showing the web console, say). It needs CAP_SYS_NICE or an rtprio limit.
"""

from __future__ import annotations

import os


def request_fifo(priority: int | None) -> str | None:
    """Ask SCHED_FIFO at `priority` (1-99) for the calling thread; why it was refused, or None
    (also when `priority` is None: nothing asked)."""
    if priority is None:
        return None
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as error:
        return (f"real-time priority {priority} refused ({error.strerror}); running at normal priority "
                "(grant it with CAP_SYS_NICE or an rtprio limit in /etc/security/limits.conf)")
    return None

"""SIGTERM and SIGHUP stop a command the way Ctrl-C does.

`kill`, systemd and a closed SSH session send them; left alone they kill the process without
its clean stop. While installed they raise `StopSignal`, a `KeyboardInterrupt` that knows its
signal, in the main thread, so the one `except KeyboardInterrupt` that handles Ctrl-C stops
for all three, and the exit code says which it was (128 + the signal number).
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterable, Mapping
from typing import Any

from gta_core.exit_codes import EXIT_HANGUP, EXIT_INTERRUPTED, EXIT_TERMINATED

STOP_SIGNALS: tuple[signal.Signals, ...] = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
SIGNAL_EXIT = {signal.SIGINT: EXIT_INTERRUPTED, signal.SIGTERM: EXIT_TERMINATED, signal.SIGHUP: EXIT_HANGUP}
SIGNAL_WHAT = {signal.SIGINT: "Ctrl-C", signal.SIGTERM: "SIGTERM", signal.SIGHUP: "SIGHUP"}


class StopSignal(KeyboardInterrupt):
    """SIGTERM or SIGHUP, raised in the main thread like Ctrl-C's KeyboardInterrupt."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signal.Signals(signum)


def signal_of(interrupt: KeyboardInterrupt) -> signal.Signals:
    """The signal behind a KeyboardInterrupt: its own for a `StopSignal`, else SIGINT."""
    return getattr(interrupt, "signum", signal.SIGINT)


def raise_stop(signum: int, frame: Any) -> None:
    raise StopSignal(signum)


def set_signals(handler: Any, signals: Iterable[signal.Signals] | Mapping[signal.Signals, Any]
                ) -> dict[signal.Signals, Any]:
    """Install `handler` for `signals` (or a {signal: handler} mapping when handler is None);
    returns what was installed before. Only the main thread may; elsewhere nothing changes."""
    if threading.current_thread() is not threading.main_thread():
        return {}
    wanted = dict(signals) if handler is None else {signum: handler for signum in signals}
    return {signum: signal.signal(signum, h) for signum, h in wanted.items()}

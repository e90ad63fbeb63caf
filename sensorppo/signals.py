"""Stopping a run cleanly on SIGTERM / SIGINT (cluster time limits, preemption, Ctrl-C).

The first signal asks the run to finish its current iteration, write a checkpoint and stop: ``train`` then
raises :class:`RunStopped` and the ``sensorppo`` command exits with ``128 + signal number`` (143 for SIGTERM,
130 for SIGINT), the shell's convention for "ended by this signal". A second signal stops at once; the
last checkpoint on disk is still whole, because every checkpoint is written to a temporary file and renamed.
"""

from __future__ import annotations

import signal
import sys
import threading
from collections.abc import Callable
from types import FrameType, TracebackType

STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)


class RunStopped(Exception):
    """A run stopped on a signal; ``exit_code`` is ``128 + signum``."""

    def __init__(self, signum: int, immediate: bool = False):
        self.signum, self.immediate = int(signum), immediate
        self.signal_name = signal.Signals(signum).name
        when = "at once (second signal)" if immediate else "after checkpointing its last iteration"
        super().__init__(f"stopped by {self.signal_name} {when}; --resume continues it")

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


class StopSignals:
    """Context manager that turns the first SIGTERM/SIGINT into a request (``received``) and the second into
    :class:`RunStopped`. Outside the main thread (Ray workers, threads) signals cannot be caught: no-op."""

    def __init__(self, message: str = "finishing this iteration, then checkpointing and stopping",
                 on_first: Callable[[int], None] | None = None) -> None:
        """``message``: what the first signal does, printed after its name; ``on_first(signum)`` runs in the
        handler on the first signal (keep it to setting flags: it interrupts whatever the program was doing)."""
        self.received: int | None = None
        self.message = message
        self.on_first = on_first
        self._previous: dict[int, object] = {}

    def __enter__(self) -> StopSignals:
        if threading.current_thread() is threading.main_thread():
            for sig in STOP_SIGNALS:
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        if self.received is not None:
            raise RunStopped(signum, immediate=True)
        self.received = signum
        if self.on_first is not None:
            self.on_first(signum)
        print(f"{signal.Signals(signum).name}: {self.message} (send it again to stop at once)", file=sys.stderr,
              flush=True)

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)  # type: ignore[arg-type]
        self._previous.clear()

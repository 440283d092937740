"""The station's processing beside the capture: while the table turns and the camera takes the
next view, a worker thread runs a modelling round on the views already on disk (register the new
ones, grow the model warm). A round always takes every view there is when it starts, so views that
arrive during a round are taken together by the next: the model follows the scan view by view as
far as the processing keeps up, and the loop waits only for what is left when the batch ends.

Once a whole sweep is modelled (in a re-scan) a round models; in the first sweep, whose model is
made of all its views at once, a round registers the new views where the turntable axis is known
(a station calibration), or prepares them for the self-calibration, which needs every view (read,
cleaned, ICP between neighbours).
"""

from __future__ import annotations

import logging
import threading
from typing import Callable

__all__ = ["ModelWorker"]

log = logging.getLogger("scan2model.scan")


class ModelWorker:
    """Runs ``step`` (one modelling round) in a thread after each :meth:`poke`, one round at a
    time; :meth:`close` waits for a round in progress and stops. A round that fails is logged
    and dropped (the loop's own round after the batch runs on the same views and reports it)."""

    def __init__(self, step: Callable[[], None]):
        self._step = step
        self._cond = threading.Condition()
        self._wanted = self._closed = False
        self.rounds = 0
        self._thread = threading.Thread(target=self._run, name="model-worker", daemon=True)
        self._thread.start()

    def poke(self) -> None:
        """New views are on disk: run a round on them (now, or after the current one)."""
        with self._cond:
            self._wanted = True
            self._cond.notify_all()

    def close(self) -> None:
        """Wait for the round in progress (none is started after this) and stop the thread."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        self._thread.join()

    def _run(self) -> None:
        while True:
            with self._cond:
                while not (self._wanted or self._closed):
                    self._cond.wait()
                if self._closed:
                    return
                self._wanted = False
            try:
                self._step()
                self.rounds += 1
            except Exception:          # noqa: BLE001 - the loop's own round reports it
                log.warning("a modelling round beside the capture failed; the round after the "
                            "batch runs on the same views", exc_info=True)

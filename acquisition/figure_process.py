"""A process of its own that draws half of a report's figures while the command's own process
draws the other half (:func:`acquisition.report.write_report`'s ``helper``): the same
pictures in about half the time on two cores.

Started early (a scan starts it while the table homes, ``fit --report`` as it reads the cloud),
it imports matplotlib before any figure is asked of it. Its own module, so that starting it
imports nothing heavy here.
"""

from __future__ import annotations

import importlib
import multiprocessing
import multiprocessing.connection
import os
import threading
from concurrent.futures import ProcessPoolExecutor

__all__ = ["figure_process"]


def figure_process() -> ProcessPoolExecutor:
    """The figure process, started now (a fresh interpreter: ``spawn``, safe beside this one's
    threads), with :mod:`acquisition.report` imported in it. Shut it down when done (a
    ``with`` block or ``shutdown()``). As every spawned process, it imports the main script
    again: a script that starts it (through ``run_scan`` or ``run_fit`` with a report) does so
    under ``if __name__ == "__main__":``. Unguarded, the new process runs the script again up
    to that call and stops there with Python's message saying so, and the figures are all
    drawn here."""
    process = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"),
                                  initializer=_start)
    process.submit(int)                      # a task, so that it starts (and imports) now
    return process


def _start() -> None:
    """In the figure process: leave with the process that started it, then import the report.
    A pool's worker waits on its task queue, whose pipe it holds both ends of: with its parent
    gone without shutting it down (a scan killed by SIGKILL) it would wait for ever, holding
    the command's output pipes (what ran the command then waits on them too)."""
    threading.Thread(target=_exit_with, args=(multiprocessing.parent_process().sentinel,),
                     name="parent-watch", daemon=True).start()
    importlib.import_module(f"{__package__}.report")


def _exit_with(sentinel) -> None:
    multiprocessing.connection.wait([sentinel])          # ready when the parent has ended
    os._exit(0)

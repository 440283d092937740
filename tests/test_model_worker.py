"""The modelling worker beside the capture: one round at a time, views that arrive during a
round taken together by the next, close() waits for the round in progress, a failed round is
logged and does not stop the scan."""

import logging
import threading
import time

from acquisition.model_worker import ModelWorker


def test_rounds_follow_the_pokes_one_at_a_time_and_coalesce():
    seen, running, overlap = [], [0], []
    views = [0]
    release = threading.Event()

    def step():
        running[0] += 1
        overlap.append(running[0])
        seen.append(views[0])           # the round takes every view there is when it starts
        if len(seen) == 1:
            release.wait(2.0)           # a slow first round while three more views arrive
        running[0] -= 1

    worker = ModelWorker(step)
    views[0] = 1
    worker.poke()
    time.sleep(0.1)
    for n in (2, 3, 4):
        views[0] = n
        worker.poke()
    release.set()
    time.sleep(0.2)
    worker.close()
    assert seen == [1, 4] and worker.rounds == 2 and max(overlap) == 1


def test_close_waits_for_the_round_in_progress():
    done = threading.Event()

    def step():
        time.sleep(0.3)
        done.set()

    worker = ModelWorker(step)
    worker.poke()
    time.sleep(0.05)
    worker.close()
    assert done.is_set()


def test_a_failed_round_is_logged_and_the_next_one_runs(caplog):
    calls = []

    def step():
        calls.append(len(calls))
        if len(calls) == 1:
            raise RuntimeError("registration could not find the platter")

    worker = ModelWorker(step)
    with caplog.at_level(logging.WARNING, logger="scan2model.scan"):
        worker.poke()
        time.sleep(0.1)
        worker.poke()
        time.sleep(0.1)
        worker.close()
    assert calls == [0, 1] and worker.rounds == 1
    assert "beside the capture failed" in caplog.text and "could not find the platter" in caplog.text

"""The planner's worker is free before a job's client hears of its result: a
client that sends its next request the moment it is answered is never told
that another job is being planned."""

from __future__ import annotations

import threading

from reflexd.daemon.control.access import Peer
from reflexd.daemon.control.server import Deferred
from reflexd.daemon.loop.planner import Planner

PEER = Peer(pid=1, uid=0, gid=0)


class EagerClient(Deferred):
    """A Deferred whose client submits its next job inside the answer (the
    quickest a client can be: no gap between the reply and the next request)."""

    def __init__(self, planner: Planner) -> None:
        super().__init__(5.0, "too long")
        self.planner = planner
        self.next_error: Exception | None = None
        self.answered = threading.Event()

    def _settle(self, reply):
        try:
            self.planner.submit("task", lambda: "next", PEER, Deferred(5.0, "too long"))
        except Exception as e:  # CommandRefused: the worker was still busy
            self.next_error = e
        self.answered.set()
        return super()._settle(reply)


def test_a_refused_job_frees_the_worker_before_its_answer():
    planner = Planner(time_limit_s=5.0)
    eager = EagerClient(planner)

    def bad():
        raise ValueError("no such skill")

    planner.submit("load", bad, PEER, eager)
    assert eager.answered.wait(5.0)
    assert eager.next_error is None, eager.next_error


def test_a_planned_job_frees_the_worker_when_the_loop_takes_it():
    planner = Planner(time_limit_s=5.0)
    done = threading.Event()
    planner.submit("task", lambda: (done.set(), "plan")[1], PEER, Deferred(5.0, "too long"))
    assert done.wait(5.0)
    job = None
    for _ in range(500):  # the worker hands the result over just after work() returns
        job = planner.take()
        if job is not None:
            break
        threading.Event().wait(0.01)
    assert job is not None and job.result == "plan"
    # the loop settles the Deferred on applying it; the client's next request is accepted
    eager = EagerClient(planner)
    eager.resolve({"ok": True})
    assert eager.next_error is None, eager.next_error

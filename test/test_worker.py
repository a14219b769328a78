"""The nodes' background worker (blind_planner.nodes.worker): newest job wins, failures surface."""

import threading

import pytest

from blind_planner.nodes.worker import LatestJobWorker


def test_jobs_submitted_while_one_runs_are_coalesced_to_the_newest():
    started, release, ran = threading.Event(), threading.Event(), []

    def run(job):
        ran.append(job)
        if job == 1:
            started.set()
            release.wait(5)

    w = LatestJobWorker("test", run, merge=lambda waiting, new: waiting + new)
    w.submit(1)
    assert started.wait(5)
    for job in (10, 20, 30):          # 1 is running: these wait and are merged into one job
        assert w.submit(job)
    assert not w.idle()
    release.set()
    assert w.wait_idle(5)
    assert ran == [1, 60] and w.superseded == 2 and w.completed == 2 and w.submitted == 4
    w.close()
    assert not w.submit(7)            # closed: refused


def test_a_failing_job_is_kept_and_raised_on_the_callers_thread():
    errors = []
    w = LatestJobWorker("build", lambda job: 1 / job, on_error=errors.append)
    w.submit(0)
    w.wait_idle(5)
    assert isinstance(w.failure, ZeroDivisionError) and len(errors) == 1
    with pytest.raises(RuntimeError, match="build worker failed"):
        w.raise_failure()
    assert not w.submit(1)            # a failed worker takes no more jobs
    w.close()

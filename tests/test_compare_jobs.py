"""The lesson's job process (ui.compare.LessonJobs over sim.compare.serve_jobs): its results are the
in-process computations', a running job is cancelled, the line is bounded, a dead process is said and
replaced. One process for the module (its start-up is the cost)."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from hybridviz.analysis import Settings
from hybridviz.errors import HybridvizError
from hybridviz.feasibility import feasibility_map
from hybridviz.mechanism import Mechanism
from hybridviz.scene import load_scene
from hybridviz.sim.compare import compare
from hybridviz.ui.compare import MAX_WAITING, Job, LessonJobs

TIMEOUT = 120.0


@pytest.fixture(scope="module")
def jobs():
    out = LessonJobs()
    yield out
    if out._process is not None:
        out._process.terminate()
        out._process.join(10)


class _Result:
    def __init__(self):
        self.done = threading.Event()
        self.progress: list = []
        self.value = self.error = None

    def job(self, owner, kind, payload) -> Job:
        return Job(owner, kind, payload, lambda f, p: self.progress.append((f, p)), self._done)

    def _done(self, value, error):
        self.value, self.error = value, error
        self.done.set()

    def wait(self):
        assert self.done.wait(TIMEOUT), "the job did not finish"
        return self


def _map_payload(scene, settings=None, cell=0.02, samples=300, limit=60.0):
    mechanism = Mechanism(scene)
    return (scene, mechanism.q_start, settings or Settings.from_scene(scene), cell, samples, limit)


def test_a_map_job_is_the_in_process_map(jobs):
    scene = load_scene("jig_hand")
    r = _Result()
    jobs.submit(r.job(1, "map", _map_payload(scene)))
    r.wait()
    assert r.error == ""
    positions, values, current, complete, stopped, cell = r.value
    mechanism = Mechanism(scene)
    want = feasibility_map(mechanism, mechanism.q_start, Settings.from_scene(scene), max_samples=300, time_limit=60.0)
    assert np.array_equal(positions, np.array([s.position for s in want.samples]))
    assert np.array_equal(values, np.array([s.value for s in want.samples]))
    assert current == want.current and complete == want.complete and stopped == want.stopped and cell == 0.02
    fractions = [f for f, _ in r.progress]
    assert fractions == sorted(fractions) and all(0 <= f <= 1 for f in fractions)
    streamed = np.concatenate([p[1] for _, p in r.progress]) if r.progress else np.zeros(0)
    assert np.array_equal(streamed, values[:len(streamed)])  # the progress batches are the samples in order


def test_a_compare_job_is_the_headless_comparison(jobs):
    scene = load_scene("peg_in_hole")
    r = _Result()
    jobs.submit(r.job(2, "compare", (scene, None, 0.3)))
    r.wait()
    assert r.error == ""
    want = compare(scene, duration=0.3)
    for got, expected in zip(r.value.runs, want.runs):
        assert (got.mode, got.ran, got.sentence) == (expected.mode, expected.ran, expected.sentence)
        assert got.summary == expected.summary
        assert np.array_equal(got.trace.q, expected.trace.q)


def test_a_bad_job_is_a_one_line_error_and_the_process_goes_on(jobs):
    scene = load_scene("jig_hand")
    r = _Result()
    jobs.submit(r.job(3, "map", _map_payload(scene, Settings.from_scene(scene).with_names(scene, position=()))))
    r.wait()
    assert r.value is None and "at least one essential position variable" in r.error and "\n" not in r.error
    ok = _Result()
    jobs.submit(ok.job(3, "map", _map_payload(scene, samples=5)))
    assert ok.wait().error == ""


def test_a_running_job_is_cancelled_and_the_next_one_runs(jobs):
    scene = load_scene("jig_hand")
    long = _Result()
    jobs.submit(long.job(4, "map", _map_payload(scene, cell=0.002, samples=10**6, limit=600.0)))
    threading.Event().wait(1.0)
    assert jobs._running is not None and jobs._running.owner == 4
    jobs.cancel(4, "map")
    short = _Result()
    jobs.submit(short.job(5, "map", _map_payload(scene, samples=5)))
    assert short.wait().error == ""  # the process left the cancelled map for it
    assert not long.done.is_set()  # a cancelled job reports nothing


def test_the_line_is_bounded_and_a_new_job_replaces_the_owners_waiting_one(jobs):
    scene = load_scene("jig_hand")
    results = [_Result() for _ in range(MAX_WAITING + 1)]
    payload = _map_payload(scene, cell=0.002, samples=10**6, limit=600.0)
    jobs.submit(results[0].job(100, "map", payload))  # runs
    for i, r in enumerate(results[1:]):
        jobs.submit(r.job(101 + i, "map", payload))  # MAX_WAITING waiting
    with pytest.raises(HybridvizError, match="busy"):
        jobs.submit(_Result().job(999, "map", payload))
    replaced = _Result()
    jobs.submit(replaced.job(101, "map", _map_payload(scene, samples=5)))  # owner 101's again: replaces it
    assert sum(j.owner == 101 for j in jobs._waiting) == 1
    for owner in range(100, 101 + MAX_WAITING):
        jobs.cancel(owner)
    assert jobs.waiting() <= 1  # at most the cancelled running job, until the process stops it
    assert not replaced.done.is_set()


def test_a_dead_process_fails_its_job_with_a_sentence_and_is_replaced(jobs):
    scene = load_scene("jig_hand")
    r = _Result()
    jobs.submit(r.job(6, "map", _map_payload(scene, cell=0.002, samples=10**6, limit=600.0)))
    threading.Event().wait(1.0)
    jobs._process.kill()
    r.wait()
    assert r.value is None and "process stopped" in r.error
    ok = _Result()
    jobs.submit(ok.job(6, "map", _map_payload(scene, samples=5)))
    assert ok.wait().error == ""


def test_a_comparison_past_its_time_limit_is_a_sentence_not_a_wait(monkeypatch):
    from hybridviz.sim import compare as core

    class Conn:
        def send(self, message):
            pass

    monkeypatch.setattr(core, "COMPARE_TIME_LIMIT", 0.0)
    with pytest.raises(HybridvizError, match=r"stopped after 0 s of the server's time; a shorter task"):
        core._compare_job(Conn(), 1, load_scene("peg_in_hole"), None, 0.5, lambda: False)

"""The worker bounds the steps it takes whatever it is asked: the speed, a step request and each
frame's steps have a ceiling, and a request it cannot carry out is answered with an error, never
raised out of its loop."""

from __future__ import annotations

import collections
import math

import pytest

from hybridviz.errors import HybridvizError
from hybridviz.sim import pool


class _Clock:
    """A simulation's clock only (what ``_Run`` paces): dt and t, stepped by hand."""

    def __init__(self, dt: float):
        self.dt, self.t = dt, 0.0


@pytest.mark.parametrize("asked, speed", [(1e9, pool.MAX_SPEED), (1e300, pool.MAX_SPEED), (-3.0, pool.MIN_SPEED),
                                          (0.0, pool.MIN_SPEED), (2.5, 2.5), (3, 3.0)])
def test_the_speed_is_clamped(asked, speed):
    assert pool.bounded_speed(asked) == speed


@pytest.mark.parametrize("asked", [math.inf, -math.inf, math.nan, "4", None, True])
def test_a_speed_that_is_no_number_is_refused(asked):
    with pytest.raises(HybridvizError, match="speed must be a finite number"):
        pool.bounded_speed(asked)


def test_a_run_is_due_at_most_max_frame_steps_whatever_its_dt_and_speed():
    for dt, speed in ((1e-12, 4.0), (1e-3, 1e9), (1e-6, 16.0)):
        run = pool._Run(_Clock(dt))
        run.start(speed, now=100.0)
        due = run.due(now=110.0)  # ten seconds of wall clock at once
        assert 0 < due <= pool.MAX_FRAME_STEPS
        assert run.dropped > 0 and run.behind_until > 110.0  # the rest is dropped, and said
    run = pool._Run(_Clock(1e-3))  # an ordinary run is due what the wall clock asks
    run.start(1.0, now=100.0)
    assert run.due(now=100.1) in (99, 100)


class _Pipe:
    def __init__(self):
        self.sent = []

    def send(self, value):
        self.sent.append(value)


def test_bad_requests_are_answered_with_errors_and_the_worker_goes_on():
    runs = {1: pool._Run(_Clock(1e-3))}
    messages = collections.deque([("speed", 1, 10, (math.inf,)), ("play", 1, 11, ("fast",)),
                                  ("step", 1, 12, ("x",)), ("step", 1, 13, (None,)), ("nonsense", 1, 14, ()),
                                  ("speed", 99, 15, (1.0,)), ("speed", 1, 16, (1e9,))])
    conn = _Pipe()
    assert pool._serve(conn, messages, runs) is True
    replies = {req: (ok, value) for kind, _, req, ok, value in conn.sent[0]}
    for req in (10, 11, 12, 13):
        assert replies[req][0] is False and isinstance(replies[req][1], HybridvizError)
    assert replies[14] == (True, None) and replies[15] == (True, None)  # unknown op, closed simulation
    assert runs[1].speed == pool.MAX_SPEED

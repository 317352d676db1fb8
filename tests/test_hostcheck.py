"""hostcheck: the window statistics on synthetic counts (slow windows per core, windows slow on every
core at once against independent slowdowns, stretches), and a short live run of the command."""
from __future__ import annotations

import json

import numpy as np
import pytest

from hybridviz import cli

from hybridviz.tools import hostcheck
from hybridviz.errors import HybridvizError


def test_report_finds_the_windows_slow_on_every_core_at_once():
    n, window = 1000, 0.02
    a, b = [100] * n, [200] * n  # medians 100 and 200: each core against its own
    for i in range(10, 15):  # 100 ms with both at 30%: the host
        a[i], b[i] = 30, 60
    a[500] = 40  # one core alone: not together
    b[700] = 10
    b[701], a[701] = 90, 45  # 45% on one, 45% on the other: together, one window
    r = hostcheck.report({0: a, 1: b}, window)
    assert r["cores"]["0"] == {"windows": n, "slow": 7, "below_a_third": 5,
                              "p1_of_median": 1.0}  # the 10th lowest of 1000: a usual window
    assert r["cores"]["1"]["slow"] == 7 and r["cores"]["1"]["below_a_third"] == 6
    t = r["together"]
    assert t["slow_windows"] == 6
    assert t["expected_if_independent"] == pytest.approx(7 / n * 7 / n * n)
    assert [(s["at_s"], s["ms"]) for s in t["stretches"]] == [(pytest.approx(0.2), pytest.approx(100.0)),
                                                              (pytest.approx(14.02), pytest.approx(20.0))]
    assert t["longest_ms"] == pytest.approx(100.0)
    assert t["stretches"][0]["slowest"] == {"0": pytest.approx(0.3), "1": pytest.approx(0.3)}
    text = hostcheck._text(r)
    assert "every core slow at once: 6 windows" in text and "longest stretch 100 ms" in text


def test_report_aligns_unequal_runs_and_refuses_nothing_measured():
    r = hostcheck.report({0: [10] * 50, 1: [10] * 48}, 0.02)
    assert r["cores"]["0"]["windows"] == 48 and r["together"]["slow_windows"] == 0
    assert r["together"]["longest_ms"] == 0.0 and r["together"]["stretches"] == []
    assert hostcheck.report({3: [5, 5, 1]}, 0.02)["together"] is None  # one core: nothing to compare
    with pytest.raises(HybridvizError, match="longer --duration"):
        hostcheck.report({0: [], 1: [4]}, 0.02)


def test_hostcheck_command_measures_every_usable_core(capsys):
    from hybridviz.sim.pool import usable_cores

    assert cli.main(["hostcheck", "--duration", "1", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert set(r["cores"]) == {str(c) for c in usable_cores()}
    for c in r["cores"].values():
        assert 45 <= c["windows"] <= 51 and 0 <= c["below_a_third"] <= c["slow"] <= c["windows"]
        assert 0 < c["p1_of_median"] <= 1.0
    assert r["seconds"] == pytest.approx(np.mean([c["windows"] for c in r["cores"].values()]) * 0.02)
    assert cli.main(["hostcheck", "--duration", "-1"]) == 2
    assert "--duration must be a positive number" in capsys.readouterr().err

"""The fast analysis equals the naive reference to rounding; bench, soak and load run in a short mode."""

import itertools
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from hybridviz.tools import bench

from hybridviz import cli

from hybridviz.sim import pool as simpool
from hybridviz.analysis import Settings, analyze
from hybridviz.mechanism import Mechanism
from hybridviz.scene import POSITION_AXES, discover, load_scene, parse_scene
from hybridviz.tools import load

SCENES = list(discover())


def _subsets(names):
    return [c for r in range(len(names) + 1) for c in itertools.combinations(names, r)]


def _stretched_jig_hand():
    """The arm stretched flat along the surface: J_t loses rank (the SVD fallbacks must agree too)."""
    text = Path(load_scene("jig_hand").source).read_text()
    text = text.replace("base = [0.0, 0.0]", "base = [0.0, 0.3]")
    for q in ("1.095", "-1.922", "0.827"):
        text = text.replace(f"q = {q} ", "q = 0.0 ")
    return Mechanism(parse_scene(text, "stretched"))


def _assert_equal_to_naive(mech, q, dr, settings, label):
    a = analyze(mech, q, dr, settings)
    b = bench.naive_analysis(mech, q, dr, settings)
    for name in bench.MATRIX_FIELDS + bench.VECTOR_FIELDS:
        np.testing.assert_allclose(getattr(a, name), b[name], rtol=1e-9, atol=1e-9,
                                   err_msg=f"{label}: {name} differs from the literal formula")
    assert a.checks.ranks == b["ranks"], label
    assert a.checks.position_feasible == b["position_feasible"], label
    assert a.checks.force_feasible == b["force_feasible"], label
    for kind in ("residuals_position", "residuals_force"):
        for key, value in b[kind].items():
            assert abs(getattr(a.checks, kind)[key] - value) < 1e-9, (label, kind, key)
    for key, value in b["idempotence"].items():
        assert abs(a.checks.idempotence[key] - value) < 1e-9, (label, key)
    assert abs(a.checks.work - b["work"]) < 1e-9, label


@pytest.mark.parametrize("scene_id", SCENES)
@pytest.mark.parametrize("inverse", ["moore_penrose", "one_two"])
def test_fast_analysis_equals_the_naive_reference(scene_id, inverse):
    """Every essential-variable choice, random closed configurations, several dr per configuration."""
    mech = Mechanism(load_scene(scene_id))
    base = Settings.from_scene(mech.scene)
    rng = np.random.default_rng(11)
    for q in bench.random_configurations(mech, 4, seed=7):
        for position in _subsets(POSITION_AXES):
            for force in _subsets(mech.scene.force_axis_names()):
                settings = replace(base.with_names(mech.scene, position=position, force=force),
                                   inverse=inverse)
                for _ in range(2):  # the second dr reuses what the first computed for (q, settings)
                    dr = 0.02 * rng.standard_normal(3)
                    _assert_equal_to_naive(mech, q, dr, settings, (scene_id, inverse, position, force))


@pytest.mark.parametrize("inverse", ["moore_penrose", "one_two"])
def test_fast_analysis_equals_the_naive_reference_at_a_singular_configuration(inverse):
    mech = _stretched_jig_hand()
    base = Settings.from_scene(mech.scene)
    for position in _subsets(POSITION_AXES):
        settings = replace(base.with_names(mech.scene, position=position), inverse=inverse)
        _assert_equal_to_naive(mech, mech.q_start, [0.01, 0.01, 0.0], settings, position)


def test_remembered_results_do_not_depend_on_the_callers_arrays():
    mech = Mechanism(load_scene("jig_hand"))
    settings = Settings.from_scene(mech.scene)
    q = mech.q_start.copy()
    first = analyze(mech, q, [0.01, 0.0, 0.0], settings)
    q[0] += 0.1  # the caller changes its array: the next analysis of the start must not see it
    again = analyze(mech, mech.q_start, [0.01, 0.0, 0.0], settings)
    np.testing.assert_array_equal(first.q, mech.q_start)
    np.testing.assert_array_equal(first.F_p, again.F_p)
    with pytest.raises(ValueError):
        first.F_p[0, 0] = 1.0


def test_bench_json_in_short_mode(capsys):
    assert cli.main(["bench", "--json", "--repetitions", "200"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert [r["scene"] for r in report["scenes"]] == SCENES
    assert report["machine"]["lockstep_loops"] == "compiled"  # the class figure is the compiled loop's
    for r in report["scenes"]:
        for key in ("refresh_drag", "refresh_fresh_configuration"):
            fig = r[key]
            assert fig["fast"]["n"] == 200 and fig["naive"]["n"] == 200
            assert 0 < fig["fast"]["median_us"] <= fig["fast"]["p95_us"]
            assert fig["ratio_median"] == pytest.approx(fig["naive"]["median_us"] / fig["fast"]["median_us"])
        assert r["control_step"]["fast"]["median_us"] > 0 and r["control_path"] == "lock-step, compiled"
        # a step of the app's 33-step calls, and its plant and the rest, timed in those same calls
        frame = r["frame_step"]["fast"]
        assert r["controller_step"]["fast"]["n"] == r["plant_step"]["fast"]["n"] == frame["n"] >= 20
        assert r["controller_step"]["fast"]["median_us"] > 0 and r["plant_step"]["fast"]["median_us"] > 0
        assert frame["median_us"] <= r["controller_step"]["fast"]["p95_us"] + r["plant_step"]["fast"]["p95_us"]
        assert r["control_loop"]["naive"]["median_us"] > 0
        assert r["real_time_factor"]["median"] == pytest.approx(r["real_time_factor"]["dt_s"] / (frame["median_us"] * 1e-6))
        cls = r["class_step"]  # a worker's frame: a class of 30 tabs stepped together by batch.step_many
        assert cls["tabs"] == 30 and cls["steps_per_call"] == 33 and cls["calls"] >= 5
        assert 0 < cls["per_simulation_us"]["median"] <= cls["per_simulation_us"]["p95"]
        assert cls["real_time_simulations_per_core"] == pytest.approx(
            r["real_time_factor"]["dt_s"] / (cls["per_simulation_us"]["median"] * 1e-6))
        assert r["peak_memory"]["analysis_fast_kib"] > 0


def test_bench_table_names_every_figure(capsys):
    assert cli.main(["bench", "--repetitions", "50", "--scene", "peg_in_hole"]) == 0
    out = capsys.readouterr().out
    for words in ("scene peg_in_hole", "analysis refresh, drag", "analysis refresh, new q", "control step",
                  "in 33-step calls, a step", "of which the plant (step_values)", "of which the rest",
                  "class: 30 tabs in lock-step", "lock-step, compiled",
                  "real-time factor",
                  "peak memory", "ratio"):
        assert words in out


def test_bench_rejects_an_unknown_scene(capsys):
    assert cli.main(["bench", "--scene", "nowhere", "--repetitions", "50"]) == 2
    assert "unknown scene 'nowhere'" in capsys.readouterr().err


def test_soak_in_short_mode(capsys):
    assert cli.main(["soak", "--json", "--refreshes", "2000", "--minutes", "0.05", "--clients", "20"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["refreshes"] == 2000
    assert report["simulated_minutes"] == pytest.approx(0.05, abs=1e-6)
    assert report["growth_ok"] and report["growth_mib"] < 10.0
    tabs = report["clients"]  # 20 tabs came and went: nothing of theirs is left
    assert tabs["clients"] == 20 and tabs["ok"]
    assert tabs["after"]["sessions"] == 0 and tabs["after"]["worker_simulations"] == 0
    assert tabs["after"]["server_rss_mib"] - tabs["before"]["server_rss_mib"] < 10.0


def test_load_in_short_mode(capsys):
    """3 students for 5 s on 127.0.0.1: every run saw them, dragged, and the simulations ran."""
    cores, interval = simpool.usable_cores(), sys.getswitchinterval()
    assert cli.main(["load", "--json", "--clients", "3", "--duration", "5"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["host"] == "127.0.0.1" and report["clients"] == 3
    assert report["lockstep_loops"] == "compiled"
    assert report["error_count"] == 0
    for name, run in report["runs"].items():
        assert run["sessions_seen_by_server"] == 3, name
        # The drags are answered, however busy the machine (stop-and-wait: a slow host sends fewer,
        # not more): an update with no redraw within 2 s is unanswered, and one in twenty at most may
        # be (a stall of the host); drags that go unanswered fail here.
        drags, sent, unanswered = run["drag_latency"]["n"], run["drags_sent"], run["unanswered"]
        assert drags >= 3 and sent >= 3, name
        assert unanswered <= max(1, 0.05 * sent), f"{name}: {unanswered} of {sent} drags unanswered"
        assert drags >= sent - unanswered - 1, name  # the others' redraws came back (the last may be in flight)
        assert 0 < run["drag_latency"]["median_ms"] <= run["drag_latency"]["p95_ms"], name
        assert run["server_refresh"]["n"] >= 0.5 * drags, name  # the server drew them (merged ones once)
        lag = run["students_loop_lag"]  # the probe of the students' own delay ran through the run
        # Each probe takes at most LAG_PROBE plus the largest lag: running throughout, it took at least
        # half the samples that allows (a busy host lags the students' loop, and it samples less).
        longest = load.LAG_PROBE + lag["max_ms"] / 1e3
        assert lag["n"] > 0.5 * run["seconds"] / longest and lag["median_ms"] >= 0.0, name
        stalls = run["students_loop_stalls_at"]  # its lags of LOOP_STALL or more, dated
        assert all(0.0 <= t <= run["seconds"] + 1.0 for t, _ in stalls), name
        assert sum(n for _, n in stalls) <= lag["n"], name
        assert (stalls == []) == (lag["max_ms"] < 1e3 * load.LOOP_STALL), name
        steal = run["steal"]  # the host's steal time on each CPU, from /proc/stat
        assert set(steal["cpus"]) == {str(c) for c in range(os.cpu_count())}, name
        assert all(v >= 0.0 for v in steal["cpus"].values()), name
        assert 0.0 <= steal["worst_second"]["steal_s"] <= max(steal["cpus"].values()) + 1e-9, name
        assert len(steal["before_losses"]) == len(run["simulations_lost_real_time_at"]), name
    sims = report["runs"]["drag_and_app_simulations"]  # the students pressed Play in the app
    assert sims["students_pressed_play"] == 3 and sims["simulations_in"] == "worker processes"
    assert sims["simulations"] >= 3 and sims["simulation_min_real_time_fraction"] > 0
    frames = sims["worker_frames"]  # every frame of the worker (its own log), and when runs lost real time
    wall = frames["wall"]
    # ~30 a second for most of the run, fewer when the worker waits for its core: a frame starts at
    # most its wall time, its serving and its late start after the one before.
    period = 1.0 / 30 + (wall["max_ms"] + frames["serving"]["max_ms"] + frames["late"]["max_ms"]) / 1e3
    assert frames["n"] == wall["n"] > 0.5 * sims["seconds"] / period
    assert 0 < wall["median_ms"] <= wall["p95_ms"] <= wall["max_ms"]
    per_step = frames["cpu_per_step_us"]
    assert 0 < per_step["median"] <= per_step["p99"] <= per_step["max"]
    slowest = frames["slowest"]
    assert slowest[0]["wall_ms"] == pytest.approx(wall["max_ms"])
    assert [f["wall_ms"] for f in slowest] == sorted((f["wall_ms"] for f in slowest), reverse=True)
    for f in slowest:
        assert f["cpu_per_step_us"] == pytest.approx(1e3 * f["cpu_ms"] / f["steps"])
        assert f["slowdown"] == pytest.approx(f["cpu_per_step_us"] / per_step["median"])
        assert 0.0 <= f["at_s"] <= sims["seconds"]
    assert frames["gc_pauses"]["n"] >= 0
    assert len(frames["before_losses"]) == len(sims["simulations_lost_real_time_at"])
    assert report["runs"]["drag_only"]["worker_frames"]["n"] == 0, "no simulations, no frames"
    lost = sims["simulations_lost_real_time_at"]
    assert sum(n for _, n in lost) == sims["simulations"] - sims["simulations_kept_real_time"]
    assert all(0.0 <= t <= sims["seconds"] for t, _ in lost) and [t for t, _ in lost] == sorted(t for t, _ in lost)
    capacity = report["capacity"]  # the probe's figure is one of its tries that kept real time
    tries = capacity["tries"]
    good = capacity["largest_real_time"]
    assert good == 0 or tries[str(good)]["all_kept_real_time"]
    assert all(not t["all_kept_real_time"] for k, t in tries.items() if int(k) > good)
    assert all(t["worker_busy_fraction"] > 0 and 1 <= t["runs"] <= 1 + load.PROBE_RETRIES for t in tries.values())
    assert os.sched_getaffinity(0) == cores, "the app gives this process its cores back when it stops"
    assert sys.getswitchinterval() == interval, "... and its GIL switch interval"
    if len(cores) >= 2:  # the server and its worker had a core each
        assert report["server_cores"] == [min(cores)] and report["worker_cores"] == [[sorted(cores)[1]]]
    else:
        assert report["server_cores"] is None and report["worker_cores"] == [None]
    assert set(report["targets"]) >= {"p95_drag_latency_below_50_ms", "every_simulation_kept_real_time"}


def test_the_load_report_says_when_runs_lost_real_time_and_how_long_the_worker_frames_took():
    """A run's loss of real time is dated at the first sample past LAG_LIMIT (and stays so), and losses
    within a second of each other count as one stall; the workers' frames in the run are each counted
    once, the slowest first, with the slowest in the second before each loss."""
    from types import SimpleNamespace as NS

    def session(max_lag, frame, seconds):
        info = {"run": 1, "wall": 5.0, "simulated": 5.0 - max_lag, "max_lag": max_lag, "cpu_per_step_us": 20.0,
                "frame": frame, "frame_seconds": seconds}
        return NS(simulation=NS(playing=True, sim=NS(info=info, play=None)))

    watch = load._AppSimulationWatch(time.perf_counter() - 10.0)
    a, b = session(0.05, 7, 0.020), session(0.05, 7, 0.020)  # two tabs, the same worker frame
    watch.sample([a, b])
    a.simulation.sim.info.update(max_lag=load.LAG_LIMIT + 0.01, frame=8, frame_seconds=0.090)
    watch.sample([a, b])
    a.simulation.sim.info.update(max_lag=0.3, frame=9, frame_seconds=0.030)
    time.sleep(0.05)
    watch.sample([a, b])
    results = watch.results()
    assert [r["kept_real_time"] for r in results] == [False, True]
    lost = results[0]["lost_real_time_at_s"]
    assert 10.0 <= lost < 10.05 and results[1]["lost_real_time_at_s"] is None, "dated at the first crossing"
    assert load._losses([53.3, 10.0, 53.5, 53.31, 54.4]) == [[10.0, 1], [53.3, 3], [54.4, 1]]
    assert load._losses([]) == []

    # A simulation in a server thread (no worker): the watch's own clock against the simulated time.
    threaded = NS(simulation=NS(playing=True, sim=NS(t=0.0)))
    watch = load._AppSimulationWatch(time.perf_counter())
    watch.sample([threaded])  # the run starts
    time.sleep(load.WARMUP + 0.15)
    watch.sample([threaded])  # its clock stood still: more than LAG_LIMIT behind after the warm-up
    (run,) = watch.results()
    assert not run["kept_real_time"] and run["lost_real_time_at_s"] >= load.WARMUP

    # The workers' logs: (start, wall, cpu, steps, late, serving), the run from t0 for 10 s.
    t0 = 500.0
    logs = [{"frames": np.array([[t0 - 1.0, 0.5, 0.5, 990, 0.0, 0.0],  # before the run: not counted
                                 [t0 + 0.5, 0.015, 0.015, 990, 0.001, 0.002],
                                 [t0 + 1.0, 0.100, 0.090, 1000, 0.040, 0.035],
                                 [t0 + 2.0, 0.020, 0.020, 1000, 0.0, 0.0],
                                 [t0 + 10.5, 0.9, 0.9, 990, 0.0, 0.0]]),  # after it: not counted
             "gc_pauses": [(t0 + 3.0, 0.012, 2), (t0 - 5.0, 0.5, 2)]},
            {"frames": np.array([[t0 + 1.2, 0.030, 0.030, 500, 0.0, 0.0]]), "gc_pauses": []},
            None]  # a worker that died
    frames = load._frames_report(logs, t0, 10.0, losses=[1.5, 0.2])
    assert frames["n"] == 4 and frames["wall"]["max_ms"] == pytest.approx(100.0)
    per_step = sorted([0.015 / 990, 0.090 / 1000, 0.020 / 1000, 0.030 / 500])
    median = (per_step[1] + per_step[2]) / 2
    assert frames["cpu_per_step_us"]["median"] == pytest.approx(median * 1e6)
    slowest = [(f["worker"], round(f["at_s"], 9)) for f in frames["slowest"]]
    assert slowest == [(0, 1.0), (1, 1.2), (0, 2.0), (0, 0.5)], "by wall time, each frame once"
    worst = frames["slowest"][0]
    assert worst["slowdown"] == pytest.approx(0.090 / 1000 / median) and worst["late_ms"] == pytest.approx(40.0)
    assert worst["serving_ms"] == pytest.approx(35.0) and frames["serving"]["max_ms"] == pytest.approx(35.0)
    assert frames["gc_pauses"] == {"n": 1, "max_ms": pytest.approx(12.0)}
    first, second = frames["before_losses"]
    assert first["at_s"] == 1.5 and (first["frame"]["worker"], round(first["frame"]["at_s"], 9)) == (0, 1.0)
    assert second == {"at_s": 0.2, "frame": None}, "no frame in the second before"
    assert load._frames_report([], t0, 10.0, [])["n"] == 0


def test_the_capacity_line_says_when_the_probe_reached_its_limit():
    probe = {"largest_real_time": 240, "limit": 240, "seconds_per_try": 3.0}
    assert "240 or more (the probe's limit) simultaneous" in load._capacity_line(probe, 1)
    assert "at most 183 simultaneous" in load._capacity_line({**probe, "largest_real_time": 183}, 1)


def test_load_refuses_unbounded_runs(capsys):
    assert cli.main(["load", "--clients", "0"]) == 2
    assert cli.main(["load", "--duration", "100000"]) == 2
    assert "--duration must be between" in capsys.readouterr().err


def test_bench_skips_a_broken_scene_file_and_times_the_rest(capsys, monkeypatch, tmp_path):
    """One broken file among the scenes: its one-line message, and every other scene still timed; the
    other structures and the simulate command have their figures."""
    broken = tmp_path / "broken.toml"
    broken.write_text('title = "broken"\n[[robots]]\nname = 1\n', encoding="utf-8")
    real_load, real_discover = bench.load_scene, bench.discover
    monkeypatch.setattr(bench, "discover", lambda: {**real_discover(), "broken": broken})
    monkeypatch.setattr(bench, "load_scene", lambda name: real_load(broken if name == "broken" else name))
    assert cli.main(["bench", "--json", "--repetitions", "20", "--scene", "peg_in_hole", "--scene", "broken"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert [r["scene"] for r in report["scenes"]] == ["peg_in_hole"]
    assert len(report["skipped"]) == 1 and report["skipped"][0]["scene"] == "broken"
    assert "broken.toml" in report["skipped"][0]["error"] and "\n" not in report["skipped"][0]["error"]
    assert [s["scene"] for s in report["structures"]] == ["arm4_jig", "arm4_hole", "two_robots_3_2"]
    for s in report["structures"]:
        assert 0 < s["control_step"]["median_us"] <= s["control_step"]["p95_us"]
        assert 0 < s["frame_step"]["median_us"] <= s["frame_step"]["p95_us"]
        assert 0 < s["class_step"]["per_simulation_us"]["median"] <= s["class_step"]["per_simulation_us"]["p95"]
    # no silent gaps: each row says which path steps it (the 4-link arm in a hole has two allowable motions
    # and one essential, y: an arbitrary self-motion, held loosely, that the lock-step covers too)
    paths = {s["scene"]: (s["path"], s["lockstep"]) for s in report["structures"]}
    for scene in ("arm4_jig", "arm4_hole", "two_robots_3_2"):
        assert paths[scene] == ("lock-step, compiled", "lock-step"), paths
    assert report["scenes"][0]["control_path"] == "lock-step, compiled"
    assert report["scenes"][0]["lockstep"] == "lock-step"
    cmd = report["simulate_command"]
    assert cmd["simulated_s"] == 20.0 and cmd["real_time_factor"] == pytest.approx(20.0 / cmd["wall_s"])
    assert 0 < cmd["cpu_s"] and cmd["real_time_factor_cpu"] == pytest.approx(20.0 / cmd["cpu_s"])
    assert cmd["npz_kib"] > cmd["json_kib"] > 0
    assert "skipped" in bench.format_report(report) and "x real time" in bench.format_report(report)

"""The soak command: many analysis refreshes, simulated minutes and tabs that come and go; memory before
and after.

``python app.py soak`` runs, in one process, many analysis refreshes and simulated minutes and reports
the resident memory before and after (:func:`soak`); then it starts the app (``App`` on a free port of
127.0.0.1, its worker process included) and lets ``--clients`` tabs connect and close at random
moments during their session's build, from a second process, as raw websocket clients
(:mod:`hybridviz.tools.rawtab`), and reports the server's sessions, the workers' simulations, the
threads and the memory of the server and of the worker before and after (:func:`connect_drop`).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import gc
import json
import multiprocessing as mp
import random
import sys
import threading
import time

import numpy as np

from hybridviz.analysis import Settings, analyze
from hybridviz.errors import HybridvizError
from hybridviz.mechanism import Mechanism
from hybridviz.scene import discover, load_scene
from hybridviz.tools.bench import _peak_rss_mib, _rss_mib, random_configurations

GROWTH_LIMIT = 10.0  # [MiB] the memory a soak may gain
WARMUP_CLIENTS = 100  # tabs that come and go before the baseline (caches, build threads, the allocator's
# high-water mark for BATCH builds at once: ~10 MB over the first 100, then flat)
BATCH = 10  # tabs connecting at once
BUILD_SECONDS = 0.4  # a tab closes at a random moment within this long of connecting (a build takes ~0.1-0.3 s)
SETTLE_SECONDS = 60.0  # at most this long for the closed tabs' sessions and simulations to go


def run_soak(args: argparse.Namespace) -> int:
    """Run ``python app.py soak``: refreshes and simulated minutes, then tabs that come and go."""
    if args.refreshes < 1 or args.minutes < 0 or args.clients < 0:
        raise HybridvizError("--refreshes must be at least 1, --minutes and --clients not negative")
    report = soak(args.refreshes, args.minutes)
    with contextlib.redirect_stdout(sys.stderr):  # viser's banners are not the report
        report["clients"] = connect_drop(args.clients) if args.clients else None
    c = report["clients"]
    ok = report["growth_ok"] and (c is None or c["ok"])
    if args.json:
        sys.stdout.write(json.dumps(report, indent=1) + "\n")
        return 0 if ok else 1
    sys.stdout.write(
        f"soak: {report['refreshes']} analysis refreshes over {len(report['scenes'])} scenes "
        f"({report['refresh_seconds']:.1f} s), {report['simulated_minutes']:g} simulated minutes "
        f"({report['simulation_seconds']:.1f} s wall)\n"
        f"memory (RSS): {report['rss_start_mib']:.1f} MiB at start, {report['rss_before_mib']:.1f} MiB "
        f"before, {report['rss_after_mib']:.1f} MiB after: growth {report['growth_mib']:+.2f} MiB (peak "
        f"{report['rss_peak_mib']:.1f} MiB; target < {GROWTH_LIMIT:g} MiB: "
        f"{'met' if report['growth_ok'] else 'NOT met'})\n"
        + (f"simulation: {report['simulation_note']}\n" if report.get("simulation_note") else ""))
    if c is not None:
        b, a = c["before"], c["after"]
        sys.stdout.write(
            f"tabs: {c['clients']} connected and closed during their build ({c['seconds']:.1f} s, after "
            f"{c['warmup']} to warm up)\n"
            f"  sessions {b['sessions']} -> {a['sessions']}, worker simulations {b['worker_simulations']} -> "
            f"{a['worker_simulations']}, server threads {b['threads']} -> {a['threads']}\n"
            f"  server RSS {b['server_rss_mib']:.1f} -> {a['server_rss_mib']:.1f} MiB, worker RSS "
            f"{b['worker_rss_mib']:.1f} -> {a['worker_rss_mib']:.1f} MiB (target: back to 0 sessions and "
            f"simulations, < {GROWTH_LIMIT:g} MiB each: {'met' if c['ok'] else 'NOT met'})\n")
    return 0 if ok else 1


def soak(refreshes: int, minutes: float, seed: int = 0) -> dict:
    """Return the soak figures: `refreshes` analyses and `minutes` simulated minutes, memory around them.

    Refreshes cycle over every scene, over new configurations, every essential position choice and
    random dr, as a class of students would. Simulations run their task to the end (move plus
    settling), then start again, round robin over the scenes. Memory is the resident set size (after
    a garbage collection and ``malloc_trim``) at the start, before the work and after it. "Before" is
    taken in steady state: everything built, and every code path run once as below (one refresh
    pattern, one whole task per simulation), because the allocators keep the memory of the freed
    step records of a run for the next one; both before and after, the simulations have just been
    reset. Growth is after minus before; the peak is reported too.
    """
    start = _rss_mib()
    scenes = list(discover())
    mechanisms = [Mechanism(load_scene(sid)) for sid in scenes]
    plans = []
    for m in mechanisms:
        base = Settings.from_scene(m.scene)
        settings = [base.with_names(m.scene, position=p) for p in (("x",), ("x", "y"), ("y",), ())]
        plans.append((m, random_configurations(m, 40, seed=seed), settings))
    rng = np.random.default_rng(seed)
    drs = 0.02 * rng.standard_normal((256, 3))
    for m, qs, settings in plans:
        for q in qs[:10]:
            for s in settings:
                analyze(m, q, drs[0], s)
    note, sims = None, []
    if minutes > 0:
        try:
            from hybridviz.sim.plant import Simulation
        except ImportError as exc:
            note = f"hybridviz.sim.plant is not available ({exc}); no simulated minutes"
        else:
            sims = [Simulation(load_scene(sid), "west_asada") for sid in scenes]
            for sim in sims:  # warm-up: one whole task each, as below, not counted in the minutes
                task = sim.scene.task
                sim.step(max(1, int(round((task.duration + task.settle) / sim.dt))))
            for sim in sims:
                sim.reset()
    gc.collect()
    before = _rss_mib()
    t0 = time.perf_counter()
    for i in range(refreshes):
        m, qs, settings = plans[i % len(plans)]
        j = i // len(plans)
        # A student drags for a while (same q and settings), then moves the arm or changes a setting.
        analyze(m, qs[(j // 25) % len(qs)], drs[i % 256], settings[(j // 100) % len(settings)])
    refresh_seconds = time.perf_counter() - t0
    t1 = time.perf_counter()
    simulated, target, steps, i = 0.0, minutes * 60.0, 0, 0
    while sims and simulated < target - 1e-9:
        sim = sims[i % len(sims)]
        i += 1
        task = sim.scene.task
        n = max(1, int(round(min(task.duration + task.settle, target - simulated) / sim.dt)))
        sim.reset()
        sim.step(n)
        steps += n
        simulated += n * sim.dt
    sim_seconds = time.perf_counter() - t1
    for sim in sims:
        sim.reset()
    gc.collect()
    after = _rss_mib()
    return {"refreshes": refreshes, "scenes": scenes, "refresh_seconds": refresh_seconds,
            "simulated_minutes": simulated / 60.0, "simulation_steps": steps,
            "simulation_seconds": sim_seconds, "simulation_note": note,
            "rss_start_mib": start, "rss_before_mib": before, "rss_after_mib": after,
            "rss_peak_mib": _peak_rss_mib(), "growth_mib": after - before,
            "growth_ok": bool(after - before < GROWTH_LIMIT)}


def connect_drop(clients: int, seed: int = 0) -> dict:
    """Start the app; `clients` tabs connect and close at random moments during their session's
    build (from a second process, BATCH at once, after WARMUP_CLIENTS that warm up); return the
    sessions, worker simulations, threads and memory (server, worker) before and after."""
    from hybridviz.ui.server import App

    app = App(host="127.0.0.1", port=0, scene="jig_hand")
    try:
        _clients_process(app.port, WARMUP_CLIENTS, seed)
        _settle(app)
        before = _census(app)
        t0 = time.perf_counter()
        _clients_process(app.port, clients, seed + 1)
        seconds = time.perf_counter() - t0
        _settle(app)
        after = _census(app)
    finally:
        app.stop()
    ok = (after["sessions"] == 0 and after["worker_simulations"] == 0 and after["threads"] <= before["threads"]
          and after["server_rss_mib"] - before["server_rss_mib"] < GROWTH_LIMIT
          and after["worker_rss_mib"] - before["worker_rss_mib"] < GROWTH_LIMIT)
    return {"clients": clients, "warmup": WARMUP_CLIENTS, "seconds": seconds, "before": before, "after": after,
            "ok": bool(ok)}


def _census(app) -> dict:
    worker = app.sim_pool.pids()[0] if app.sim_pool is not None else None
    return {"sessions": app.session_count(),
            "worker_simulations": app.sim_pool.worker_simulation_count() if app.sim_pool is not None else 0,
            "threads": threading.active_count(), "server_rss_mib": _rss_mib(),
            "worker_rss_mib": _process_rss_mib(worker) if worker is not None else 0.0}


def _process_rss_mib(pid: int) -> float:
    import resource

    with open(f"/proc/{pid}/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize() / 2**20


def _settle(app) -> None:
    """Wait until the closed tabs' sessions and simulations are gone (at most SETTLE_SECONDS)."""
    end = time.monotonic() + SETTLE_SECONDS
    while time.monotonic() < end and (app.session_count() or (
            app.sim_pool is not None and app.sim_pool.worker_simulation_count())):
        time.sleep(0.1)
    gc.collect()


def _clients_process(port: int, clients: int, seed: int) -> None:
    """Run the tabs in a second process (their websockets' memory is not the server's)."""
    process = mp.get_context("spawn").Process(target=_clients_main, args=(port, clients, seed), daemon=True)
    process.start()
    process.join(timeout=60.0 + clients)
    if process.is_alive():
        process.terminate()
        process.join(5.0)
        raise HybridvizError(f"soak: the {clients} tabs did not finish within {60 + clients} s")


def _clients_main(port: int, clients: int, seed: int) -> None:
    from hybridviz.tools.rawtab import RawTab

    rng = random.Random(seed)

    async def one() -> None:
        try:
            tab = await RawTab.open(port)
        except OSError:
            return
        await asyncio.sleep(rng.uniform(0.0, BUILD_SECONDS))
        await tab.close()

    async def main() -> None:
        for start in range(0, clients, BATCH):
            await asyncio.gather(*(one() for _ in range(min(BATCH, clients - start))))

    asyncio.run(main())

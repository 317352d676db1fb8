"""Is this machine steady enough for a class? ``python app.py hostcheck --duration 60``.

One process pinned to each usable core repeats a worker-sized piece of numpy work and counts how much of
it each ``WINDOW`` holds; slow windows on every core at once mean the host is slowing the machine
(docs/performance.md).
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import queue
import sys
import time

import numpy as np

from hybridviz.errors import HybridvizError

WINDOW = 0.02  # [s] of wall time a count covers
SLOW = 0.5  # a window holding less than this fraction of its core's median is slow


def _probe(core: int, seconds: float, window: float, out) -> None:
    """Count the work units of each `window` on `core` for `seconds`; put (core, counts) in `out`."""
    from hybridviz.sim.pool import pin_threads

    pin_threads({core})  # every thread (numpy's too); where the platform cannot, the probe runs unpinned
    A = np.random.default_rng(core).random((30, 5, 5)) + 5.0 * np.eye(5)
    start = time.perf_counter()
    end, edge, done, counts = start + seconds, start + window, 0, []
    while True:
        np.linalg.inv(A) @ A
        done += 1
        now = time.perf_counter()
        if now >= edge:
            counts.append(done)
            done, edge = 0, edge + window
            if now >= end:
                break
    out.put((core, counts))


def measure(seconds: float, window: float = WINDOW, cores: list[int] | None = None) -> dict:
    """Run one probe per core (default: every usable core) for `seconds`; return :func:`report`."""
    from hybridviz.sim.pool import usable_cores

    cores = sorted(usable_cores()) if cores is None else cores
    ctx = mp.get_context("spawn")
    out = ctx.Queue()
    procs = [ctx.Process(target=_probe, args=(core, seconds, window, out), daemon=True) for core in cores]
    for p in procs:
        p.start()
    try:
        counts = dict(out.get(timeout=seconds + 60.0) for _ in procs)
    except queue.Empty:
        codes = [p.exitcode for p in procs]
        raise HybridvizError(f"hostcheck: a probe process did not report (exit codes {codes}); "
                             "run it again with nothing else running") from None
    finally:
        for p in procs:
            p.join(timeout=5.0)
            if p.is_alive():
                p.terminate()
    return report(counts, window)


def report(counts: dict[int, list[int]], window: float) -> dict:
    """The figures of per-core work counts (core -> units in each window, windows aligned in time).

    Per core: its windows, how many were slow (below SLOW of its median) or below a third, and the
    first percentile of work against the median. Together (two cores or more): windows slow on every
    core at once, how many independent slowdowns would give (the product of the cores' slow fractions
    times the windows), and each stretch of consecutive such windows (start [s], length [ms], the
    slowest fraction on each core), longest first.
    """
    if not counts:
        raise HybridvizError("hostcheck measured no core")
    n = min(len(c) for c in counts.values())
    if n == 0:
        raise HybridvizError("hostcheck: a run shorter than one window measures nothing; give a longer --duration")
    cores = sorted(counts)
    rel = {c: np.asarray(counts[c][:n], float) / max(float(np.median(counts[c][:n])), 1e-9) for c in cores}
    per_core = {str(c): {"windows": n, "slow": int(np.sum(rel[c] < SLOW)), "below_a_third": int(np.sum(rel[c] < 1 / 3)),
                         "p1_of_median": float(np.percentile(rel[c], 1))} for c in cores}
    out = {"window_ms": window * 1e3, "seconds": n * window, "slow_below": SLOW, "cores": per_core,
           "together": None}
    if len(cores) < 2:
        return out
    both = np.all([rel[c] < SLOW for c in cores], axis=0)
    expected = float(np.prod([np.mean(rel[c] < SLOW) for c in cores]) * n)
    stretches, i = [], 0
    while i < n:
        if both[i]:
            j = i
            while j < n and both[j]:
                j += 1
            stretches.append({"at_s": i * window, "ms": (j - i) * window * 1e3,
                              "slowest": {str(c): float(rel[c][i:j].min()) for c in cores}})
            i = j
        else:
            i += 1
    stretches.sort(key=lambda s: -s["ms"])
    out["together"] = {"slow_windows": int(both.sum()), "expected_if_independent": expected,
                       "longest_ms": stretches[0]["ms"] if stretches else 0.0, "stretches": stretches}
    return out


def _text(r: dict) -> str:
    lines = [f"hostcheck: {r['seconds']:.0f} s in windows of {r['window_ms']:.0f} ms; a window is slow below "
             f"{r['slow_below']:.0%} of its core's median work"]
    for core, c in r["cores"].items():
        lines.append(f"  core {core}: {c['slow']} slow of {c['windows']} ({c['below_a_third']} below a third); "
                     f"first percentile {c['p1_of_median']:.2f} of the median")
    t = r["together"]
    if t is not None:
        lines.append(f"  every core slow at once: {t['slow_windows']} windows (independent slowdowns would give "
                     f"{t['expected_if_independent']:.2f}); longest stretch {t['longest_ms']:.0f} ms")
        for s in t["stretches"][:5]:
            slowest = ", ".join(f"core {c} {v:.2f}" for c, v in s["slowest"].items())
            lines.append(f"    at {s['at_s']:.2f} s: {s['ms']:.0f} ms (slowest: {slowest})")
        lines.append("  (with nothing else running, windows slow on every core at once are the host; a worker "
                     "due a fraction u of its core, at a fraction s of its speed for D, falls (1 - s/u) D behind)")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    if not 0 < args.duration < math.inf:
        raise HybridvizError(f"--duration must be a positive number of seconds, got {args.duration}")
    r = measure(args.duration)
    sys.stdout.write((json.dumps(r, indent=1) if args.json else _text(r)) + "\n")
    return 0

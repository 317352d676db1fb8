"""``python app.py simulate``: run the hybrid controller in the pymunk plant, headless.

Writes the time series and the summary as JSON (``--out``) and prints the summary in a few lines.
"""

from __future__ import annotations

import json
import math
import sys

import numpy as np

from hybridviz.errors import HybridvizError
from hybridviz.scene import load_scene
from hybridviz.sim.plant import Simulation

MAX_DURATION = 600.0  # [s] of simulated time


def simulate(scene_name: str, mode: str, duration: float | None) -> tuple[dict, Simulation]:
    """Run one simulation; return the JSON-ready result and the Simulation."""
    scene = load_scene(scene_name)
    if duration is None:
        duration = scene.task.duration + scene.task.settle
    if not math.isfinite(duration) or duration <= 0 or duration > MAX_DURATION:
        raise HybridvizError(f"--duration must be a number of seconds in (0, {MAX_DURATION:g}], got {duration:g}")
    steps = max(1, int(round(duration / scene.dt)))
    sim = Simulation(scene, mode, record_seconds=steps * scene.dt + scene.dt, record_every=1)  # every step
    sim.step(steps)
    records = sim.records

    def column(name):
        return np.array([getattr(r, name) for r in records]).tolist()

    series = {
        "t": column("t"), "q": column("q"), "qd": column("qd"),
        "contact_force": column("contact_force"), "force_target": column("force_target"),
        "ee_target": column("ee_target"),
        "ee_actual": [[*r.ee_position.tolist(), r.ee_angle] for r in records],
        "essential_error": column("essential_error"), "tau": column("tau"),
        "in_contact": [r.in_contact for r in records],
        "torque_saturated": [r.torque_saturated for r in records],
    }
    result = {
        "format": "hybridviz-simulation", "version": 1, "scene": scene.id, "mode": mode, "dt": scene.dt,
        "duration": steps * scene.dt,
        "joints": [j.name for j in sim.mechanism.joints],
        "essential_position": list(scene.essential_position),
        "essential_force": list(scene.essential_force),
        "force_axes": list(scene.force_axis_names()),
        "series": series, "summary": sim.summary(),
    }
    return result, sim


def run_simulate(args) -> int:
    """Run the ``simulate`` command; return the exit code (HybridvizError -> one line, exit 2)."""
    result, _ = simulate(args.scene, args.mode, args.duration)
    if args.out is not None:
        try:
            args.out.write_text(json.dumps(result, allow_nan=False) + "\n", encoding="utf-8")
        except OSError as exc:
            raise HybridvizError(f"cannot write {args.out}: {exc.strerror}") from None
    s = result["summary"]
    rel = s["force_error_max_relative"]
    lines = [
        f"{result['scene']} / {result['mode']}: {result['duration']:g} s at dt = {result['dt'] * 1000:g} ms",
        f"essential tracking error: {s['essential_error_rms'] * 1000:.3g} mm RMS (angles in mrad)",
        f"force error after settling: {s['force_error_rms']:.3g} RMS, {s['force_error_max']:.3g} max"
        + (f" ({rel * 100:.3g} % of the target)" if rel is not None else ""),
        f"time without contact: {s['time_without_contact']:.3g} s; largest constraint violation: "
        f"{s['max_constraint_violation'] * 1000:.3g} mm; torque-limit hits: {s['torque_limit_hits']} steps",
    ]
    if args.out is not None:
        lines.append(f"wrote {args.out}")
    sys.stdout.write("\n".join(lines) + "\n")
    return 0


run = run_simulate

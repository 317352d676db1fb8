"""``python app.py simulate``: run the hybrid controller in the pymunk plant, headless.

Checks the scene's default essential variables first (an impossible task is the analysis's reason in
one line, not a diverged run), prints the summary in a few lines and, with ``--out run.json``, writes
the summary as JSON and every step's time series beside it as ``run.npz`` (``np.load("run.npz")``:
one array a quantity, one row a step; the JSON's ``series.columns`` names their columns).
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np

from hybridviz.analysis import Settings
from hybridviz.errors import HybridvizError, SettingsError
from hybridviz.scene import POSITION_AXES, load_scene
from hybridviz.sim.plant import Simulation

MAX_DURATION = 600.0  # [s] of simulated time
FORMAT_VERSION = 2  # 2: the series in an NPZ file beside the JSON (1 had every step in the JSON)


def simulate(scene_name: str, mode: str, duration: float | None) -> tuple[dict, dict, Simulation]:
    """Run one simulation; return the JSON-ready result, the time series (arrays) and the Simulation."""
    scene = load_scene(scene_name)
    if duration is None:
        duration = scene.task.duration + scene.task.settle
    if not math.isfinite(duration) or duration <= 0 or duration > MAX_DURATION:
        raise HybridvizError(f"--duration must be a number of seconds in (0, {MAX_DURATION:g}], got {duration:g}")
    steps = max(1, int(round(duration / scene.dt)))
    try:  # the scene's essential variables, given: the controller checks them (check_settings)
        sim = Simulation(scene, mode, record_seconds=steps * scene.dt + scene.dt, record_every=1,  # every step
                         settings=Settings.from_scene(scene))
    except SettingsError as exc:
        raise HybridvizError(f"scene {scene.id!r}: its default essential variables: {exc}") from None
    sim.step(steps)
    series = sim.series()
    joints = [j.name for j in sim.mechanism.joints]
    force_axes = list(scene.force_axis_names())
    pose = ["x", "y", "phi"]
    columns = {
        "t": [], "q": joints, "qd": joints, "contact_force": force_axes, "force_target": force_axes,
        "ee_actual": pose, "ee_target": pose,
        "essential_error": [POSITION_AXES[i] if i is not None else f"e{k}"
                            for k, i in enumerate(_axis_index(sim))],
        "tau": joints, "in_contact": [], "torque_saturated": [],
    }
    result = {
        "format": "hybridviz-simulation", "version": FORMAT_VERSION, "scene": scene.id, "mode": mode,
        "dt": scene.dt, "duration": steps * scene.dt, "joints": joints,
        "essential_position": list(scene.essential_position),
        "essential_force": list(scene.essential_force),
        "force_axes": force_axes,
        "series": {"steps": int(len(series["t"])), "columns": columns},
        "summary": sim.summary(),
    }
    return result, series, sim


def _axis_index(sim: Simulation) -> list:
    axes = sim._controller.essential_axes
    return list(axes) if axes is not None else [None] * sim._controller.E_p.shape[1]


def run_simulate(args) -> int:
    """Run the ``simulate`` command; return the exit code (HybridvizError -> one line, exit 2)."""
    result, series, _ = simulate(args.scene, args.mode, args.duration)
    written = []
    if args.out is not None:
        out = Path(args.out)
        npz = out.with_suffix(".npz")
        if npz == out:
            raise HybridvizError(f"--out names the summary JSON (e.g. run.json); the series go beside it as "
                                 f"run.npz; got {out}")
        result["series"]["file"] = npz.name
        try:
            with open(npz, "wb") as handle:
                np.savez(handle, **series)
            out.write_text(json.dumps(result, allow_nan=False, indent=1) + "\n", encoding="utf-8")
        except OSError as exc:
            raise HybridvizError(f"cannot write {exc.filename or out}: {exc.strerror}") from None
        written = [out, npz]
    s = result["summary"]
    rel = s["force_error_max_relative"]
    lines = [
        f"{result['scene']} / {result['mode']}: {result['duration']:g} s at dt = {result['dt'] * 1000:g} ms",
        f"essential tracking error: {s['essential_error_rms'] * 1000:.3g} mm RMS (angles in mrad)",
        f"force error after settling: {s['force_error_rms']:.3g} RMS, {s['force_error_max']:.3g} max"
        + (f" ({rel * 100:.3g} % of the target)" if rel is not None else ""),
        f"time without contact: {s['time_without_contact']:.3g} s; largest constraint violation: "
        f"{s['max_constraint_violation'] * 1000:.3g} mm; torque-limit hits: {s['torque_limit_hits']} steps",
        *(f"note: {note}" for note in s["notes"]),
    ]
    if written:
        lines.append("wrote " + " and ".join(map(str, written)))
    sys.stdout.write("\n".join(lines) + "\n")
    return 0


run = run_simulate

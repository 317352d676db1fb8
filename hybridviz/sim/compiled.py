"""The compiled lock-step (``hybridviz/sim/_lockstep.c``), or None where it is not built.

Without it, or with a stale build, there is no lock-step: every simulation takes the reference
controller's step by itself (docs/design.md). Users read :data:`lockstep` when they set up, so tests can
swap it.
"""

from __future__ import annotations

import warnings

ABI = 8
"""The interface of ``_lockstep.c`` (its ABI) this code calls."""


PLANT_ABI = 2
"""The interface of ``_plant.c`` (the plant's step and its inverse-dynamics sensor, 2: and ``STEP_ROW``) this
code calls."""


def _load(name: str, abi: int, without: str):
    """The built module ``hybridviz.sim.<name>``, or None (not built, or built for another ABI: `without`
    says what runs instead)."""
    import importlib

    try:
        module = importlib.import_module(f"hybridviz.sim.{name}")
    except ImportError:
        return None
    if getattr(module, "ABI", None) != abi:
        warnings.warn(f"hybridviz/{name} was built for ABI {getattr(module, 'ABI', None)}, this code needs "
                      f"{abi}: {without}; rebuild it with `pip install -e .`", RuntimeWarning, stacklevel=3)
        return None
    return module


lockstep = _load("_lockstep", ABI, "every simulation steps alone")
"""The module ``hybridviz.sim._lockstep`` (``Stepper``, ``surface_sensors``), or None."""

plant = _load("_plant", PLANT_ABI, "the plant steps through cffi and Pinocchio")
"""The module ``hybridviz.sim._plant`` (``build``, ``set_lean``, ``step``, ``wrenches``, ``rows``, ``STEP_ROW``), or None:
then the plant steps through pymunk's cffi calls and reads its inverse-dynamics sensor with Pinocchio."""


def loops() -> str:
    """Whether the lock-step runs, for the benchmark and load reports: "compiled", or "none" (every
    simulation steps alone)."""
    return "none" if lockstep is None else "compiled"

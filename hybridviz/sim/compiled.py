"""The compiled lock-step (``hybridviz/sim/_lockstep.c``), or None where it is not built.

Without it, or with a stale build, there is no lock-step: every simulation takes the reference
controller's step by itself (docs/design.md). Users read :data:`lockstep` when they set up, so tests can
swap it.
"""

from __future__ import annotations

import warnings

ABI = 7
"""The interface of ``_lockstep.c`` (its ABI) this code calls."""


def _load():
    try:
        from hybridviz.sim import _lockstep
    except ImportError:
        return None
    if getattr(_lockstep, "ABI", None) != ABI:
        warnings.warn(f"hybridviz/_lockstep was built for ABI {getattr(_lockstep, 'ABI', None)}, this code "
                      f"needs {ABI}: every simulation steps alone; rebuild it with `pip install -e .`",
                      RuntimeWarning, stacklevel=2)
        return None
    return _lockstep


lockstep = _load()
"""The module ``hybridviz.sim._lockstep`` (``Stepper``, ``surface_sensors``), or None."""


PLANT_ABI = 1
"""The interface of ``_plant.c`` (the plant's step and its inverse-dynamics sensor) this code calls."""


def _load_plant():
    try:
        from hybridviz.sim import _plant
    except ImportError:
        return None
    if getattr(_plant, "ABI", None) != PLANT_ABI:
        warnings.warn(f"hybridviz/_plant was built for ABI {getattr(_plant, 'ABI', None)}, this code needs "
                      f"{PLANT_ABI}: the plant steps through cffi and Pinocchio; rebuild it with `pip install -e .`",
                      RuntimeWarning, stacklevel=2)
        return None
    return _plant


plant = _load_plant()
"""The module ``hybridviz.sim._plant`` (``build``, ``set_lean``, ``step``, ``wrenches``, ``rows``), or None:
then the plant steps through pymunk's cffi calls and reads its inverse-dynamics sensor with Pinocchio."""


def loops() -> str:
    """Whether the lock-step runs, for the benchmark and load reports: "compiled", or "none" (every
    simulation steps alone)."""
    return "none" if lockstep is None else "compiled"

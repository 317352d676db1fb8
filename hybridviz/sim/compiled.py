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


def loops() -> str:
    """Whether the lock-step runs, for the benchmark and load reports: "compiled", or "none" (every
    simulation steps alone)."""
    return "none" if lockstep is None else "compiled"

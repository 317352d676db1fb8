"""The compiled inner loops of the lock-step (``hybridviz/sim/_lockstep.c``), or None where they are not.

Without them, or with a stale build, the lock-step runs the same arithmetic in numpy, the reference the
loops are tested against (docs/design.md). Users read :data:`lockstep` when they set up, so tests can swap it.
"""

from __future__ import annotations

import warnings

ABI = 3
"""The interface of ``_lockstep.c`` (its ABI) this code calls."""


def _load():
    try:
        from hybridviz.sim import _lockstep
    except ImportError:
        return None
    if getattr(_lockstep, "ABI", None) != ABI:
        warnings.warn(f"hybridviz/_lockstep was built for ABI {getattr(_lockstep, 'ABI', None)}, this code "
                      f"needs {ABI}: running the numpy loops; rebuild it with `pip install -e .`",
                      RuntimeWarning, stacklevel=2)
        return None
    return _lockstep


lockstep = _load()
"""The module ``hybridviz.sim._lockstep`` (``control``, ``essential_motion``, ``surface_sensors``), or None."""


def loops() -> str:
    """Which loops the lock-step runs, for the benchmark and load reports: "compiled" or "numpy"."""
    return "numpy" if lockstep is None else "compiled"

"""Step many simulations together: one call advances the tabs of a worker process (conventions: DESIGN.md).

:func:`step_many` is the stable entry point of the worker processes (:mod:`hybridviz.simpool`): it
advances each simulation by its own number of control steps with the same result as calling
``Simulation.step`` on each, and isolates a simulation whose step raises from the others.
"""

from __future__ import annotations

from collections.abc import Sequence

from hybridviz.sim import Simulation, StepRecord


def step_many(sims: Sequence[Simulation], counts: Sequence[int]) -> list[StepRecord | Exception | None]:
    """Advance ``sims[i]`` by ``counts[i]`` control steps; return one result per simulation.

    The result is what ``sims[i].step(counts[i])`` would leave, to rounding: ``t``, ``q``, the
    controller's state (reference theta_d, force integral, applied target offset, ...), the plant's
    state, ``records``/``last_record`` and ``summary()``. ``counts[i] == 0`` leaves ``sims[i]``
    untouched (result None); otherwise the result is the last StepRecord. A simulation whose step raises
    gets the exception as its result and the others go on (its state is whatever the failing step left).

    sims: B simulations (distinct objects); counts: B whole numbers >= 0 (a negative count is that
    simulation's error, as ``Simulation.step`` reports it).
    """
    if len(sims) != len(counts):
        raise ValueError(f"step_many needs one count per simulation, got {len(sims)} sims and "
                         f"{len(counts)} counts")
    results: list[StepRecord | Exception | None] = []
    for sim, count in zip(sims, counts):
        if count == 0:
            results.append(None)
            continue
        try:
            results.append(sim.step(count))
        except Exception as exc:  # noqa: BLE001 - the contract: one failing tab does not stop the others
            results.append(exc)
    return results

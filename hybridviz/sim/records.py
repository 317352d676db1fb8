"""A simulation's step records: :class:`StepRecord` and the flat tuples its history keeps until read.

A record is built from one flat tuple of floats (t, q, qd, wrench, target wrench, pose, target pose,
essential errors, torques, then the contact flag and the saturated joints' names), which the garbage
collector does not track; the lock-step (:mod:`hybridviz.sim.batch`) and :class:`~hybridviz.sim.plant.Simulation`
both write them. A leaf module: the lock-step reads records without importing the simulation that calls it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import lru_cache
from itertools import accumulate

import numpy as np

@dataclass(frozen=True)
class StepRecord:
    """One control step. n joints (mechanism column order), k contacts, alpha essential axes."""

    t: float  # [s]
    q: np.ndarray  # (n,) [rad or m], virtual joints computed from the plant state
    qd: np.ndarray  # (n,) [rad/s or m/s]
    contact_force: np.ndarray  # (3k,) measured wrench, robot on environment [N, N, N m]
    force_target: np.ndarray  # (3k,)
    ee_position: np.ndarray  # (2,) [m]
    ee_angle: float  # [rad]
    ee_target: np.ndarray  # (3,) (x, y, phi)
    essential_error: np.ndarray  # (alpha,) E_p^T (target - actual): along the essential directions in use
    tau: np.ndarray  # (n,) applied joint torques [N m], zeros on passive joints
    in_contact: bool
    torque_saturated: bool
    warnings: tuple[str, ...]

    def __reduce__(self):
        """Pickle the eight float arrays as the bytes of one (a worker sends the record of every playing
        tab each frame): about 4 us each way instead of 9-14 for eight numpy arrays."""
        arrays = [getattr(self, name) for name in _RECORD_ARRAYS]
        values = np.concatenate(arrays, dtype=float).tobytes()
        return (_unpickle_record, (self.t, self.ee_angle, values, tuple(map(len, arrays)),
                                   self.in_contact, self.torque_saturated, self.warnings))


_CONTACT_LOST = ("contact lost: the force sensor reads no contact; until it does, the controller holds "
                 "every joint on its reference (the paper assumes the contact holds)")


_RECORD_FIELDS = tuple(f.name for f in dataclasses.fields(StepRecord))
_RECORD_ARRAYS = ("q", "qd", "contact_force", "force_target", "ee_position", "ee_target", "essential_error",
                  "tau")


def _unpickle_record(t, ee_angle, values, sizes, in_contact, saturated, warnings) -> StepRecord:
    """The StepRecord of :meth:`StepRecord.__reduce__`: its arrays are views of one array of `values`."""
    v = np.frombuffer(values, dtype=float).copy()  # writable, as a record's arrays always are
    q, qd, f, f_t, ee, target, err, tau = [v[i:j] for i, j in _record_bounds(sizes)]
    record = object.__new__(StepRecord)
    record.__dict__.update(zip(_RECORD_FIELDS, (t, q, qd, f, f_t, ee, ee_angle, target, err, tau, in_contact,
                                                saturated, warnings)))
    return record


@lru_cache(maxsize=64)
def _record_bounds(sizes: tuple) -> tuple:
    """(start, end) of each of a record's arrays in its pickled values."""
    ends = tuple(accumulate(sizes))
    return tuple(zip((0,) + ends[:-1], ends))


def _record_layout(n: int, k3: int, alpha: int) -> tuple:
    """Return the slices of one flat record tuple: t, q, qd, contact_force, force_target, ee (x, y,
    angle), ee_target, essential_error, tau, in_contact, saturated names (a tuple of length
    ``layout[-1] + 1``)."""
    bounds, at = [], 1
    for size in (n, n, k3, k3, 3, 3, alpha, n):
        bounds.append(slice(at, at + size))
        at += size
    return tuple(bounds) + (at, at + 1)


def _flat_of(r: StepRecord) -> tuple:
    """The flat tuple of a built record (:func:`_record_of` the other way; saturation as a flag)."""
    return (r.t, *r.q, *r.qd, *r.contact_force, *r.force_target, *r.ee_position, r.ee_angle, *r.ee_target,
            *r.essential_error, *r.tau, r.in_contact, r.torque_saturated)


def _record_of(raw: tuple, layout: tuple, _new=object.__new__, _fromiter=np.fromiter) -> StepRecord:
    """Build the StepRecord of one step from the flat tuple the fast loop keeps.

    A flat tuple of floats holds no GC-tracked objects (the collector untracks it), so a long history
    costs the garbage collector nothing. The frozen dataclass's ``__init__`` sets its 13 fields one
    ``object.__setattr__`` at a time; filling ``__dict__`` in one call makes the same object faster.
    """
    s_q, s_qd, s_f, s_ft, s_ee, s_tg, s_err, s_tau, i_contact, i_sat = layout
    in_contact, saturated = raw[i_contact], raw[i_sat]
    warnings = () if in_contact else (_CONTACT_LOST,)
    if saturated:
        warnings += ("torque limit hit on " + ", ".join(saturated),)
    values = _fromiter(raw, float, i_contact)  # one array of the leading floats; the fields are views of it
    e = s_ee.start
    record = _new(StepRecord)
    record.__dict__.update(zip(_RECORD_FIELDS, (
        raw[0], values[s_q], values[s_qd], values[s_f], values[s_ft], values[e:e + 2], raw[e + 2],
        values[s_tg], values[s_err], values[s_tau], in_contact, bool(saturated), warnings)))
    return record

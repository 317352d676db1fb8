"""Step many simulations together: the controller of Figure 7 vectorised over a worker's tabs.

:func:`step_many` advances each simulation by its own number of control steps with the same result, to
rounding, as ``Simulation.step`` on each, and isolates a simulation whose step raises. The closed forms,
the padding of mixed essential choices, the guards and the compiled loops: docs/design.md ("The lock-step").
"""

from __future__ import annotations

import collections
import math
from collections import Counter
from collections.abc import Sequence
from contextlib import contextmanager
from itertools import chain

import numpy as np

from hybridviz.sim import compiled, control, shared_space
from hybridviz.sim.batch_kinematics import kinematics_of
from hybridviz.sim.control import ARBITRARY_STIFFNESS, Controller
from hybridviz.sim.records import StepRecord, _record_of  # Simulation (hybridviz.sim.plant) steps through
# this module, so its name in the annotations here is not imported

MIN_COVERED_GROUP = 3
"""Where the controller's fast path covers every member's choice (``Simulation.step`` about 25-80 us a
step), groups smaller than this step each simulation alone; with the compiled loops
(:mod:`hybridviz.sim.compiled`) a lock-step costs about 30 us plus the plants' step, whatever its size.
Measured in 33-step frames (CPU a simulation-step, best of two), lock-step against alone: jig hand 1 tab
36.6 against 23.7 us, 2 tabs 20.4 against 24.0, 3 tabs 13.9 against 24.5; the peg 2 tabs 34.4 against
33.7, 3 tabs 29.3 against 34.0; the two robots 2 tabs 84.4 against 79.8, 3 tabs 65.4 against 80.4.
A group with another choice (the reference path, about 250 us) is stepped together from one simulation
on, its covered members too: next to a lock-step that runs anyway, one covered member costs about what
it costs alone and two or more cost less."""

MIN_COVERED_GROUP_NUMPY = 7
"""MIN_COVERED_GROUP where the loops are not compiled (a lock-step then costs about 130 us of numpy calls
whatever its size): jig hand, 6 tabs 27.3 us in a lock-step against 25.1 alone, 7 tabs 24.3-25.3
against 26.2-26.4, 8 tabs 21.7 against 25.6 (in their own spaces the break-even was at 8)."""

MEMBER_CACHE = 16
"""Choices of essential variables (in a group's row order) whose per-simulation arrays a scene's
kinematics keep for later frames (the latest used): a frame whose members' choices are those of an
earlier one builds no arrays (mixed choices, 30 tabs: the group's build 430-460 -> 160 us offline;
0.6-0.7 ms at the median of a class's 14 ms frames before)."""

SHARE_FROM = 2
"""The fewest plants of a lock-step that step in one shared chipmunk space (:mod:`hybridviz.sim.shared_space`)
rather than each in its own: from two on it costs less at every size measured (jig hand, 33-step frames,
CPU a simulation-step: 2 tabs 65.7 against 68.4 us, 4 tabs 36.8 against 41.0, 8 tabs 21.7 against 26.2,
30 tabs 10.6 against 14.8)."""


def step_many(sims: Sequence[Simulation], counts: Sequence[int]) -> list[StepRecord | Exception | None]:
    """Advance ``sims[i]`` by ``counts[i]`` control steps; return one result per simulation.

    The result is what ``sims[i].step(counts[i])`` would leave, to rounding: ``t``, ``q``, the
    controller's state (reference theta_d, force integral, applied target offset, ...), the plant's
    state, ``records``/``last_record`` and ``summary()``. ``counts[i] == 0`` leaves ``sims[i]``
    untouched (result None); otherwise the result is the last StepRecord. A simulation whose step raises
    gets the exception as its result and the others go on (its state is whatever the failing step left).

    sims: B distinct simulations; counts: B whole numbers >= 0 (a negative count is that simulation's
    error, as ``Simulation.step`` reports it).
    """
    if len(sims) != len(counts):
        raise ValueError(f"step_many needs one count per simulation, got {len(sims)} sims and "
                         f"{len(counts)} counts")
    if len({id(sim) for sim in sims}) != len(sims):
        raise ValueError("step_many got the same simulation twice: pass each once, with the sum of its counts")
    results: list[StepRecord | Exception | None] = [None] * len(sims)
    groups: list[tuple[object, list[int]]] = []
    for i, (sim, count) in enumerate(zip(sims, counts)):
        if count == 0:
            continue
        key = _group_key(sim, count)
        if key is None:
            results[i] = _step_one(sim, count)
            continue
        for other_key, members in groups:  # a list: scenes are equal by value but not hashable
            if other_key == key:
                members.append(i)
                break
        else:
            groups.append((key, [i]))
    for _, members in groups:
        covered = all(getattr(sims[i]._controller, "_fast_mode", None) is not None for i in members)
        smallest = MIN_COVERED_GROUP if compiled.lockstep is not None else MIN_COVERED_GROUP_NUMPY
        if covered and len(members) < smallest:  # the controller's own fast step is cheaper
            for i in members:
                results[i] = _step_one(sims[i], counts[i])
            continue
        _Group([sims[i] for i in members], [int(counts[i]) for i in members]).run(results, members)
    return results


def _step_one(sim: Simulation, count: int) -> StepRecord | Exception:
    try:
        return sim._step_alone(count)
    except Exception as exc:  # noqa: BLE001 - the contract: one failing tab does not stop the others
        return exc


def alone_reason(sim: Simulation) -> str | None:
    """Why the lock-step leaves `sim` to its own ``Simulation.step``, in a few words, or None (it covers it).

    A moving feature, fewer joints than task coordinates and Raibert-Craig's force command carried from a
    contact away from the end effector have the controller's own step, as ``Controller._update_reference``
    has them (under selection the lock-step groups equal essential motions only: ``I - S`` follows them); the
    batched kinematics cover planar revolute robots with virtual slides and pivots, all robot joints active.
    """
    controller = sim._controller
    why = ("the reference path (fast=False)" if not sim.fast else
           "its filters are overridden" if "filters" in controller.__dict__ else
           "a passive robot joint" if np.any(controller.passive[:controller.n_robot]) else
           "a moving feature" if controller._moving else
           "fewer joints than task coordinates" if controller.task_rank < 3 else
           "selection with the contact away from the end effector" if (
               controller.mode == "selection" and not controller._selection_at_ee) else None)
    if why is None and kinematics_of(sim.mechanism, controller) is None:
        why = "kinematics the lock-step does not batch"
    return why


def _group_key(sim: Simulation, count) -> tuple | None:
    """Return what must be equal for simulations to step together, or None (step it alone)."""
    if int(count) != count or count < 1 or alone_reason(sim) is not None:
        return None
    controller = sim._controller
    axes = controller.essential_axes
    if axes is not None and len(set(axes)) == len(axes):  # axes of the task frame: any mix (masks) ...
        if controller.mode == "selection":  # ... of forces: I - S follows the essential motions
            return (sim.scene, controller.mode, controller.settings.essential_position)
        return (sim.scene, controller.mode)
    return (sim.scene, controller.mode, _choice(controller))  # general directions: equal choices only


# ------------------------------------------------------------------------------ the lock-step
def _inverse(A: np.ndarray, pad: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
             ) -> tuple[np.ndarray, np.ndarray]:
    """Return (A^-1, ok) for symmetric positive definite matrices A (B, k, k) (Gram matrices).

    ok (B,): the bound ``k tr(A) tr(A^-1)`` on the 1-norm condition number (``||A||_1 <= sqrt(k) ||A||_2
    <= sqrt(k) tr(A)`` for such matrices) is at most ``control.FAST_COND_LIMIT``; a singular or
    non-finite matrix is not ok.

    pad: (identity, padded, kept) for Gram matrices of padded rows, whose rows and columns of A are zero
    on the padding: identity (B, k, k) is 1.0 on the padding's diagonal, padded and kept (B,) count the
    padding's and a simulation's own rows. A + identity is block diagonal (own block, I), so its inverse
    is (own block^-1, I) and its product with the padded rows is the unpadded one; the guard is that of
    the own block alone (k = kept, tr(A) is the own block's, tr((A + identity)^-1) - padded the own
    inverse's), so the identity neither hides an ill-conditioned block nor makes a good one look bad.
    No own rows: ok.

    The bound is also at least k^2 (``tr(A) tr(A^-1) >= k^2`` for such matrices): one below it (to
    rounding) is the inverse of a numerically singular matrix, whose trace can come out small or
    negative (about a third of 5 x 5 Gram matrices of rows equal to 1e-9).
    """
    if pad is not None:
        identity, padded, kept = pad
        A_inv = _stacked_inverse(A + identity)
        own_trace = np.trace(A_inv, axis1=1, axis2=2) - padded
        bound = kept * np.trace(A, axis1=1, axis2=2) * own_trace
        return A_inv, (bound <= control.FAST_COND_LIMIT) & (bound >= kept ** 3 * SPD_BOUND_FLOOR)
    k = A.shape[-1]
    A_inv = 1.0 / A if k == 1 else _stacked_inverse(A)
    bound = np.trace(A, axis1=1, axis2=2) * np.trace(A_inv, axis1=1, axis2=2)
    return A_inv, (bound <= control.FAST_COND_LIMIT / k) & (bound >= k * k * SPD_BOUND_FLOOR)


SPD_BOUND_FLOOR = 1.0 - 1e-9
""":func:`_inverse`'s lower bound ``k^2`` on ``tr(A) tr(A^-1)``, less rounding (``hybridviz/sim/_lockstep.c``
applies the same)."""


def _padding(keep: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The ``pad`` argument of :func:`_inverse` for own-row masks keep (B, k) of 1.0 and 0.0."""
    return np.eye(keep.shape[1]) * (1.0 - keep)[:, None, :], (1.0 - keep).sum(axis=1), keep.sum(axis=1)


def _stacked_inverse(A: np.ndarray) -> np.ndarray:
    """Return the inverses of a stack A (B, k, k); a singular matrix's inverse is all NaN (the guards
    then refuse it), the others are inverted one by one."""
    try:
        return np.linalg.inv(A)
    except np.linalg.LinAlgError:
        A_inv = np.full_like(A, np.nan)
        for i, a in enumerate(A):
            try:
                A_inv[i] = np.linalg.inv(a)
            except np.linalg.LinAlgError:
                pass
        return A_inv


def _inverse_square(A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return (A^-1, ok) for square matrices A (B, k, k): ok (B,) where the 1-norm condition number is
    at most ``control.FAST_COND_LIMIT`` (the fast path's guard); singular or non-finite: not ok."""
    A_inv = _stacked_inverse(A)
    norms = np.abs(np.concatenate((A, A_inv), axis=2)).sum(axis=1)  # column sums of both, (B, 2k)
    k = A.shape[-1]
    return A_inv, norms[:, :k].max(axis=1) * norms[:, k:].max(axis=1) <= control.FAST_COND_LIMIT


def _mv(A: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Return A x for stacks A (B, r, c) and x (B, c): (B, r)."""
    return (A @ x[..., None])[..., 0]


_CHUNK = 256  # steps kept in the row buffer before they go into the simulations' histories


def _choice(controller: Controller) -> tuple:
    """What identifies a controller's essential variables: the columns of E_p and E_f (its settings')."""
    settings = controller.settings
    return settings.essential_position, settings.essential_force


def _mask(rows: list[list[int]], width: int) -> np.ndarray:
    """(B, width) of 1.0 at each simulation's own rows, 0.0 elsewhere."""
    mask = np.zeros((len(rows), width))
    for i, own in enumerate(rows):
        mask[i, own] = 1.0
    return mask


def _stack(columns: list[np.ndarray], rows: int, width: int) -> np.ndarray:
    """Stack matrices (rows, c_i) into (B, rows, width), zero columns padding each to `width`."""
    out = np.zeros((len(columns), rows, width))
    for i, E in enumerate(columns):
        out[i, :, :E.shape[1]] = E
    return out


class _Group:
    """Simulations of equal scene and mode, stepped together (arrays (B, ...)), whatever their
    essential variables.

    The controller's state (theta_d, force integral, applied offset, x0, first step) lives in arrays
    while the group runs. Each step writes one row per simulation (the record's numbers, contact,
    saturation, closure violation) into a buffer; :meth:`_flush` turns a simulation's rows into its
    history and running figures exactly as ``Simulation.step`` does, before a step it takes alone
    (``Simulation.step(1)``), every ``_CHUNK`` steps and at the end of its count.

    Essential variables. Where every member has the same, what they fix is folded into the affine map
    (E_p^T J_t next to J_c, J_c^T M_f, the square K). A mixed group (essential motions along axes of
    the task frame, any mix of them) keeps per-simulation arrays instead (``members``):

    - motion: the essential rows padded to the union of the members' axes (``union``, U: those columns
      of I), ``M = D U^T J_t`` with D (B, u) the 0/1 mask of a simulation's own axes (F_p depends on
      the rows' span only, so their order does not matter), so ``A = [J_c; D U^T J_t]`` (3k + u rows;
      an axis nobody holds costs no row) has zero rows and ``A A^T`` zero rows and columns on the
      padding, which :func:`_inverse` fills with a decoupled identity block: ``(A A^T + I - D)^-1``
      is ``((A A^T)_own^-1, I)`` and the padded rows contribute exactly nothing (``H``'s padded columns
      are zero, ``D E_p^T v_r`` zero there); the row keeps ``D * error`` and each simulation's history
      its own axes in its own order;
    - force: E_f (3k, beta_i) padded with zero columns to the widest, ``V = W^T E_f`` (B, m, beta) and
      ``V^T Z`` padded as ``A A^T``; where every member's force filter is constant (no essential
      force, or a square V), the stack of M_f (B, 3k, 3k);
    - the hold of the arbitrary directions: selected per simulation (``hold``).

    The square K is a per-choice special case: a mixed group uses the Gram form for all its members
    (one set of numpy calls whatever the mix; a sub-path for its square members would add calls).
    """

    def __init__(self, sims: list[Simulation], counts: list[int]):
        order = sorted(range(len(sims)), key=lambda i: -counts[i])  # those still stepping: a prefix
        self.order = order
        self.sims = [sims[i] for i in order]
        self.counts = [counts[i] for i in order]
        rep = self.sims[0]
        c = rep._controller
        self.kin = kin = kinematics_of(rep.mechanism, c)
        self.mode = c.mode
        n, nr, k3 = c.n, c.n_robot, 3 * rep.mechanism.n_contacts
        self.n, self.nr, self.k3 = n, nr, k3
        self.dt = c.dt
        self.gains = (c.kp, c.kd, c.kf, c.ki)
        self.f_target = c._force.copy()
        self.waypoints = c._waypoints
        self.duration = rep.scene.task.duration
        self.path = kin.path(self.waypoints, self.duration, self.dt)
        self.settle = rep.scene.task.settle
        self.v_c = c._v_c.copy() if np.any(c._v_c) else None
        self.limits = c.limits
        self.lowest_limit = float(np.min(c.limits))
        self.names = c.joint_names
        self.offset_follow = (c.OFFSET_SPEED * self.dt, c.OFFSET_RATE * self.dt, c.OFFSET_SNAP)
        self.k_a, self.d_a = ARBITRARY_STIFFNESS * c.kp, math.sqrt(ARBITRARY_STIFFNESS) * c.kd
        if self.mode == "selection":
            self.I_minus_S = c._I_minus_S
            self.S_sel = np.eye(3) - c._I_minus_S
        shared = kin.constants.get("shared")
        if shared is None:  # what no choice changes: W, the virtual-rate map
            shared = kin.constants["shared"] = self._shared_constants(c)
        self.W, self.L_v, self.virtual_cols, self.virtual_in_order = shared
        controllers = [sim._controller for sim in self.sims]
        choices = tuple(_choice(d) for d in controllers)
        known = kin.constants.setdefault("members", collections.OrderedDict())
        bundle = known.get((self.mode, choices))
        if bundle is None:  # what these choices, in this order, fix (read only: shared by later frames)
            bundle = self._essentials(c, controllers, choices)
            known[(self.mode, choices)] = bundle
            while len(known) > MEMBER_CACHE:
                known.popitem(last=False)
        else:
            known.move_to_end((self.mode, choices))
        self.__dict__.update(bundle)
        self.pow2 = 2.0 ** np.arange(n)
        # Row layout: the record tuple's numbers (Simulation's _record_layout, with the widest alpha),
        # then contact, saturation bits and the closure violation.
        self.width = 1 + 3 * n + 2 * k3 + 6 + self.alpha
        self.raw_width = 2 * nr + k3 + 1  # theta, theta_dot, wrench, in_contact
        self.fast_motion = self.mode in ("west_asada", "no_force") and self.v_c is None
        B = len(self.sims)
        self.no_bits, self.zeros_v = np.zeros((B, 1)), np.zeros((B, n - nr))
        self.f_targets = np.broadcast_to(self.f_target, (B, k3))
        self.rows = None  # (steps, B, width + 3), from run
        self.alive = np.ones(B, dtype=bool)
        self.failures: dict[int, Exception] = {}
        self.start = [0] * B  # the first buffered row not yet flushed, per simulation
        self.state = {"theta_d": np.zeros((B, n)), "integral": np.zeros((B, k3)), "applied": np.zeros((B, 3)),
                      "offset": np.zeros((B, 3)), "x0": np.zeros((B, 3)), "first": np.zeros(B, dtype=bool),
                      "steps": np.zeros(B, dtype=int)}
        for i in range(B):
            self._load(i)
        self.fresh = bool(self.state["first"].any() or np.isnan(self.state["x0"]).any())
        self.dragging = bool((self.state["offset"] != self.state["applied"]).any())
        self._views = (None,)
        self._compiled = compiled.lockstep  # or None: the numpy motion loop
        self._u = (self.slice_A.stop - self.slice_A.start) // n - k3  # A's rows of essential motions
        self._t0 = kin._slices[1].start  # J_t's columns in the affine map's output
        self._empty = np.empty(0)  # what the compiled loops get for an array a group does not use
        # The loose hold of the arbitrary directions: 0 none, 1 every member, 2 each as st["hold"] says.
        self._hold_mode = (1 if self.hold_all else 2) if self.hold_any else 0
        self._whole_step = self._compiled_constants()
        self._hosts, self._hosted, self._whole = [], [], None  # shared chipmunk spaces: _share_plants

    def _essentials(self, c: Controller, controllers: list[Controller], choices: tuple) -> dict:
        """The attributes the members' choices of essential variables fix (``choices``, in row order;
        c: the first member's controller): E_p, E_f, V, M_f, mixed and union, the affine map's
        constants (:meth:`_map`) and the per-simulation arrays (:meth:`_prepare_members`), these made
        read only (a later frame's group of the same choices shares them)."""
        before = set(self.__dict__)
        self.mixed = len(set(choices)) > 1
        self.E_p, self.E_f = c.E_p, c.E_f  # one choice's (a mixed group's are in members)
        self.V, self.M_f = self._force_filter(c.E_f)
        M_fs = [self._force_filter(d.E_f)[1] for d in controllers] if self.mixed else [self.M_f]
        self.union = (np.array(sorted({a for d in controllers for a in d.essential_axes}), dtype=int)
                      if self.mixed else None)  # the axes any member holds essential
        key = (self.mode, ("axes", *self.union.tolist()) if self.mixed else choices[0])
        constants = self.kin.constants.get(key)
        if constants is None:  # the affine map, with what a single choice fixes folded in
            constants = self.kin.constants[key] = (self._map(np.eye(3)[:, self.union], None, square=False)
                                                   if self.mixed else self._map(c.E_p, self.M_f, square=True))
        self.__dict__.update(constants)
        self._prepare_members(controllers, M_fs)
        bundle = {name: value for name, value in self.__dict__.items() if name not in before}
        for value in (self.E_f_all, *self.members.values()):  # the arrays made here
            for a in value if isinstance(value, tuple) else (value,):
                a.flags.writeable = False
        return bundle

    def _shared_constants(self, c: Controller) -> tuple:
        """(W, L_v, virtual columns, whether they follow the robot's): W (3k, m) an orthonormal basis of
        the wrenches that load no passive joint, L_v the virtual rates' least squares map (or None)."""
        J_c0 = self.kin.evaluate(c.mechanism.q_start[None, :self.nr])[3][0]
        passive = c.passive
        if np.any(passive):
            _, sv, Vt = np.linalg.svd(J_c0[:, passive].T)
            rank = int(np.count_nonzero(sv > 1e-10 * max(sv[0], 1.0)))
            W = Vt[rank:].T
        else:
            W = np.eye(self.k3)
        virtual_cols = c._virtual_cols
        Jv = J_c0[:, virtual_cols]
        L_v = np.linalg.solve(Jv.T @ Jv, Jv.T) if len(virtual_cols) else None
        return W, L_v, virtual_cols, list(virtual_cols) == list(range(self.nr, self.n))

    def _force_filter(self, E_f: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """(V, M_f) of essential forces E_f (3k, beta): V = W^T E_f (m, beta) and, where it is constant
        (no essential force, or a square well-conditioned V), M_f (3k, 3k) with F_f J_c^T w = J_c^T M_f w."""
        key = ("force", E_f.shape, E_f.tobytes())
        known = self.kin.constants.get(key)
        if known is None:
            W = self.W
            V, M_f = W.T @ E_f, None
            if V.shape[1] == 0:
                M_f = np.zeros((self.k3, self.k3))
            elif V.shape[0] == V.shape[1] and np.linalg.cond(V, 1) <= control.FAST_COND_LIMIT:
                M_f = W @ np.linalg.solve(V.T, E_f.T)  # W (E_f^T W)^-1 E_f^T: V^T, not V (eq. (30))
            known = self.kin.constants[key] = (V, M_f)
        return known

    def _map(self, E_p: np.ndarray, M_f: np.ndarray | None, square: bool) -> dict:
        """The kinematics' affine map z -> (..., J_c) with what is linear in J_t and J_c appended:
        M = E_p^T J_t right after J_c (A = [J_c; M] is one block, ``slice_A``; a mixed group's E_p is
        I, its A rows masked per simulation), -L_v J_cr (the virtual rates from the robot ones), the
        robot rows of J_c^T M_f where M_f (3k, 3k) is given and, if `square` (one choice) and there are
        as many essential motions as allowable degrees of freedom, K = [W^T J_cr; M_r] (n_robot,
        n_robot): F_p = N B^-1 M does not depend on the metric there (the controller's fast form)."""
        kin, n, nr, k3 = self.kin, self.n, self.nr, self.k3
        L = np.vstack((kin.L, kin.b))  # the last row: the constant part
        J_t = L[:, kin._slices[1]].reshape(-1, 3, n)
        J_c = L[:, kin._slices[5]].reshape(-1, k3, n)
        blocks, at = [L], L.shape[1]
        found = {"slice_A": None, "slice_JM": None, "slice_LJ": None, "slice_K": None, "m": self.W.shape[1]}

        def append(block: np.ndarray) -> slice:
            nonlocal at
            blocks.append(block.reshape(len(L), -1))
            at += blocks[-1].shape[1]
            return slice(at - blocks[-1].shape[1], at)

        append(E_p.T @ J_t)
        found["slice_A"] = slice(kin.J_c_start, kin.J_c_start + (k3 + E_p.shape[1]) * n)
        if M_f is not None:
            found["slice_JM"] = append(J_c.transpose(0, 2, 1)[:, :nr] @ M_f)
        if self.L_v is not None:
            found["slice_LJ"] = append(-self.L_v @ J_c[:, :, :nr])
        if square and found["m"] + E_p.shape[1] == nr:
            found["slice_K"] = append(np.concatenate((self.W.T @ J_c[:, :, :nr], (E_p.T @ J_t)[:, :, :nr]),
                                                     axis=1))
        full = np.hstack(blocks)
        found["L"], found["b"] = full[:-1], full[-1]
        return found

    def _prepare_members(self, controllers: list[Controller], M_fs: list[np.ndarray | None]) -> None:
        """The per-simulation figures and arrays (``members``, (B, ...)) of the essential variables.

        Figures: alpha (the row's number of essential errors), own_errors (the columns of them that
        are a simulation's own, in its order, or None: all of them), E_f_all (B, 3k, beta) and
        target_norms, for the histories; hold_any and hold_all: whether some or every member holds the
        arbitrary allowable directions (fewer essential motions than allowable degrees of freedom,
        west_asada and no_force). A mixed group's arrays: hold (B, 1) and free (B,) (its negation),
        axes D (B, u), keep_A (B, 3k + u, 1) and pad_A (A's own rows and its padding), E_fT (B, beta,
        3k), V (B, m, beta), pad_f, and M_fT (B, 3k, 3k) (M_f^T) where every member has a constant
        force filter.
        """
        B, k3 = len(controllers), self.k3
        if not self.mixed:
            self.alpha, self.own_errors = self.E_p.shape[1], [None] * B
            self.E_f_all = np.broadcast_to(self.E_f, (B, *self.E_f.shape))
            self.target_norms = [float(np.linalg.norm(self.E_f.T @ self.f_target))] * B
            self.hold_all = self.hold_any = (self.mode in ("west_asada", "no_force")
                                             and self.alpha < controllers[0].n_allowable)
            self.members = {}
            return
        E_fs = [d.E_f for d in controllers]
        self.E_f_all = _stack(E_fs, k3, max(E.shape[1] for E in E_fs))
        self.target_norms = [float(np.linalg.norm(E.T @ self.f_target)) for E in E_fs]
        hold = np.array([self.mode in ("west_asada", "no_force") and d.E_p.shape[1] < d.n_allowable
                         for d in controllers])
        self.hold_any, self.hold_all = bool(hold.any()), bool(hold.all())
        members = {"hold": hold[:, None], "free": ~hold}
        at = {axis: i for i, axis in enumerate(self.union.tolist())}
        axes = [[at[a] for a in d.essential_axes] for d in controllers]  # positions in the union
        self.alpha = len(self.union)  # the row's essential errors: D * error on the union's axes
        self.own_errors = [None if a == list(range(self.alpha)) else a for a in axes]
        D = _mask(axes, self.alpha)
        keep = np.concatenate((np.ones((B, k3)), D), axis=1)
        members.update(axes=D, keep_A=keep[:, :, None], pad_A=_padding(keep))
        betas = [E.shape[1] for E in E_fs]
        members.update(E_fT=self.E_f_all.transpose(0, 2, 1).copy(), V=self.W.T @ self.E_f_all,
                       pad_f=_padding(_mask([list(range(b)) for b in betas], self.E_f_all.shape[2])))
        if all(M_f is not None for M_f in M_fs):
            members["M_fT"] = np.array([M_f.T for M_f in M_fs])
        self.members = members

    def _prefix(self, b: int) -> dict:
        """The state and per-simulation arrays of simulations 0..b-1 (views)."""
        st = {name: a[:b] for name, a in self.state.items()}
        for name, value in self.members.items():
            st[name] = tuple(a[:b] for a in value) if isinstance(value, tuple) else value[:b]
        return st

    # ------------------------------------------------------------------------ state in and out
    def _load(self, i: int) -> None:
        sim, st = self.sims[i], self.state
        c = sim._controller
        st["theta_d"][i] = c._theta_d
        st["integral"][i] = c._integral
        st["applied"][i] = c._applied
        st["offset"][i] = c._offset
        st["x0"][i] = c._x0 if c._x0 is not None else np.nan
        st["first"][i] = c._first
        st["steps"][i] = sim._steps

    def _write_back(self, i: int) -> None:
        c, st = self.sims[i]._controller, self.state
        c._theta_d = st["theta_d"][i].tolist()
        c._integral = st["integral"][i].tolist()
        c._applied = st["applied"][i].tolist()
        x0 = st["x0"][i]
        c._x0 = None if np.isnan(x0[0]) else x0.tolist()
        c._first = bool(st["first"][i])

    def _flush(self, ids: list[int], stop: int, last: bool) -> None:
        """Put the buffered rows start..stop-1 of simulations `ids` into their histories and running
        figures, as Simulation.step keeps them (one set of reductions for those with equal starts).

        last: this ends their counts, so each one's latest record is built as Simulation.step leaves it.
        """
        by_start: dict[int, list[int]] = {}
        for i in ids:
            by_start.setdefault(self.start[i], []).append(i)
            self.start[i] = stop
        for start, group in by_start.items():
            if stop > start:
                self._reduce(group, self.rows[start:stop][:, group], last)

    def _reduce(self, ids: list[int], R: np.ndarray, last: bool) -> None:
        """The running figures and kept records of simulations `ids` from their rows R (T, len(ids), L)."""
        n, k3, alpha, w = self.n, self.k3, self.alpha, self.width
        sims = [self.sims[i] for i in ids]
        T = R.shape[0]
        R[:, :, 0] *= self.dt  # the step index -> t = steps dt, as Simulation.step has it
        t = R[:, :, 0]
        e2 = R[:, :, w - n - alpha:w - n] ** 2
        sq_axes = e2.sum(axis=0)
        contact = R[:, :, w] > 0.5
        lost = (T - contact.sum(axis=0)).tolist()
        first_lost = np.argmin(contact, axis=0)
        saturated = R[:, :, w + 1]
        n_saturated = np.count_nonzero(saturated, axis=0).tolist()
        violation = R[:, :, w + 2].max(axis=0).tolist() if k3 else None
        steps0 = np.array([sim._steps for sim in sims])
        after = steps0 + 1 + np.arange(T)[:, None]  # (T, nb): each step's count after it
        force = (t >= self.settle) & (after > 1)
        n_force = force.sum(axis=0).tolist()
        fe = None
        if self.E_f_all.shape[2] and force.any():  # padded columns of E_f: zero errors, no change
            f = 1 + 2 * n
            error = R[:, :, f:f + k3] - R[:, :, f + k3:f + 2 * k3]
            fe = (error[:, :, None, :] @ self.E_f_all[ids])[:, :, 0]
            sq_force = np.where(force, (fe * fe).sum(axis=2), 0.0).sum(axis=0).tolist()
            worst = np.where(force, np.abs(fe).max(axis=2), 0.0).max(axis=0).tolist()
        kept = (after - 1) % np.array([sim.record_every for sim in sims]) == 0
        values = R[:, :, :w]
        errors = w - n - alpha  # the first essential error column
        for j, sim in enumerate(sims):
            own = self.own_errors[ids[j]]  # None: every column is its own, in its order
            acc = sim._acc
            acc["sq_err"] += float(sq_axes[j].sum())  # the others' columns are zero
            mine = sq_axes[j] if own is None else sq_axes[j, own]
            acc["sq_err_axes"][:] = [a + v for a, v in zip(acc["sq_err_axes"], mine.tolist())]
            if lost[j]:
                acc["no_contact"] += lost[j]
                if acc["lost_at"] is None:
                    acc["lost_at"] = float(t[first_lost[j], j])
            acc["saturated"] += n_saturated[j]
            if violation is not None:
                acc["violation"] = max(acc["violation"], violation[j])
            if fe is not None:
                acc["sq_force"] += sq_force[j]
                acc["max_force"] = max(acc["max_force"], worst[j])
                if self.target_norms[ids[j]] > 0:
                    acc["max_rel"] = max(acc["max_rel"], worst[j] / self.target_norms[ids[j]])
            acc["n_force"] += n_force[j]
            acc["n"] += T
            records = sim._records
            rows = np.flatnonzero(kept[:, j]).tolist()
            mine = values[:, j]
            if own is not None:  # its own essential errors, in its order, where the row has every axis
                mine = np.concatenate((mine[:, :errors], mine[:, [errors + a for a in own]],
                                       mine[:, errors + alpha:]), axis=1)
            for r in rows:
                records.append((*mine[r].tolist(), bool(contact[r, j]), self._names(saturated[r, j])))
            sim._steps += T
            sim._q = values[-1, j, 1:1 + n].tolist()
            if last:
                if rows and rows[-1] == T - 1:
                    record = records[-1] = _record_of(records[-1], sim._layout)
                else:
                    record = _record_of((*mine[-1].tolist(), bool(contact[-1, j]),
                                         self._names(saturated[-1, j])), sim._layout)
                sim._latest = record

    def _names(self, bits: float) -> tuple[str, ...]:
        """The names of the joints whose torque was clipped, from a row's saturation bits."""
        if not bits:
            return ()
        b = int(bits)
        return tuple(name for j, name in enumerate(self.names) if b >> j & 1)

    # ------------------------------------------------------------------------------------ run
    def run(self, results: list, members: list[int]) -> None:
        """Step every simulation its count; put each one's last record (or exception) in results."""
        B = len(self.sims)
        b, done = B, 0
        self.rows = np.empty((min(_CHUNK, self.counts[0]), B, self.width + 3))
        self._share_plants()
        # A row past a guard is computed, then stepped alone.
        with np.errstate(all="ignore"), self._synced():
            while b:
                s = done % _CHUNK
                if s == 0 and done:
                    self._flush([i for i in range(b) if self.alive[i]], _CHUNK, last=False)
                    self.start[:b] = [0] * b
                self._lockstep(b, s)
                done += 1
                finished = []
                while b and self.counts[b - 1] <= done:
                    b -= 1
                    finished.append(b)
                if finished:
                    self._finish(finished, s + 1, results, members)

    # ------------------------------------------------------------------ shared chipmunk spaces
    def _share_plants(self) -> None:
        """Put the plants that step the whole run (the group's largest count) and can share one space
        into shared spaces (up to CAPACITY each), reusing the spaces they are already in; the others
        step in their own."""
        self._hosts: list = []
        self._hosted: list[tuple] = []  # (shared space, the group rows of its members)
        self._loose = list(range(len(self.sims)))  # rows whose plants step in their own spaces
        self._whole = None  # the shared space that holds every row in order, if one does
        plants = [sim._plant for sim in self.sims]
        rows = [i for i, p in enumerate(plants)
                if self.counts[i] == self.counts[0] and shared_space.can_share(p)]
        if len(rows) < SHARE_FROM:
            return
        for start in range(0, len(rows), shared_space.CAPACITY):
            chunk = [plants[i] for i in rows[start:start + shared_space.CAPACITY]]
            host = chunk[0]._host
            if (host is not None and host not in self._hosts and len(host.plants) == len(chunk)
                    and all(a is b for a, b in zip(chunk, host.plants))):  # as the last frame left them
                self._hosts.append(host)
                continue
            known = Counter(p._host for p in chunk if p._host is not None and p._host not in self._hosts)
            host = next((h for h, _ in known.most_common() if h.accepts(chunk[0])), None)
            if host is None:
                host = shared_space.SharedSpace(chunk[0])
            host.bind([p for p in chunk if host.accepts(p)])
            self._hosts.append(host)
        self._index_shared()

    def _index_shared(self) -> None:
        """The group rows of each shared space's members (after a plant left one)."""
        row = {id(sim._plant): i for i, sim in enumerate(self.sims)}
        self._hosted = [(h, np.array([row[id(p)] for p in h.plants], dtype=np.intp))
                        for h in self._hosts if h.plants]
        hosted = {i for _, rows in self._hosted for i in rows.tolist()}
        self._loose = [i for i in range(len(self.sims)) if i not in hosted]
        self._versions = [h.version for h, _ in self._hosted]
        whole = (len(self._hosted) == 1 and not self._loose
                 and np.array_equal(self._hosted[0][1], np.arange(len(self.sims))))
        self._whole = self._hosted[0][0] if whole else None

    @contextmanager
    def _synced(self):
        """At the end of the run, the shared spaces' members get their state (Plant.read_state)."""
        try:
            yield
        finally:
            for host, _ in self._hosted:
                host.sync()

    def _read_shared(self, b: int, plants: list, alive: np.ndarray) -> tuple[np.ndarray, list]:
        """The rows (theta, theta_dot, wrench, in_contact) of simulations 0..b-1 and the loose ones'
        state lists, where some plants step in shared spaces."""
        if [h.version for h, _ in self._hosted] != self._versions:
            self._index_shared()
        if self._whole is not None:
            return self._whole.raw, []
        raw = np.empty((b, self.raw_width))
        states = [None] * b
        for host, rows in self._hosted:
            raw[rows] = host.raw
        for i in self._loose:
            if i >= b:
                break
            p = plants[i]
            if alive[i]:
                states[i] = th, thd = p.read_state()
                raw[i] = th + thd + p._wrench + [p.in_contact]
            else:
                raw[i] = self._stand_in()
        return raw, states

    def _stand_in(self) -> list:
        """The row of a failed plant, which is not read again: any finite state stands in."""
        return self.state["theta_d"][0, :self.nr].tolist() + [0.0] * (self.nr + self.k3) + [True]

    def _step_shared(self, plants: list, tau: np.ndarray, ok: np.ndarray, s: int) -> None:
        """Step the shared spaces' members; one whose row is not ok leaves its space first (it steps
        alone, or not at all)."""
        left = [i for _, rows in self._hosted for i in rows[~ok[rows]].tolist()]
        for i in left:
            plants[i]._leave_host()
        if left:
            self._index_shared()
        for host, rows in self._hosted:
            try:
                host.step(tau if host is self._whole else tau[rows])
            except Exception as exc:  # noqa: BLE001 - these fail, the others go on
                for i in rows.tolist():
                    ok[i] = False
                    self._fail(i, s, exc)

    def _finish(self, ids: list[int], stop: int, results: list, members: list[int]) -> None:
        """Hand simulations `ids` back (state, history, figures) at the end of their counts."""
        live = [i for i in ids if self.alive[i]]
        for i in live:
            self._write_back(i)
        self._flush(live, stop, last=True)
        for i in ids:
            sim = self.sims[i]
            if self.alive[i] and self.counts[i] > 1:
                sim._pending = True
            results[members[self.order[i]]] = sim._latest if self.alive[i] else self.failures[i]

    def _lockstep(self, b: int, s: int) -> None:
        """Control step s (row s of the buffer) of simulations 0..b-1, each plant its own step."""
        if self._views[0] != b:  # the prefix of simulations still stepping
            self._views = (b, self.sims[:b], [sim._plant for sim in self.sims[:b]], self._prefix(b))
        _, sims, plants, st = self._views
        nr, alive = self.nr, self.alive[:b]
        everyone = alive.all()
        if self._hosted:
            raw, states = self._read_shared(b, plants, alive)
        elif everyone:
            states = [p.read_state() for p in plants]
            raw = np.fromiter(chain.from_iterable(th + thd + p._wrench + [p.in_contact]
                                                  for (th, thd), p in zip(states, plants)),
                              float, b * self.raw_width).reshape(b, self.raw_width)
        else:
            states = [p.read_state() if a else None for p, a in zip(plants, alive)]
            raw = np.array([state[0] + state[1] + p._wrench + [p.in_contact] if a else self._stand_in()
                            for state, p, a in zip(states, plants, alive)])
        new, ok, tau = self._control(st, raw, self.rows[s, :b])
        if not everyone:
            ok &= alive
        self._step_plants(plants, tau, states, ok, s)
        self.fresh = False  # every row of this step was a first one or stepped alone
        if ok.all():
            for name, value in new.items():
                st[name][...] = value
            if self.dragging:
                self.dragging = bool((self.state["offset"] != self.state["applied"]).any())
            return
        for name, value in new.items():
            st[name][ok] = value[ok] if np.ndim(value) else value
        for i in np.flatnonzero(~ok & alive):  # past a guard: this step alone
            self._write_back(i)
            self._flush([i], s, last=False)
            try:
                sims[i]._step_alone(1)
            except Exception as exc:  # noqa: BLE001
                self.alive[i] = False
                self.failures[i] = exc
                continue
            self._load(i)
            self.start[i] = s + 1
        self.dragging = bool((self.state["offset"] != self.state["applied"]).any())

    def _step_plants(self, plants: list, tau: np.ndarray, states: list, ok: np.ndarray, s: int) -> None:
        """Step each plant whose row is ok; one that raises is taken out (ok False) and the rest go on."""
        if self._hosted:
            self._step_shared(plants, tau, ok, s)
            rows = [i for i in self._loose if i < len(plants) and ok[i]]
        else:
            rows = np.flatnonzero(ok).tolist()
        torques = tau.tolist()
        for i in rows:
            try:
                plants[i].step_values(torques[i], *states[i])
            except Exception as exc:  # noqa: BLE001 - this one fails, the others go on
                ok[i] = False
                self._fail(i, s, exc)

    def _fail(self, i: int, s: int, exc: Exception) -> None:
        """Take simulation i out of the lock-step at step s; its result is the exception."""
        self._write_back(i)  # the state before the failing step
        self._flush([i], s, last=False)
        self.alive[i] = False
        self.failures[i] = exc
        self.sims[i]._plant._leave_host()

    # ---------------------------------------------------------------------------- the controller
    def _control(self, st: dict, raw: np.ndarray, row: np.ndarray) -> tuple[dict, np.ndarray, np.ndarray]:
        """One controller step of B simulations: (the new state, ok (B,), torques (B, n_robot) [N m]).

        st: the state and per-simulation arrays (B, ...) (:meth:`_prefix`); raw (B, raw_width): the
        plants' readings, theta, theta_dot (n_robot each) [rad, rad/s], f_m (3k) the wrench sensor
        (robot on environment) and in_contact, 1.0 or 0.0. Fills row (B, width + 3): the record's
        numbers (t as the step index), then contact, saturation bits, closure violation. ok is False
        where a guard failed (that simulation's step runs alone instead).
        """
        if self._whole_step is not None:
            return self._compiled_control(st, raw, row)
        nr = self.nr
        theta, theta_dot, f_m, in_contact = raw[:, :nr], raw[:, nr:2 * nr], raw[:, 2 * nr:-1], raw[:, -1:]
        self.everyone_in_contact = bool(in_contact.all())
        z = self.kin.features(theta)
        out = z @ self.L + self.b
        q, pose, J_t, J_c, violation, gravity = self.kin.unpack(theta, out, z)
        qd = self._rates(out, theta_dot)
        new = {"steps": st["steps"] + 1}
        target, error_pose, v_r = self._target(st, pose, new)
        if self.fast_motion and self._compiled is not None:
            theta_d, tau, ok = self._compiled_motion(st, out, q, qd, raw, v_r, error_pose)
        elif self.fast_motion:
            theta_d, tau, ok = self._essential_motion(st, out, q, qd, theta, theta_dot, J_t, v_r, error_pose,
                                                      in_contact)
        else:
            theta_d, tau, ok = self._motion(st, out, q, qd, J_t, J_c, v_r, error_pose, in_contact)
        new["theta_d"] = theta_d
        if self.mode != "no_force":
            tau_f, good = self._force_loop(st, out, J_t, J_c, f_m, in_contact, new)
            tau = tau + tau_f
            ok &= good
        tau = tau + gravity
        B = len(q)
        bits = self.no_bits[:B]
        if not (np.abs(tau) <= self.lowest_limit).all():  # else no joint can be at its limit (NaN: clip)
            limits = self.limits[:self.nr]
            clipped = np.clip(tau, -limits, limits)
            bits = ((clipped != tau) @ self.pow2[:self.nr])[:, None]
            tau = clipped
        np.concatenate((st["steps"][:, None], q, qd, f_m, self.f_targets[:B], pose, target,
                        self._essential(st, error_pose), tau, self.zeros_v[:B], in_contact, bits,
                        violation[:, None] if violation is not None else self.no_bits[:B]), axis=1, out=row)
        return new, ok, tau

    def _compiled_constants(self) -> tuple | None:
        """The compiled whole step's constant arguments (``_lockstep.control``), or None where it does
        not cover this group: no compiled loops, a mode with no closed form (or a moving feature), a
        kinematics whose q is not (theta, slides, pivot angles) in that order (prismatic joints), a force
        filter that is not constant, or matrices past the loop's size."""
        kin, n, nr, k3, u = self.kin, self.n, self.nr, self.k3, self._u
        force = (0 if self.mode == "no_force" else 1 if self.slice_JM is not None  # J_c^T M_f in the map
                 else 2 if "M_fT" in self.members else None)  # M_f per simulation; None: not constant
        if (self._compiled is None or not self.fast_motion or force is None or not kin._in_order
                or kin.prismatic.any() or not (self.virtual_in_order or n == nr)
                or (self.slice_LJ is not None) != (n > nr) or kin._slices[5].start != self.slice_A.start
                or max(n, k3 + u) > 16 or kin.P - nr > 36 or k3 % 3):
            return None
        s_ee, _, s_g, s_slide, s_res, _ = kin._slices
        k = k3 // 3
        free = np.asarray(kin._unpivoted if k else [], dtype=np.int64)
        buffers = (np.ascontiguousarray(self.path),
                   np.ascontiguousarray(self.E_p if not self.mixed else np.empty(0)),
                   np.asarray(self.union if self.mixed else [], dtype=np.int64),
                   np.ascontiguousarray(self.f_target, dtype=float),
                   np.ascontiguousarray(self.limits[:nr], dtype=float), free)
        ints = (n, nr, k3, u, self.L.shape[1], self.L.shape[0], self.raw_width, kin.P, len(kin.pivots),
                s_slide.stop - s_slide.start, 2 * k + len(free), self.slice_A.start,
                -1 if self.slice_K is None else self.slice_K.start,
                -1 if self.slice_LJ is None else self.slice_LJ.start, self._t0, self.m, s_ee.start, s_g.start,
                s_slide.start, s_res.start, -1 if self.slice_JM is None else self.slice_JM.start, len(self.path),
                force)
        return buffers, ints, force

    def _compiled_control(self, st: dict, raw: np.ndarray, row: np.ndarray) -> tuple[dict, np.ndarray, np.ndarray]:
        """:meth:`_control` from the affine map on, compiled (``_lockstep.control``: the same steps one
        simulation at a time)."""
        (path, E_p, union, f_target, limits, free), ints, force = self._whole_step
        hold_mode = self._hold_mode
        B, n, nr, k3 = len(raw), self.n, self.nr, self.k3
        self.everyone_in_contact = bool(raw[:, -1].all())
        z = self.kin.features(raw[:, :nr])
        out = z @ self.L + self.b
        theta_d, integral, applied, x0 = np.empty((B, n)), np.empty((B, k3)), np.empty((B, 3)), np.empty((B, 3))
        tau, ok = np.empty((B, nr)), np.empty(B, dtype=bool)
        empty, mixed = self._empty, self.mixed
        self._compiled.control(
            out, z, raw, st["theta_d"], st["integral"], st["applied"], st["offset"], st["x0"], st["first"],
            st["steps"], st["keep_A"] if mixed else empty, st["axes"] if mixed else empty,
            st["hold"] if hold_mode == 2 else empty, st["M_fT"] if force == 2 else empty, path, E_p, union,
            f_target, limits, free, theta_d, integral, applied, x0, tau, ok, row, B, *ints, self.fresh,
            self.dragging, hold_mode, self.everyone_in_contact, row.shape[1], self.dt, *self.gains, self.k_a,
            self.d_a, control.FAST_COND_LIMIT, *self.offset_follow)
        new = {"steps": st["steps"] + 1, "theta_d": theta_d}
        if self.fresh:
            new["x0"], new["first"] = x0, False
        if self.dragging:
            new["applied"] = applied
        if self.mode != "no_force":
            new["integral"] = integral
        return new, ok, tau

    def _rates(self, out: np.ndarray, theta_dot: np.ndarray) -> np.ndarray:
        """qd (B, n): the robot rates and the virtual ones from J_c qd = 0 (least squares, -L_v J_cr)."""
        B, n, nr = len(theta_dot), self.n, self.nr
        if self.slice_LJ is None:
            return np.concatenate((theta_dot, np.zeros((B, n - nr))), axis=1) if n > nr else theta_dot
        qd_v = _mv(out[:, self.slice_LJ].reshape(B, -1, nr), theta_dot)
        if self.virtual_in_order:
            return np.concatenate((theta_dot, qd_v), axis=1)
        qd = np.zeros((B, n))
        qd[:, :nr] = theta_dot
        qd[:, self.virtual_cols] = qd_v
        return qd

    def _target(self, st: dict, pose: np.ndarray, new: dict):
        """The target pose (B, 3), the error to it (B, 3) (angle wrapped) and the reference twist v_r
        (B, 3): start pose x0, the task path at this step and the target offset followed as the
        controller's OFFSET_* say (its new value and x0 at a first step go into `new`)."""
        dt = self.dt
        x0 = st["x0"]
        if self.fresh:  # a first step: x0 from the measured pose
            x0 = new["x0"] = np.where(np.isnan(x0[:, :1]), pose, x0)
            new["first"] = False
        path = self.path[np.minimum(st["steps"], len(self.path) - 1)]
        disp, v_r = path[:, 0], path[:, 1]
        applied = st["applied"]
        if self.dragging:  # a target offset still being followed (Controller.OFFSET_RATE, ...)
            lim, gain, snap = self.offset_follow
            d = st["offset"] - applied
            step = np.where(np.abs(d) <= snap, d, np.clip(gain * d, -lim, lim))
            applied = new["applied"] = applied + step
            v_r = v_r + step / dt
        target = x0 + disp + applied
        error_pose = target - pose
        error_pose[:, 2] = np.arctan2(np.sin(error_pose[:, 2]), np.cos(error_pose[:, 2]))
        return target, error_pose, v_r

    def _essential_motion(self, st, out, q, qd, theta, theta_dot, J_t, v_r, error_pose, in_contact):
        """theta_d (B, n), the motion torques (B, n_robot) and ok, with F_p of eq. (29) (west_asada,
        no_force).

        With A = [J_c; M], M = E_p^T J_t (zero on the virtual joints): F_p = H M, H = A^T (A A^T)^-1 [0; I]
        (for a square choice, H = K^-1 [0; I] on the robot rows and -L_v J_cr H on the virtual ones), and
        M H = I, so theta_d <- (q + H M (theta_d - q)) + H E_p^T v_r dt and
        tau = H (K_p M (theta_d - q) + K_d (E_p^T v_r - M qd)), rounded as the reference path rounds them
        (K_p amplifies one ulp of theta_d); plus the loose hold (I - F_p) P = I - A^T (A A^T)^-1 A.
        A mixed group's padded rows of M are zero (see the class docstring). Off contact (in_contact
        (B, 1) 0.0) the feedback acts on every joint: K_p (theta_d - q) + K_d (theta_d' - qd).
        """
        kp, kd = self.gains[:2]
        B, nr, k3 = len(q), self.nr, self.k3
        A = self._A(st, out)
        M_r = A[:, k3:, :nr]
        e_v = self._essential(st, v_r)
        d = (st["theta_d"][:, :nr] - theta)[..., None]
        u = M_r @ np.concatenate((d, theta_dot[..., None]), axis=2)  # M (theta_d - q), M qd
        x = np.concatenate((u[:, :, :1], e_v[..., None]), axis=2)
        if self.slice_K is not None:  # square: no arbitrary directions
            K_inv, ok = _inverse_square(out[:, self.slice_K].reshape(B, nr, nr))
            H_r = K_inv[:, :, self.m:]
            y = H_r @ x
            if self.slice_LJ is not None:
                y = np.concatenate((y, out[:, self.slice_LJ].reshape(B, -1, nr) @ y), axis=1)
        else:
            A_T = A.transpose(0, 2, 1)
            Gamma_inv, ok = _inverse(A @ A_T, st.get("pad_A"))
            H = A_T @ Gamma_inv[:, :, k3:]
            H_r = H[:, :nr]
            y = H @ x
        theta_d = (q + y[:, :, 0]) + y[:, :, 1] * self.dt  # the reference path's association
        tau = _mv(H_r, kp * _mv(M_r, theta_d[:, :nr] - theta) + kd * (e_v - u[:, :, 1]))
        if not self.everyone_in_contact:  # control's "Contact lost": no filter on the feedback
            feedback = kp * (theta_d[:, :nr] - theta) + kd * (y[:, :nr, 1] - theta_dot)
            tau = np.where(in_contact > 0.5, tau, feedback)
        if self.hold_any:  # the arbitrary allowable directions, held loosely near the task path
            J_tT = J_t.transpose(0, 2, 1)
            Gt_inv, good = _inverse(J_t @ J_tT)
            x = _mv(J_tT, _mv(Gt_inv, self.k_a * error_pose + self.d_a * v_r)) - self.d_a * qd
            tau, ok = self._held(st, tau, (x - _mv(A_T, _mv(Gamma_inv, _mv(A, x))))[:, :nr], ok, good)
        return theta_d, tau, ok

    def _compiled_motion(self, st, out, q, qd, raw, v_r, error_pose):
        """:meth:`_essential_motion`'s (theta_d, tau, ok) from the compiled loop (``hybridviz/sim/_lockstep.c``,
        the same arithmetic one simulation at a time)."""
        B, n, nr = len(q), self.n, self.nr
        theta_d, tau, ok = np.empty((B, n)), np.empty((B, nr)), np.empty(B, dtype=bool)
        hold = st["hold"] if self._hold_mode == 2 else self._empty
        self._compiled.essential_motion(
            out, st["keep_A"] if self.mixed else self._empty, st["theta_d"], raw, np.ascontiguousarray(q),
            np.ascontiguousarray(qd), np.ascontiguousarray(self._essential(st, v_r)), error_pose,
            np.ascontiguousarray(v_r), hold, theta_d, tau, ok, B, n, nr, self.k3, self._u, out.shape[1],
            raw.shape[1], self.slice_A.start, -1 if self.slice_K is None else self.slice_K.start,
            -1 if self.slice_K is None or self.slice_LJ is None else self.slice_LJ.start, self._t0,
            self.m, self.dt, *self.gains[:2], self.k_a, self.d_a, control.FAST_COND_LIMIT,
            self.everyone_in_contact, self._hold_mode)
        return theta_d, tau, ok

    def _A(self, st: dict, out: np.ndarray) -> np.ndarray:
        """A = [J_c; M] (B, 3k + alpha, n) from the affine map's output: M = E_p^T J_t, or a mixed
        group's D J_t (rows of the axes a simulation does not hold essential zeroed)."""
        A = out[:, self.slice_A].reshape(len(out), -1, self.n)
        return A * st["keep_A"] if self.mixed else A

    def _essential(self, st: dict, x: np.ndarray) -> np.ndarray:
        """E_p^T x of task-frame vectors x (B, 3): (B, alpha); a mixed group's D * x on its axes."""
        return x[:, self.union] * st["axes"] if self.mixed else x @ self.E_p

    def _held(self, st, tau, term, ok, good):
        """(tau + term, ok & good) for the simulations that hold their arbitrary directions (st["hold"]);
        the others keep tau and ok exactly (selected, not multiplied: a term that is not finite there
        changes nothing)."""
        if self.hold_all:
            return tau + term, ok & good
        return np.where(st["hold"], tau + term, tau), ok & (good | st["free"])

    def _force_loop(self, st, out, J_t, J_c, f_m, in_contact, new):
        """The force loop's torques (B, n_robot) and ok: F_f [f_c + K_f e + K_i int e dt] with the first
        step's reading the target and the integral frozen off contact (its new value into `new`)."""
        dt, kf, ki = self.dt, self.gains[2], self.gains[3]
        f_target = self.f_target
        error = f_target - f_m
        if self.fresh and st["first"].any():  # no reading yet: start from the target
            error[st["first"]] = 0.0
        integral = st["integral"]
        if self.everyone_in_contact:
            integral = integral + error * dt
        else:
            integral = np.where(in_contact > 0.5, integral + error * dt, integral)
        new["integral"] = integral
        wrench = f_target + kf * error + ki * integral
        if self.mode == "selection":  # J_t^T S w, whatever F_f is (on the peg with y essential they agree)
            return self._force(st, J_t, J_c, wrench)
        if self.slice_JM is not None:  # F_f J_c^T w = J_c^T M_f w
            return _mv(out[:, self.slice_JM].reshape(len(f_m), self.nr, -1), wrench), True
        if "M_fT" in st:  # a mixed group whose members all have a constant one: (M_f w)^T J_cr
            return (wrench[:, None] @ st["M_fT"] @ J_c[:, :, :self.nr])[:, 0], True
        return self._force(st, J_t, J_c, wrench)

    def _motion(self, st, out, q, qd, J_t, J_c, v_r, error_pose, in_contact):
        """theta_d, the robot joints' motion torques and ok, for the modes with no closed form above
        (p_ap, selection, and west_asada/no_force with a moving feature); off contact (in_contact
        (B, 1) 0.0) the feedback acts on every joint."""
        kp, kd, dt, mode = *self.gains[:2], self.dt, self.mode
        J_cT, J_tT = J_c.transpose(0, 2, 1), J_t.transpose(0, 2, 1)
        G_inv, ok = _inverse(J_c @ J_cT)
        Gt_inv, good = _inverse(J_t @ J_tT)
        ok &= good
        J_t_pinv = J_tT @ Gt_inv  # (B, n, 3)
        if mode == "p_ap":
            def F(x):
                return x - _mv(J_cT, _mv(G_inv, _mv(J_c, x)))
        elif mode == "selection":  # F = J_t^+ (I - S) J_t
            def F(x):
                return _mv(J_t_pinv, _mv(J_t, x) @ self.I_minus_S.T)
        else:
            A = self._A(st, out)
            A_T = A.transpose(0, 2, 1)
            Gamma_inv, good = _inverse(A @ A_T, st.get("pad_A"))
            ok &= good
            H = A_T @ Gamma_inv[:, :, self.k3:]
            M = A[:, self.k3:]

            def F(x):
                return _mv(H, _mv(M, x))
        theta_d_dot = F(_mv(J_t_pinv, v_r))
        if self.v_c is not None:
            theta_d_dot = theta_d_dot + _mv(J_cT, G_inv @ self.v_c)
        theta_d = (q + F(st["theta_d"] - q)) + theta_d_dot * dt
        feedback = kp * (theta_d - q) + kd * (theta_d_dot - qd)
        tau = F(feedback)
        if not self.everyone_in_contact:  # control's "Contact lost": no filter on the feedback
            tau = np.where(in_contact > 0.5, tau, feedback)
        if self.hold_any:
            x = _mv(J_t_pinv, self.k_a * error_pose + self.d_a * v_r) - self.d_a * qd
            tau, ok = self._held(st, tau, x - _mv(A_T, _mv(Gamma_inv, _mv(A, x))), ok, True)
        return theta_d, tau[:, :self.nr], ok

    def _force(self, st, J_t, J_c, wrench):
        """The robot joints' force-loop torques and ok, where the force filter is not constant."""
        if self.mode == "selection":  # force_map = J_t^T S
            return _mv(J_t.transpose(0, 2, 1), wrench @ self.S_sel.T)[:, :self.nr], True
        # F_f J_c^T w = J_c^T W Z (V^T Z)^-1 E_f^T w, Z = (W^T G W)^-1 V, eq. (30); V (B, m, beta)
        J_cT = J_c.transpose(0, 2, 1)
        U_inv, ok = _inverse(self.W.T @ (J_c @ J_cT) @ self.W)
        if self.mixed:  # per simulation, padded
            V = st["V"]
            Z = U_inv @ V
            Sf_inv, good = _inverse(V.transpose(0, 2, 1) @ Z, st["pad_f"])
            e_f = _mv(st["E_fT"], wrench)
        else:
            Z = U_inv @ self.V
            Sf_inv, good = _inverse(self.V.T @ Z)
            e_f = wrench @ self.E_f
        return _mv(J_cT, _mv(Z, _mv(Sf_inv, e_f)) @ self.W.T)[:, :self.nr], ok & good

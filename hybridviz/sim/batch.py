"""Step many simulations together: the controller of Figure 7 compiled, one call a step for a group.

:func:`step_many` advances each simulation by its own number of control steps with the same result, to
rounding, as ``Simulation.step`` on each, and isolates a simulation whose step raises; one simulation
(B = 1) is a group of one. The closed forms, the padding of mixed essential choices, the guards and the
compiled step (``_lockstep.Stepper``): docs/design.md ("The lock-step").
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
        group_sims, group_counts = [sims[i] for i in members], [int(counts[i]) for i in members]
        group = _cached(group_sims, group_counts)
        if group is None:
            try:
                group = _Group(group_sims, group_counts)
            except ValueError:  # the compiled step refuses the group's dimensions: each takes its own step
                for i in members:
                    results[i] = _step_one(sims[i], counts[i])
                continue
            for sim in group_sims:
                sim._group = group
        group.run(results, members)
    return results


def _sources(sim: Simulation) -> tuple:
    """What a simulation's part of a group is built from, compared by identity (:func:`_cached`): the
    scene, mechanism, plant and controller (``reset`` replaces the last two), the controller's mode,
    settings and essential directions (``set_mode``, ``set_settings``), its gains, limits, task and any
    filters put in its place, and ``fast``. Its state (reference, force integral, offsets, steps) is
    not here: a group loads it at the start of every call (``_Group.restart``)."""
    c = sim._controller
    return (sim.scene, sim.mechanism, sim._plant, c, c.mode, c.settings, c.E_p, c.E_f, c._I_minus_S,
            c._waypoints, c._force, c.limits, c.kp, c.kd, c.kf, c.ki, c.dt, c.__dict__.get("filters"), sim.fast)


def _cached(sims: list[Simulation], counts: list[int]) -> _Group | None:
    """The group an earlier call built for exactly these simulations, restarted for `counts`, or None
    where there is none or anything it was built from changed (:func:`_sources`).

    Each simulation keeps the last group it stepped in (``Simulation._group``): one simulation's own, or
    its class's, so a call builds no group (about 250-500 us: the constants, the Stepper and its
    buffers) while nothing changed. The group's rows go in the order of the call's counts (those still
    stepping are a prefix): a group of one choice of essential variables takes them in any order (its
    rows differ only in the state each call loads), a mixed group (per-row arrays) in its own only."""
    order = sorted(range(len(sims)), key=lambda i: -counts[i])
    group = getattr(sims[order[0]], "_group", None)
    if group is None or len(group.sims) != len(sims) or group.cond_limit != control.FAST_COND_LIMIT:
        return None
    row = {id(sim): j for j, sim in enumerate(group.sims)}
    rows = [row.get(id(sims[i]), -1) for i in order]
    if rows != list(range(len(sims))) and (group.mixed or sorted(rows) != list(range(len(sims)))):
        return None
    for j, i in zip(rows, order):
        sim = sims[i]
        if group.sims[j] is not sim or sim._group is not group or not all(
                a is b for a, b in zip(_sources(sim), group.sources[j])):
            return None
    if rows != list(range(len(sims))):  # one choice: the rows take the call's order
        group.sims, group.sources = [group.sims[j] for j in rows], [group.sources[j] for j in rows]
    group.restart(order, [counts[i] for i in order])
    return group


def _step_one(sim: Simulation, count: int) -> StepRecord | Exception:
    try:
        return sim._step_alone(count)
    except Exception as exc:  # noqa: BLE001 - the contract: one failing tab does not stop the others
        return exc


def alone_reason(sim: Simulation) -> str | None:
    """Why the lock-step leaves `sim` to its own ``Simulation.step``, in a few words, or None (it covers it).

    The lock-step is the compiled whole step (``hybridviz/sim/_lockstep.c``): without it, every simulation
    steps alone. It covers planar revolute robots with virtual slides and pivots, up to MAXD (24) joints
    and rows of A, in every mode (under selection it groups equal essential motions only: ``I - S``
    follows them), with fewer joints than task coordinates (J_t^+ from the joints that move the end
    effector), moving features (the slides and the residual drift with t, the feedforward filtered) and
    passive robot joints (W at each step). Left to the reference, each for its reason: an end effector
    moved by more joints than J_t's rank at the start (singular there: the reference keeps that rank all
    run), passive joints whose columns of J_c change rank with the configuration (W's width would
    change), more joints or rows than the compiled matrices hold.
    """
    controller = sim._controller
    why = ("the lock-step is not compiled" if compiled.lockstep is None else
           "the reference path (fast=False)" if not sim.fast else
           "its filters are overridden" if "filters" in controller.__dict__ else None)
    if why is None:
        kin = kinematics_of(sim.mechanism, controller)
        why = ("kinematics the lock-step does not batch" if kin is None else
               "kinematics the compiled step does not cover" if not _compiled_covers(kin) else
               "an end effector singular at the start" if (
                   controller.task_rank < 3 and len(kin.task_columns) != controller.task_rank) else
               "passive joints whose columns of J_c change rank" if (
                   (basis := _passive_basis(kin, controller)) is not None and not len(basis)) else None)
    return why


def _passive_basis(kin, controller: Controller) -> np.ndarray | None:
    """The passive columns of J_c the compiled step takes W (the wrenches that load no passive joint) from
    at each step, or None where the scene has none to take it from each step (no passive robot joint
    moves a contact: W is constant), or an empty array where they cannot be chosen once for all.

    A passive joint that moves no contact (its column zero by structure) loads no wrench; of the others,
    those that add to the rank of the ones before (virtual joints first) at the start, kept only if at
    random configurations too they stay independent and the rest stay in their span (a passive ankle at
    a surface contact repeats the pivot's column everywhere): W's width is then constant, and its span
    the reference's (``Controller.filters``: the null space of all the passive columns). Kept with the
    kinematics (one scene, one answer).
    """
    known = kin.constants.get("passive basis", False)
    if known is not False:
        return known
    n, nr = kin.n, kin.nr
    J_c_map = np.vstack((kin.L, kin.b))[:, kin._slices[-1]].reshape(-1, 3 * kin.k, n)
    loads = np.any(J_c_map != 0.0, axis=(0, 1)) & controller.passive
    basis = None
    if np.any(loads[:nr]):
        order = [j for j in range(nr, n) if loads[j]] + [j for j in range(nr) if loads[j]]
        theta = np.vstack((controller.mechanism.q_start[None, :nr],
                           np.random.default_rng(0).uniform(-math.pi, math.pi, (3, nr))))
        J_c = kin.evaluate(theta)[3]

        def rank(X: np.ndarray) -> int:
            sv = np.linalg.svd(X, compute_uv=False)
            return int(np.count_nonzero(sv > 1e-6 * max(sv[0], 1.0))) if len(sv) else 0

        kept: list[int] = []
        for j in order:
            if rank(J_c[0][:, kept + [j]]) == len(kept) + 1:
                kept.append(j)
        steady = all(rank(J[:, kept]) == len(kept) == rank(J[:, order]) for J in J_c)
        if not steady or len(kept) >= 3 * kin.k:
            basis = np.zeros(0, dtype=int)
        elif any(j < nr for j in kept):
            basis = np.array(kept, dtype=int)  # else the robot's columns repeat the virtual ones': W constant
    kin.constants["passive basis"] = basis
    return basis


def _compiled_covers(kin) -> bool:
    """Whether the compiled step covers the batched kinematics `kin`: no prismatic robot joint, and
    A = [J_c; E_p^T J_t] (3k + 3 rows), q and the angle columns within its matrices (``_lockstep.MAXD``)."""
    most = compiled.lockstep.MAXD
    return bool(not kin.prismatic.any() and max(kin.n, 3 * kin.k + 3) <= most and kin.P - kin.nr <= 2 * most + 4)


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
_CHUNK = 256  # steps kept in the row buffer before they go into the simulations' histories
_NO_FIGURES = np.array([0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
"""A simulation's running figures before its first step (``_lockstep.c``'s FIGURES: no step without contact,
none first lost, none saturated, no violation, no force error, no steps)."""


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
    while the group runs, stepped by the compiled step (``_lockstep.Stepper``, one call a step). Each
    step writes one row per simulation (the record's numbers, contact, saturation, closure violation)
    into a buffer and adds it to the simulation's running figures (``figures``, ``squared_errors``);
    :meth:`_flush` turns a simulation's rows into its history and its figures into its summary's, as
    ``Simulation.step`` keeps them, before a step it takes alone (``Simulation._step_alone(1)``), every
    ``_CHUNK`` steps and at the end of its count.

    Essential variables. Where every member has the same, what they fix is folded into the affine map
    (E_p^T J_t next to J_c, J_c^T M_f, the square K). A mixed group (essential motions along axes of
    the task frame, any mix of them) keeps per-simulation arrays instead (``members``):

    - motion: the essential rows padded to the union of the members' axes (``union``, U: those columns
      of I), ``M = D U^T J_t`` with D (B, u) the 0/1 mask of a simulation's own axes (F_p depends on
      the rows' span only, so their order does not matter), so ``A = [J_c; D U^T J_t]`` (3k + u rows;
      an axis nobody holds costs no row) has zero rows and ``A A^T`` zero rows and columns on the
      padding, which the compiled step fills with a decoupled identity block: ``(A A^T + I - D)^-1``
      is ``((A A^T)_own^-1, I)`` and the padded rows contribute exactly nothing (``H``'s padded columns
      are zero, ``D E_p^T v_r`` zero there); the row keeps ``D * error`` and each simulation's history
      its own axes in its own order;
    - force: E_f (3k, beta_i) padded with zero columns to the widest, ``V = W^T E_f`` (B, m, beta) and
      ``V^T Z`` padded as ``A A^T`` (``keep_f``); where every member's force filter is constant (no essential
      force, or a square V), the stack of M_f (B, 3k, 3k);
    - the hold of the arbitrary directions: selected per simulation (``hold``).

    The square K is a per-choice special case: a mixed group uses the Gram form for all its members.

    A group stays with its simulations for their next call (``Simulation._group``, :func:`_cached`): a
    call of the same simulations in the same order of counts, nothing it was built from changed, only
    restarts it (:meth:`restart`). Where every plant steps in its own space with the compiled step, a
    call's steps run in one C loop (:meth:`_run_compiled`), else step by step (:meth:`_lockstep`).
    """

    def __init__(self, sims: list[Simulation], counts: list[int]):
        order = sorted(range(len(sims)), key=lambda i: -counts[i])  # those still stepping: a prefix
        self.order = order
        self.sims = [sims[i] for i in order]
        self.counts = [counts[i] for i in order]
        self.sources = [_sources(sim) for sim in self.sims]  # what _cached compares before reusing it
        self.cond_limit = control.FAST_COND_LIMIT  # the compiled step's guard (_stepper_constants)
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
        self.limits = c.limits
        self.names = c.joint_names
        self.offset_follow = (c.OFFSET_SPEED * self.dt, c.OFFSET_RATE * self.dt, c.OFFSET_SNAP)
        self.k_a, self.d_a = ARBITRARY_STIFFNESS * c.kp, math.sqrt(ARBITRARY_STIFFNESS) * c.kd
        if self.mode == "selection":
            self.I_minus_S = c._I_minus_S
        shared = kin.constants.get("shared")
        if shared is None:  # what no choice changes: W, the virtual-rate map
            shared = kin.constants["shared"] = self._shared_constants(c)
        self.W, self.L_v, self.virtual_cols, self.virtual_in_order, self.W_v, self.passive_cols = shared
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
        # Row layout: the record tuple's numbers (Simulation's _record_layout, with the widest alpha),
        # then contact, saturation bits and the closure violation.
        self.width = 1 + 3 * n + 2 * k3 + 6 + self.alpha
        self.raw_width = 2 * nr + k3 + 1  # theta, theta_dot, wrench, in_contact
        B = len(self.sims)
        self.rows = None  # (steps, B, width + 3), from run
        self.state = {"theta_d": np.zeros((B, n)), "integral": np.zeros((B, k3)), "applied": np.zeros((B, 3)),
                      "offset": np.zeros((B, 3)), "x0": np.zeros((B, 3)), "first": np.zeros(B, dtype=bool),
                      "steps": np.zeros(B, dtype=np.int64)}
        # What the compiled step writes: the state after a step (committed where ok), torques, guards.
        self.new = {"theta_d": np.empty((B, n)), "integral": np.empty((B, k3)), "applied": np.empty((B, 3)),
                    "x0": np.empty((B, 3))}
        self.tau, self.ok = np.empty((B, nr)), np.zeros(B, dtype=bool)
        # The running figures of the committed steps since each one's last flush (_lockstep.c's FIGURES).
        self.figures = np.tile(_NO_FIGURES, (B, 1))
        self.squared_errors = np.zeros((B, self.alpha))
        self._stepper = self._make_stepper()
        self._hosts, self._hosted, self._whole = [], [], None  # shared chipmunk spaces: _share_plants
        self.restart(order, self.counts)

    def restart(self, order: list[int], counts: list[int]) -> None:
        """Start a call: `counts` (in the group's row order; `order` maps rows to the call's members),
        every member alive, and each one's state loaded from its simulation (which may have changed
        since the last call: a step alone, a new target offset)."""
        self.order, self.counts = order, counts
        B = len(self.sims)
        self.alive = np.ones(B, dtype=bool)
        self.failures: dict[int, Exception] = {}
        self.start = [0] * B  # the first buffered row not yet flushed, per simulation
        self.figures[:] = _NO_FIGURES
        self.squared_errors[:] = 0.0
        for i in range(B):
            self._load(i)
        self._views = (None,)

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
        self._compiled = {}  # the compiled step's constants for these choices (_stepper_constants)
        bundle = {name: value for name, value in self.__dict__.items() if name not in before}
        for value in (self.E_f_all, *self.members.values()):  # the arrays made here
            for a in value if isinstance(value, tuple) else (value,):
                a.flags.writeable = False
        return bundle

    def _shared_constants(self, c: Controller) -> tuple:
        """(W, L_v, virtual columns, whether they follow the robot's, W_v, passive columns): W (3k, m) an
        orthonormal basis of the wrenches that load no passive joint (at the start: constant unless a
        passive robot joint moves a contact, and then the compiled step computes it each step from the
        passive columns of J_c), W_v that of the wrenches that load no virtual joint (constant: the
        square form's K), L_v the virtual rates' least squares map (or None); the passive columns: (those
        W comes from each step, or none; the other passive robot joints), each a column index array."""
        J_c0 = self.kin.evaluate(c.mechanism.q_start[None, :self.nr])[3][0]

        def free_of(columns: np.ndarray) -> np.ndarray:
            if not len(columns):
                return np.eye(self.k3)
            _, sv, Vt = np.linalg.svd(J_c0[:, columns].T)
            rank = int(np.count_nonzero(sv > 1e-10 * max(sv[0], 1.0)))
            return Vt[rank:].T

        virtual_cols = c._virtual_cols
        W, W_v = free_of(np.flatnonzero(c.passive)), free_of(virtual_cols)
        # A passive robot joint that moves a contact changes W with the configuration (_passive_basis); one
        # that moves none, or whose column repeats others', only takes no torque.
        basis = _passive_basis(self.kin, c)
        per_step = np.zeros(0, dtype=int) if basis is None else basis
        rest = [j for j in np.flatnonzero(c.passive[:self.nr]) if j not in set(per_step.tolist())]
        passive_cols = (per_step, np.array(rest, dtype=int))
        Jv = J_c0[:, virtual_cols]
        L_v = np.linalg.solve(Jv.T @ Jv, Jv.T) if len(virtual_cols) else None
        return W, L_v, virtual_cols, list(virtual_cols) == list(range(self.nr, self.n)), W_v, passive_cols

    def _force_filter(self, E_f: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """(V, M_f) of essential forces E_f (3k, beta): V = W^T E_f (m, beta) and, where it is constant
        (no essential force, or a square well-conditioned V and no passive robot joint: W constant),
        M_f (3k, 3k) with F_f J_c^T w = J_c^T M_f w."""
        key = ("force", E_f.shape, E_f.tobytes())
        known = self.kin.constants.get(key)
        if known is None:
            W = self.W
            V, M_f = W.T @ E_f, None
            if V.shape[1] == 0:
                M_f = np.zeros((self.k3, self.k3))
            elif (V.shape[0] == V.shape[1] and not len(self.passive_cols[0])
                  and np.linalg.cond(V, 1) <= control.FAST_COND_LIMIT):
                M_f = W @ np.linalg.solve(V.T, E_f.T)  # W (E_f^T W)^-1 E_f^T: V^T, not V (eq. (30))
            known = self.kin.constants[key] = (V, M_f)
        return known

    def _map(self, E_p: np.ndarray, M_f: np.ndarray | None, square: bool) -> dict:
        """The kinematics' affine map z -> (..., J_c) with what is linear in J_t and J_c appended:
        M = E_p^T J_t right after J_c (A = [J_c; M] is one block, ``slice_A``; a mixed group's E_p is
        I, its A rows masked per simulation), -L_v J_cr (the virtual rates from the robot ones), the
        robot rows of J_c^T M_f where M_f (3k, 3k) is given and, if `square` (one choice) and there are
        as many essential motions as allowable degrees of freedom, K = [W_v^T J_cr; M_r] (n_robot,
        n_robot): F_p = N B^-1 M does not depend on the metric there (the controller's fast form). A moving
        feature's drift (``drift``: d out / dt, nonzero on the slides and the closure residual only) or None."""
        kin, n, nr, k3 = self.kin, self.n, self.nr, self.k3
        L = np.vstack((kin.L, kin.b))  # the last row: the constant part
        J_t = L[:, kin._slices[1]].reshape(-1, 3, n)
        J_c = L[:, kin._slices[-1]].reshape(-1, k3, n)
        blocks, at = [L], L.shape[1]
        found = {"slice_A": None, "slice_JM": None, "slice_LJ": None, "slice_K": None, "m": self.W_v.shape[1]}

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
            found["slice_K"] = append(np.concatenate((self.W_v.T @ J_c[:, :, :nr], (E_p.T @ J_t)[:, :, :nr]),
                                                     axis=1))
        full = np.hstack(blocks)
        found["L"], found["b"] = full[:-1], full[-1]
        found["drift"] = (None if kin.drift is None else
                          np.concatenate((kin.drift, np.zeros(full.shape[1] - len(kin.drift)))))
        return found

    def _prepare_members(self, controllers: list[Controller], M_fs: list[np.ndarray | None]) -> None:
        """The per-simulation figures and arrays (``members``, (B, ...)) of the essential variables.

        Figures: alpha (the row's number of essential errors), own_errors (the columns of them that
        are a simulation's own, in its order, or None: all of them), E_f_all (B, 3k, beta) and
        target_norms, for the histories; hold_any and hold_all: whether some or every member holds the
        arbitrary allowable directions (fewer essential motions than allowable degrees of freedom,
        west_asada and no_force). A mixed group's arrays: hold (B, 1), axes D (B, u), keep_A (B, 3k + u,
        1) (A's own rows), E_fT (B, beta, 3k), V (B, m, beta), keep_f (B, beta) (V^T Z's own rows) and
        M_fT (B, 3k, 3k) (M_f^T) where every member has a constant force filter.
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
        members = {"hold": hold[:, None]}
        at = {axis: i for i, axis in enumerate(self.union.tolist())}
        axes = [[at[a] for a in d.essential_axes] for d in controllers]  # positions in the union
        self.alpha = len(self.union)  # the row's essential errors: D * error on the union's axes
        self.own_errors = [None if a == list(range(self.alpha)) else a for a in axes]
        D = _mask(axes, self.alpha)
        keep = np.concatenate((np.ones((B, k3)), D), axis=1)
        members.update(axes=D, keep_A=keep[:, :, None])
        betas = [E.shape[1] for E in E_fs]
        members.update(E_fT=self.E_f_all.transpose(0, 2, 1).copy(), V=np.ascontiguousarray(self.W.T @ self.E_f_all),
                       keep_f=_mask([list(range(b)) for b in betas], self.E_f_all.shape[2]))
        if all(M_f is not None for M_f in M_fs):
            members["M_fT"] = np.array([M_f.T for M_f in M_fs])
        self.members = members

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

    def _write_back(self, i: int, stepped: bool = False) -> None:
        """Simulation i's controller state back into its controller: the committed one, or with `stepped`
        the one its last controller step computed (``new``: as ``Controller.update`` leaves it)."""
        c, st = self.sims[i]._controller, self.state
        new = self.new if stepped else st
        c._theta_d = new["theta_d"][i].tolist()
        c._integral = new["integral"][i].tolist()
        c._applied = new["applied"][i].tolist()
        x0 = new["x0"][i]
        c._x0 = None if np.isnan(x0[0]) else x0.tolist()
        c._first = False if stepped else bool(st["first"][i])

    def _flush(self, ids: list[int], stop: int) -> None:
        """Put the buffered rows start..stop-1 of simulations `ids` into their histories and their running
        figures (the compiled step's, which hold exactly those rows) into theirs, as Simulation.step keeps
        them; the figures start again from zero. Each one's latest record is its last row's, built, and
        its history is marked as holding tuples to build (``_pending``): whatever follows (the end of its
        count, a failure, a step alone past a guard), the simulation is as ``_step_alone`` leaves it."""
        n, k3, alpha, w, dt = self.n, self.k3, self.alpha, self.width, self.dt
        errors = w - n - alpha  # the first essential error column
        forces = self.E_f_all.shape[2]
        for i in ids:
            start, self.start[i] = self.start[i], stop
            if stop <= start:
                continue
            sim, own = self.sims[i], self.own_errors[i]  # own None: every error column is its own, in order
            (no_contact, lost_at, saturated, violation, sq_force, max_force, n_force, count
             ) = self.figures[i].tolist()
            sq = self.squared_errors[i].tolist()
            self.figures[i] = _NO_FIGURES
            self.squared_errors[i] = 0.0
            acc = sim._acc
            acc["sq_err"] += sum(sq)  # the others' columns are zero
            mine = sq if own is None else [sq[a] for a in own]
            acc["sq_err_axes"][:] = [a + v for a, v in zip(acc["sq_err_axes"], mine)]
            if no_contact:
                acc["no_contact"] += int(no_contact)
                if acc["lost_at"] is None:
                    acc["lost_at"] = lost_at * dt
            acc["saturated"] += int(saturated)
            if k3:
                acc["violation"] = max(acc["violation"], violation)
            if forces and n_force:
                acc["sq_force"] += sq_force
                acc["max_force"] = max(acc["max_force"], max_force)
                if self.target_norms[i] > 0:
                    acc["max_rel"] = max(acc["max_rel"], max_force / self.target_norms[i])
            acc["n_force"] += int(n_force)
            acc["n"] += int(count)
            rows = self.rows[start:stop, i]
            records, every, T = sim._records, sim.record_every, stop - start
            kept = range((-sim._steps) % every, T, every)  # the rows whose step count is a multiple of every
            if kept:
                records.extend(self._record_tuples(rows[kept.start::every], own, errors))
            sim._steps += T
            sim._q = rows[-1, 1:1 + n].tolist()
            if kept and kept[-1] == T - 1:
                record = records[-1] = _record_of(records[-1], sim._layout)
            else:
                record = _record_of(self._record_tuples(rows[-1:], own, errors)[0], sim._layout)
            sim._latest = record
            if kept:
                sim._pending = True

    def _record_tuples(self, rows: np.ndarray, own: list[int] | None, errors: int) -> list[tuple]:
        """A history's tuple of every row of `rows` (T, width + 3): t (the step index times dt), the
        record's numbers with a simulation's own essential errors in its order, contact and the saturated
        joints' names; the block turned into floats once, not a row at a time (a 20 s run of every step
        is 20,000 rows)."""
        w, alpha, names = self.width, self.alpha, self._names
        columns = (slice(0, w) if own is None else
                   [*range(errors), *(errors + a for a in own), *range(errors + alpha, w)])
        block = rows[:, columns]  # a copy (rows[:, :w] copied below)
        if own is None:
            block = block.copy()
        block[:, 0] *= self.dt
        contact, bits = (rows[:, w] > 0.5).tolist(), rows[:, w + 1].tolist()
        return [(*values, touching, names(saturated) if saturated else ())
                for values, touching, saturated in zip(block.tolist(), contact, bits)]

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
        steps = min(_CHUNK, self.counts[0])
        if self.rows is None or len(self.rows) < steps:  # else the last call's (the Stepper holds it anyway)
            self.rows = np.empty((steps, B, self.width + 3))
            self._stepper.bind_rows(self.rows)
        self._share_plants()
        capsules = self._compiled_plants()
        # A row past a guard is computed, then stepped alone.
        with np.errstate(all="ignore"), self._synced():
            while b:
                s = done % _CHUNK
                if s == 0 and done:
                    self._flush([i for i in range(b) if self.alive[i]], _CHUNK)
                    self.start[:b] = [0] * b
                taken = 0
                if capsules is not None and not self.failures:  # as many steps as it can in one call
                    taken = self._run_compiled(capsules, b, s, min(_CHUNK - s, self.counts[b - 1] - done))
                if not taken:  # past a guard (or no whole-call loop): this step the general way
                    self._lockstep(b, s)
                    taken = 1
                done += taken
                finished = []
                while b and self.counts[b - 1] <= done:
                    b -= 1
                    finished.append(b)
                if finished:
                    self._finish(finished, s + taken, results, members)

    # ------------------------------------------------------------------ the whole call in C
    def _compiled_plants(self) -> tuple | None:
        """The compiled plants of every row (``Plant._row_step``) where the whole call may run in one C
        loop (``_lockstep.run_steps``), else None: no plant in a shared space, every plant's step the
        compiled one (not replaced), the loop built."""
        run = getattr(compiled.lockstep, "run_steps", None)
        step = getattr(compiled.plant, "STEP_ROW", None)
        if run is None or step is None or self._hosted:
            return None
        capsules = tuple(sim._plant._row_step() for sim in self.sims)
        if any(c is None for c in capsules):
            return None
        if getattr(self, "_raw", None) is None:
            B = len(self.sims)
            self._raw, self._before = np.empty((B, self.raw_width)), np.empty((B, self.raw_width))
            self._unsolved = np.zeros(B, dtype=bool)
        return capsules

    def _run_compiled(self, capsules: tuple, b: int, s: int, count: int) -> int:
        """Up to `count` steps of simulations 0..b-1 from row s in one call (``_lockstep.run_steps``: each
        step control, the plants' compiled steps, commit, the same numbers as :meth:`_lockstep`); return
        how many it took (0: the first is past a guard). The plants' readings go in from their state and
        come back into it; a refused inverse-dynamics solve is read by the reference, as in
        ``Plant.step_values``."""
        raw, nr, k3 = self._raw, self.nr, self.k3
        plants = [sim._plant for sim in self.sims[:b]]
        for i, p in enumerate(plants):
            theta, theta_dot = p.read_state()
            raw[i] = theta + theta_dot + p._wrench + [p.in_contact]
        taken = compiled.lockstep.run_steps(self._stepper, capsules[:b], compiled.plant.STEP_ROW, raw,
                                            self._before, self._unsolved, b, s, count)
        if not taken:
            return 0
        for i in np.flatnonzero(self._unsolved[:b]).tolist():
            before, after = self._before[i].tolist(), raw[i].tolist()
            wrench = after[2 * nr:2 * nr + k3]
            plants[i]._reference_wrenches(before[:nr], before[nr:2 * nr], after[nr:2 * nr], self.tau[i].tolist(),
                                          wrench)
            raw[i, 2 * nr:2 * nr + k3] = wrench
        for p, row in zip(plants, raw[:b].tolist()):
            p._state = (row[:nr], row[nr:2 * nr])
            p._wrench = row[2 * nr:2 * nr + k3]
            p.in_contact = row[-1] > 0.5
        return taken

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
        self._flush(live, stop)
        for i in ids:
            results[members[self.order[i]]] = self.sims[i]._latest if self.alive[i] else self.failures[i]

    def _lockstep(self, b: int, s: int) -> None:
        """Control step s (row s of the buffer) of simulations 0..b-1, each plant its own step."""
        if self._views[0] != b:  # the prefix of simulations still stepping
            self._views = (b, self.sims[:b], [sim._plant for sim in self.sims[:b]], self.ok[:b], self.tau[:b])
        _, sims, plants, ok, tau = self._views
        alive = self.alive[:b]
        everyone = not self.failures or alive.all()
        if self._hosted:
            raw, states = self._read_shared(b, plants, alive)
        elif everyone:
            states = [p.read_state() for p in plants]
            if b == 1:  # one simulation: its readings as one list (chain's generator costs microseconds)
                p = plants[0]
                raw = states[0][0] + states[0][1] + p._wrench + [p.in_contact]
            else:
                raw = list(chain.from_iterable(th + thd + p._wrench + [p.in_contact]
                                               for (th, thd), p in zip(states, plants)))
        else:
            states = [p.read_state() if a else None for p, a in zip(plants, alive)]
            raw = np.array([state[0] + state[1] + p._wrench + [p.in_contact] if a else self._stand_in()
                            for state, p, a in zip(states, plants, alive)])
        all_ok = self._control(raw, b, s)
        if not everyone:
            ok &= alive
            all_ok = False
        self._step_plants(plants, tau, states, ok, s, all_ok)
        if self._commit(b, s):
            return
        for i in np.flatnonzero(~ok & alive):  # past a guard: this step alone
            self._write_back(i)
            self._flush([i], s)
            try:
                sims[i]._step_alone(1)
            except Exception as exc:  # noqa: BLE001
                self.alive[i] = False
                self.failures[i] = exc
                continue
            self._load(i)
            self.start[i] = s + 1

    def _step_plants(self, plants: list, tau: np.ndarray, states: list, ok: np.ndarray, s: int,
                     all_ok: bool) -> None:
        """Step each plant whose row is ok; one that raises is taken out (ok False) and the rest go on."""
        if self._hosted:
            self._step_shared(plants, tau, ok, s)
            rows = [i for i in self._loose if i < len(plants) and ok[i]]
        else:
            rows = range(len(plants)) if all_ok else np.flatnonzero(ok).tolist()
        torques = tau.tolist()
        for i in rows:
            try:
                plants[i].step_values(torques[i], *states[i])
            except Exception as exc:  # noqa: BLE001 - this one fails, the others go on
                ok[i] = False
                self._fail(i, s, exc)

    def _fail(self, i: int, s: int, exc: Exception) -> None:
        """Take simulation i out of the lock-step at step s, whose controller step ran and whose plant step
        raised; its result is the exception. It is left as ``Simulation._step_alone`` leaves a plant that
        raises: the steps before in its history and figures, the last of them its latest record, and the
        controller's state of step s (``Controller.update`` ran before the plant's step)."""
        self._write_back(i, stepped=True)
        self._flush([i], s)
        self.alive[i] = False
        self.failures[i] = exc
        self.sims[i]._plant._leave_host()

    # ---------------------------------------------------------------------------- the controller
    def _make_stepper(self):
        """The group's whole controller step compiled (``_lockstep.Stepper``)."""
        arrays, *dimensions = self._stepper_arguments()
        return compiled.lockstep.Stepper(arrays, *dimensions)

    def _stepper_arguments(self) -> tuple:
        """``_lockstep.Stepper``'s arguments: the constants, the state arrays (``state``), the
        per-simulation arrays of a mixed group and the arrays it writes each step (``new``, ``tau``,
        ``ok``), in the order of :data:`STEPPER_ARRAYS`, then the dimensions and gains."""
        (L, b, A_sc, phi_sc, path, E_p, union, f_target, limits, free, W, I_minus_S, columns, task_columns, drift,
         v_c, passive_columns, members, V, E_fT, keep_f), dimensions = self._stepper_constants()
        st, new = self.state, self.new
        arrays = (L, b, A_sc, phi_sc, path, E_p, union, f_target, limits, free, W, I_minus_S, columns, task_columns,
                  drift, v_c, passive_columns,
                  st["theta_d"], st["integral"], st["applied"], st["offset"], st["x0"], st["first"], st["steps"],
                  *members, V, E_fT, keep_f, new["theta_d"], new["integral"], new["applied"], new["x0"],
                  self.tau, self.ok, self.figures, self.squared_errors)
        return (arrays, *dimensions)

    def _stepper_constants(self) -> tuple:
        """The arrays and dimensions of ``_lockstep.Stepper`` that no step changes, kept with the members'
        choices (``_essentials``: a later frame of the same choices builds none of them)."""
        limit = control.FAST_COND_LIMIT
        known = self._compiled.get("stepper")
        if known is not None and known[0] is self.L and known[1] is self.b and known[2] == limit:
            return known[3]
        kin, n, nr, k3, B = self.kin, self.n, self.nr, self.k3, len(self.sims)
        u = (self.slice_A.stop - self.slice_A.start) // n - k3  # A's rows of essential motions
        mode, members = self.mode, self.members
        motion = {"west_asada": 0, "no_force": 0, "p_ap": 1, "selection": 2}[mode]
        force = (0 if mode == "no_force" else 4 if mode == "selection" else 1 if self.slice_JM is not None
                 else 2 if "M_fT" in members else 3)
        empty, floats = np.empty(0), np.ascontiguousarray
        s_ee, s_t, s_g, s_slide, s_res, s_a, _ = kin._slices
        beta = self.E_f_all.shape[2]
        E_fT = members["E_fT"] if self.mixed else floats(np.broadcast_to(self.E_f.T, (B, beta, k3)))
        per_step = force == 3 and len(self.passive_cols[0]) > 0  # W (and V) at each step's configuration
        if force == 3 and self.mixed:
            V, keep_f = members["V"], members["keep_f"]
        elif force == 3:
            V, keep_f = floats(np.broadcast_to(self.V, (B, *self.V.shape))), np.ones((B, beta))
        else:
            V = keep_f = empty
        if per_step:
            V = empty
        c = self.sims[0]._controller
        ntc = c.task_rank if c.task_rank < 3 else 0  # fewer joints than task coordinates: J_t^+ by columns
        feed = bool(np.any(c._v_c))
        hold_mode = (1 if self.hold_all else 2) if self.hold_any else 0
        arrays = (floats(self.L), floats(self.b), floats(kin.A_sc), floats(kin.phi_sc), floats(self.path),
                  empty if self.mixed else floats(self.E_p),
                  np.asarray(self.union if self.mixed else [], dtype=np.int64), floats(self.f_target, dtype=float),
                  floats(self.limits[:nr], dtype=float), np.asarray(kin._unpivoted if k3 else [], dtype=np.int64),
                  floats(self.W) if force == 3 and not per_step else empty,
                  floats(self.I_minus_S) if motion == 2 else empty,
                  np.asarray(kin._slide_cols + kin._pivot_cols, dtype=np.int64),
                  np.asarray(kin.task_columns if ntc else [], dtype=np.int64),
                  empty if self.drift is None else floats(self.drift), floats(c._v_c) if feed else empty,
                  np.concatenate(self.passive_cols).astype(np.int64),
                  (members["keep_A"] if self.mixed else empty, members["axes"] if self.mixed else empty,
                   members["hold"] if hold_mode == 2 else empty, members["M_fT"] if force == 2 else empty),
                  V, E_fT, keep_f)
        k = k3 // 3
        dimensions = (
            B, n, nr, k3, u, self.L.shape[1], self.L.shape[0], self.raw_width, kin.P, len(kin.pivots),
            s_slide.stop - s_slide.start, 2 * k + len(kin._unpivoted if k else []), self.slice_A.start,
            -1 if self.slice_K is None else self.slice_K.start, -1 if self.slice_LJ is None else self.slice_LJ.start,
            s_t.start, self.m, s_ee.start, s_g.start, s_slide.start, s_res.start,
            -1 if self.slice_JM is None else self.slice_JM.start, len(self.path), force, hold_mode, self.width + 3,
            motion, int(self.mixed), beta, -1 if motion != 2 or self.sims[0]._controller._selection_at_ee else s_a.start,
            ntc, int(self.drift is not None), int(feed), len(self.passive_cols[0]) + len(self.passive_cols[1]),
            len(self.passive_cols[0]) if per_step else 0, self.W.shape[1],
            self.dt, *self.gains, self.k_a, self.d_a, limit, *self.offset_follow, self.settle)
        self._compiled["stepper"] = (self.L, self.b, limit, (arrays, dimensions))
        return arrays, dimensions

    def _control(self, raw, b: int, s: int) -> bool:
        """One controller step of simulations 0..b-1 (``Stepper.control``): fills ``tau`` (B, n_robot)
        [N m], ``ok`` (B,) (False where a guard failed: that simulation's step runs alone instead), ``new``
        (the state after the step, committed by :meth:`_commit`) and row s of the buffer (the record's
        numbers, t as the step index, then contact, saturation bits, closure violation); returns whether
        every one is ok.

        raw (b, raw_width) or a flat list: the plants' readings, theta, theta_dot (n_robot each) [rad,
        rad/s], f_m (3k) the wrench sensor (robot on environment) and in_contact, 1.0 or 0.0.
        """
        return self._stepper.control(raw, b, s)

    def _commit(self, b: int, s: int) -> bool:
        """The new state of simulations 0..b-1 whose ``ok`` holds into ``state``, their rows s into their
        running figures (``figures``, ``squared_errors``); whether all of them."""
        return self._stepper.commit(b, s)


STEPPER_ARRAYS = ("L", "b", "A_sc", "phi_sc", "path", "E_p", "union", "f_target", "limits", "free", "W",
                  "I_minus_S", "columns", "task_columns", "drift", "v_c", "passive_columns", "theta_d", "integral",
                  "applied", "offset", "x0", "first", "steps", "keep", "axes", "hold", "M_fT", "V", "E_fT", "keep_f",
                  "theta_d_new", "integral_new", "applied_new", "x0_new", "tau", "ok", "figures", "squared_errors")
"""The arrays of ``_lockstep.Stepper`` in its constructor's order (``hybridviz/sim/_lockstep.c``)."""

"""The feasibility table and the feasibility map of a scene's mechanism (the lesson's step 6).

The table lists every choice of essential position and force axes with the verdict of
:func:`~hybridviz.analysis.analyze` and one line saying why in the paper's terms: the task is feasible
when ``rank(jP_ep P_ap) = rank(jP_ep)`` (eq. (27) then has a solution, (29) keeps every essential
motion) and likewise for the forces and (30). The map samples the configurations the mechanism reaches
while its contacts hold and says, at each, how well the current essential motions are conditioned:
``sigma_min(E^T J_t N)`` with ``E`` an orthonormal basis of range(E_p) and ``N`` one of null(J_c).
Conventions: docs/design.md.
"""

from __future__ import annotations

import itertools
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from hybridviz import linalg
from hybridviz.analysis import Settings, analyze
from hybridviz.errors import ConfigurationError, SettingsError
from hybridviz.mechanism import Mechanism
from hybridviz.scene import POSITION_AXES

# --------------------------------------------------------------------------------------------------
# The table


@dataclass(frozen=True)
class Choice:
    """One row of the table: a choice of essential axes, the core's verdict and why, in one line."""

    position: tuple[str, ...]  # essential position axes, from x y phi
    force: tuple[str, ...]  # essential force axes, from the scene's force_axis_names()
    settings: Settings  # the settings that select this choice (what a click on the row sets)
    position_feasible: bool
    force_feasible: bool
    reason: str  # one line, naming the cause and the equation

    @property
    def feasible(self) -> bool:
        return self.position_feasible and self.force_feasible


@dataclass(frozen=True)
class FeasibilityTable:
    """Every choice of essential axes at one configuration; ``current`` is the row of the settings given."""

    rows: tuple[Choice, ...]
    current: int | None  # index of the row equal to the settings' essential axes, None if not axes
    force_axes: tuple[str, ...]  # the scene's force axes, in the order a row's force choice lists them

    def row(self, position, force) -> Choice:
        """Return the row of a choice given by axis names in any order; KeyError if there is none."""
        key = (tuple(a for a in POSITION_AXES if a in position), tuple(a for a in self.force_axes if a in force))
        if len(key[0]) != len(set(position)) or len(key[1]) != len(set(force)):
            raise KeyError((tuple(position), tuple(force)))
        return next(r for r in self.rows if (r.position, r.force) == key)


def subsets(axes: tuple[str, ...]) -> list[tuple[str, ...]]:
    """Return every subset of `axes` in their order, by size (the empty one first).

    >>> subsets(("x", "y"))
    [(), ('x',), ('y',), ('x', 'y')]
    """
    return [c for k in range(len(axes) + 1) for c in itertools.combinations(axes, k)]


def iter_choices(mechanism: Mechanism, q: np.ndarray, settings: Settings) -> Iterator[Choice]:
    """Yield the verdict of every choice of essential position and force axes at configuration `q` (n,).

    Each row's verdict is that of ``analyze`` for `settings` with the row's axes (inverse and contact
    force as in `settings`); nothing here decides feasibility a second way. Rows: position subsets of
    x, y, phi times force subsets of the scene's force axes, the position choice varying slowest (64
    rows with one contact, 512 with two: a UI can fill its table as they come). Each choice is a new
    entry in the analysis memo of `mechanism`: give the table a Mechanism of its own beside a session.
    """
    scene = mechanism.scene
    for position in subsets(POSITION_AXES):
        for force in subsets(scene.force_axis_names()):
            s = settings.with_names(scene, position, force)
            checks = analyze(mechanism, q, np.zeros(3), s).checks
            yield Choice(position, force, s, checks.position_feasible, checks.force_feasible, _reason(checks))


def feasibility_table(mechanism: Mechanism, q: np.ndarray, settings: Settings) -> FeasibilityTable:
    """Return every row of :func:`iter_choices` and the index of the one `settings` selects."""
    rows = tuple(iter_choices(mechanism, q, settings))
    current = next((i for i, r in enumerate(rows) if (r.settings.essential_position, r.settings.essential_force)
                    == (settings.essential_position, settings.essential_force)), None)
    return FeasibilityTable(rows, current, mechanism.scene.force_axis_names())


def _reason(checks) -> str:
    """Say in one line why a choice is feasible or not, with the equation that decides it."""
    if checks.position_feasible and checks.force_feasible:
        motion = checks.position_reason.removeprefix("feasible: ").split(";")[0]
        force = checks.force_reason.removeprefix("feasible: ").split(";")[0]
        return (f"feasible: {motion} and {force} fit the allowable spaces; "
                "F_p (29) and F_f (30) keep them all")
    parts = []
    if not checks.position_feasible:
        parts.append(f"{checks.position_reason}: eq. (27) has no solution, so F_p (29) cannot keep "
                     "every essential motion")
    if not checks.force_feasible:
        parts.append(f"{checks.force_reason}: the force analogue of (27) has no solution, so F_f (30) "
                     "cannot keep every essential force")
    return "; ".join(parts)


# --------------------------------------------------------------------------------------------------
# The map

MAP_CELL = 0.02  # [m] grid of end-effector positions: one sample a cell
MAP_MAX_SAMPLES = 2000
MAP_TIME_LIMIT = 10.0  # [s] of wall time
SURFACE_TOLERANCE = 1e-6  # [m] a point this far under a surface line counts as under it
MAX_JOINT_STEP = 0.25  # [rad or m] a longer step toward the next cell is shortened to this


@dataclass(frozen=True)
class MapSample:
    """One reachable configuration with its conditioning figure."""

    q: np.ndarray  # (n,) closed configuration
    position: np.ndarray  # (2,) end-effector position [m]
    angle: float  # end-effector angle [rad]
    value: float  # sigma_min(E^T J_t N) at q (0 where the essential motions cannot all be reached)


@dataclass(frozen=True)
class MapProgress:
    """What the map's generator yields after each new sample."""

    sample: MapSample
    count: int  # samples so far
    fraction: float  # share of the sample budget used, in [0, 1] (the map may finish before 1)


@dataclass(frozen=True)
class FeasibilityMap:
    """The samples of the map, the value at the start configuration and why the sampling stopped."""

    samples: tuple[MapSample, ...]  # the start configuration first
    current: float  # the value at the start configuration
    complete: bool  # True when every reachable cell was visited
    stopped: str  # "" when complete; else why the sampling stopped (budget, time, cancelled)
    cell: float  # [m]


def conditioning(J_t: np.ndarray, J_c: np.ndarray, E_p: np.ndarray) -> float:
    """Return sigma_min(E^T J_t N): how well the allowable motions reach the essential ones.

    E (3, alpha) is an orthonormal basis of range(E_p) and N (n, r) one of null(J_c), so the figure
    does not depend on how the columns of E_p are scaled. It is the smallest end-effector speed along
    an essential direction that a unit allowable joint motion can give; 0 where eq. (27) has no
    solution (alpha > r, or an essential direction no allowable motion reaches). J_t: (3, n); J_c:
    (3k, n); E_p: (3, alpha), alpha >= 1.

    >>> J_t = np.array([[-1.0, -1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], [1.0, 1.0, 0.0, 0.0]])
    >>> J_c = np.array([[-1.0, -1.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [1.0, 1.0, 0.0, -1.0]])
    >>> round(conditioning(J_t, J_c, np.array([[1.0], [0.0], [0.0]])), 6)  # x: |J_t (0,1,-1,1)|/sqrt(3)
    0.57735
    >>> conditioning(J_t, J_c, np.eye(3)[:, :2])  # x and y, one allowable motion: (27) fails
    0.0
    """
    E = linalg.range_basis(E_p)
    alpha = E.shape[1]
    if alpha == 0:
        raise SettingsError("the feasibility map needs at least one essential position variable: tick one")
    N = linalg.null_space_basis(J_c)
    if N.shape[1] < alpha:
        return 0.0
    s = np.linalg.svd(E.T @ J_t @ N, compute_uv=False)
    return float(s[alpha - 1])


def conditioning_along(mechanism: Mechanism, qs: np.ndarray, settings: Settings) -> np.ndarray:
    """Return the map's figure at each configuration of a path, e.g. a simulation's trace (m, n) -> (m,)."""
    E_p = np.array(settings.essential_position, dtype=float).reshape(-1, 3).T
    return np.array([conditioning(*mechanism.jacobians(np.asarray(q, dtype=float)), E_p) for q in qs])


def explore(mechanism: Mechanism, q: np.ndarray, settings: Settings, *, cell: float = MAP_CELL,
            max_samples: int = MAP_MAX_SAMPLES) -> Iterator[MapProgress]:
    """Yield the map's samples one at a time, from configuration `q` (n,) outward, breadth first.

    From each sample the mechanism moves along an allowable joint motion (in null(J_c)) that takes the
    end effector one `cell` in +x, -x, +y or -y (the least-squares one where it cannot move exactly
    so; shortened to MAX_JOINT_STEP where that takes a larger joint motion), and the mechanism's
    Newton closure re-closes the loop. A configuration is kept when the loop closed, the contact
    Jacobian kept its rank, every slide stays on its feature (a surface's length, a hole's depth), no
    robot joint and not the end effector went under a surface the mechanism rests on (from above it
    at the start), and its end-effector cell is new (a step whose first-order end-effector motion
    lands in a sampled cell is not tried). With more than two allowable freedoms (the grasp) a cell
    keeps the first configuration that reached it. Stop iterating to cancel. The generator uses `mechanism`'s
    Pinocchio data: give it a Mechanism of its own when it runs beside a session.
    """
    if not (cell > 0 and np.isfinite(cell)):
        raise SettingsError(f"the map's cell must be a positive number of metres, got {cell!r}")
    if int(max_samples) != max_samples or max_samples < 1:
        raise SettingsError(f"the map's sample budget must be a whole number >= 1, got {max_samples!r}")
    E_p = np.array(settings.essential_position, dtype=float).reshape(-1, 3).T
    q = mechanism.close(q)
    J_t, J_c = mechanism.jacobians(q)
    rank_c = linalg.rank(J_c)
    limits = _slide_limits(mechanism)
    surfaces = _surface_lines(mechanism)
    above = _heights(_body_points(mechanism, q), surfaces) >= -SURFACE_TOLERANCE if surfaces else None
    seen: set[tuple[int, int]] = set()
    queue: deque[tuple[np.ndarray, np.ndarray]] = deque()  # (q, end-effector position)
    count = 0

    def key_of(position: np.ndarray) -> tuple[int, int]:
        return int(np.floor(position[0] / cell + 0.5)), int(np.floor(position[1] / cell + 0.5))

    def visit(q_new: np.ndarray, J_t: np.ndarray, J_c: np.ndarray) -> MapProgress | None:
        nonlocal count
        position, angle = mechanism.end_effector_pose(q_new)
        key = key_of(position)
        if key in seen:
            return None
        seen.add(key)
        queue.append((q_new, position))
        count += 1
        sample = MapSample(q_new, position, angle, conditioning(J_t, J_c, E_p))
        return MapProgress(sample, count, min(1.0, count / max_samples))

    first = visit(q, J_t, J_c)
    yield first
    steps = [np.array(u) * cell for u in ((1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0))]
    while queue and count < max_samples:
        q_from, p_from = queue.popleft()
        J_t, J_c = mechanism.jacobians(q_from)
        N = linalg.null_space_basis(J_c)
        if N.shape[1] == 0:
            continue
        to_xy = linalg.pinv(J_t[:2] @ N)
        for u in steps:
            dtheta = N @ (to_xy @ u)
            largest = float(np.abs(dtheta).max())
            if not np.isfinite(largest) or largest == 0.0:
                continue
            if largest > MAX_JOINT_STEP:  # a stiff direction (near a singularity): a shorter step
                dtheta *= MAX_JOINT_STEP / largest
            if key_of(p_from + J_t[:2] @ dtheta) in seen:  # to first order a cell already sampled
                continue
            try:
                q_new = mechanism.close(q_from + dtheta)
            except ConfigurationError:
                continue
            if not _on_features(mechanism, q_new, limits, surfaces, above):
                continue
            J_t_new, J_c_new = mechanism.jacobians(q_new)
            if linalg.rank(J_c_new) < rank_c:
                continue
            progress = visit(q_new, J_t_new, J_c_new)
            if progress is not None:
                yield progress
                if count >= max_samples:
                    return


def feasibility_map(mechanism: Mechanism, q: np.ndarray, settings: Settings, *, cell: float = MAP_CELL,
                    max_samples: int = MAP_MAX_SAMPLES, time_limit: float = MAP_TIME_LIMIT,
                    on_progress: Callable[[MapProgress], None] | None = None,
                    cancel: Callable[[], bool] | None = None) -> FeasibilityMap:
    """Return the feasibility map from `q` (n,) for the essential motions of `settings`.

    Runs :func:`explore` until every reachable cell is visited, `max_samples` are taken, `time_limit`
    seconds of wall time have passed or `cancel()` returns True; `on_progress` gets each
    :class:`MapProgress` (for a progress bar). Raises SettingsError without essential motions.
    """
    samples: list[MapSample] = []
    start = time.monotonic()
    stopped = ""
    for progress in explore(mechanism, q, settings, cell=cell, max_samples=max_samples):
        samples.append(progress.sample)
        if on_progress is not None:
            on_progress(progress)
        if cancel is not None and cancel():
            stopped = "cancelled"
            break
        if time.monotonic() - start > time_limit:
            stopped = f"stopped after {time_limit:g} s with {len(samples)} samples"
            break
    else:
        if len(samples) >= max_samples:
            stopped = f"stopped at the budget of {max_samples} samples"
    return FeasibilityMap(tuple(samples), samples[0].value, not stopped, stopped, cell)


def _slide_limits(mechanism: Mechanism) -> list[tuple[int, float, float]]:
    """Return (column, lowest, highest) of every virtual slide: on its surface, or inside its hole."""
    out = []
    scene = mechanism.scene
    columns = {j.name: i for i, j in enumerate(mechanism.joints)}
    for contact in scene.contacts:
        if contact.type == "grasp":
            continue
        feature = scene.feature(contact.feature)
        column = columns[f"{contact.name}_slide"]
        if contact.type == "surface":
            out.append((column, -feature.length / 2.0, feature.length / 2.0))
        else:
            out.append((column, 0.0, feature.depth))
    return out


def _surface_lines(mechanism: Mechanism) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """Return (point, direction, half length) of every surface a contact rests on."""
    scene = mechanism.scene
    return [(np.array(f.point), np.array(f.direction), f.length / 2.0)
            for f in (scene.feature(c.feature) for c in scene.contacts if c.type == "surface")]


def _body_points(mechanism: Mechanism, q: np.ndarray) -> np.ndarray:
    """Return the robot joints' and the end effector's positions (p, 2) [m]."""
    robot = [i for i, j in enumerate(mechanism.joints) if not j.virtual]
    return np.vstack([mechanism.joint_positions(q)[robot], mechanism.end_effector_pose(q)[0]])


def _heights(points: np.ndarray, surfaces) -> np.ndarray:
    """Return each point's height above each surface line (s, p); +inf beyond the line's ends."""
    out = np.empty((len(surfaces), len(points)))
    for i, (point, d, half) in enumerate(surfaces):
        rel = points - point
        out[i] = np.where(np.abs(rel @ d) <= half, rel @ np.array([-d[1], d[0]]), np.inf)
    return out


def _on_features(mechanism: Mechanism, q: np.ndarray, limits, surfaces, above: np.ndarray) -> bool:
    """Whether every slide is on its feature and no point that started above a surface is under it."""
    if not all(lo <= q[column] <= hi for column, lo, hi in limits):
        return False
    if not surfaces:
        return True
    return not np.any(above & (_heights(_body_points(mechanism, q), surfaces) < -SURFACE_TOLERANCE))


"""The compiled step (``_lockstep.Stepper``, hybridviz/sim/_lockstep.c) against the reference controller.

One step of a group from random states (first steps, a target offset followed or snapped, contact lost
on some rows, torques past the joints' limits), every mode and form the compiled step has (the square K,
the Gram form with the loose hold, mixed choices with padding, a constant force filter from the map or
per simulation, eq. (30) otherwise, p_ap, selection), against each member's
``Controller._update_reference`` (Pinocchio kinematics, SVD filters): the new state, the torques and the
step's row; and the general forms (J_t^+ from the joints that move a 2-joint arm's end effector, a moving
feature's drift and feedforward, W at each step of a passive robot joint). The guards against their
bounds computed here with numpy, including matrices made singular, nearly so, numerically singular and
not finite; wrong buffers refused with their names. Whole runs
against the reference: tests/test_batch.py and tests/test_fast_path.py.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from hybridviz.analysis import Settings
from hybridviz.scene import load_scene
from hybridviz.sim import batch, compiled, control
from hybridviz.sim.plant import Simulation

REL = 1e-9
SCENES = str(Path(__file__).parent / "scenes")


@pytest.fixture(autouse=True)
def kernel():
    assert compiled.lockstep is not None, "hybridviz.sim._lockstep is not built: pip install -e . with a C compiler"
    return compiled.lockstep


def _sims(scene_name: str, choices: list, mode: str = "west_asada", size: int = 8) -> list[Simulation]:
    scene = load_scene(scene_name)
    base = Settings.from_scene(scene)
    sims = []
    for i in range(max(size, len(choices))):
        choice = choices[i % len(choices)]
        settings = base if choice is None else base.with_names(scene, position=choice[0], force=choice[1])
        sims.append(Simulation(scene, mode, settings=settings))
    for sim in sims:
        sim.step(5)
    return sims


def _step(group: batch._Group, raw: np.ndarray) -> bool:
    """One compiled step of the whole group from readings raw (B, raw_width); the row in group.rows[0]."""
    group.rows = np.zeros((1, len(group.sims), group.width + 3))
    group._stepper.bind_rows(group.rows)
    return group._control(np.ascontiguousarray(raw), len(group.sims), 0)


def _reference(group: batch._Group, i: int, raw_i: np.ndarray):
    """Member i's reference step from the group's state row i and readings raw_i: (its output, the
    controller's state after it)."""
    st, c, nr = group.state, group.sims[i]._controller, group.nr
    c._theta_d = st["theta_d"][i].tolist()
    c._integral = st["integral"][i].tolist()
    c._applied = st["applied"][i].tolist()
    c._offset = st["offset"][i].tolist()
    c._x0 = None if np.isnan(st["x0"][i, 0]) else st["x0"][i].tolist()
    c._first = bool(st["first"][i])
    t = float(st["steps"][i]) * group.dt
    out = c._update_reference(t, raw_i[:nr], raw_i[nr:2 * nr], raw_i[2 * nr:-1], bool(raw_i[-1] > 0.5))
    return out, c


def _assert_row_is_the_reference(group, i, row, out, contact, what):
    n, k3, alpha = group.n, group.k3, group.alpha
    scale = max(1.0, float(np.abs(out.tau).max()))
    at = 1
    for name, value, tol in (("q", out.q, 1e-12), ("qd", out.qd, 1e-9), ("f_m", None, 0), ("f_target", out.force_target, 0),
                             ("pose", np.r_[out.ee_position, out.ee_angle], 1e-12), ("target", out.ee_target, 1e-12)):
        width = n if name in ("q", "qd") else k3 if name.startswith("f_") else 3
        if value is not None:
            assert np.allclose(row[at:at + width], value, rtol=0, atol=tol * max(1.0, np.abs(value).max())), (what, name)
        at += width
    errors = row[at:at + alpha]
    own = group.own_errors[i] or list(range(alpha))
    assert np.allclose(errors[own], out.essential_error, rtol=0, atol=1e-12), (what, "essential error")
    assert not np.delete(errors, own).any(), (what, "the padding's errors are zero")
    at += alpha
    assert np.allclose(row[at:at + group.nr], out.tau[:group.nr], rtol=0, atol=REL * scale), (what, "tau")
    assert not row[at + group.nr:at + n].any()
    at += n
    assert row[at] == contact
    bits = sum(2 ** j for j, name in enumerate(group.names) if name in out.saturated)
    assert row[at + 1] == bits, (what, "saturation bits", out.saturated)
    residual = float(np.abs(out.closure_residual).max()) if k3 else 0.0
    assert abs(row[at + 2] - residual) <= 1e-9, (what, "closure violation")


CASES = [  # scene, choices (None: the scene's), mode, the forms the group must take
    ("jig_hand", [None], "west_asada", {"square", "force in the map"}),
    ("jig_hand", [(("y",), None)], "west_asada", {"gram", "hold", "force in the map"}),
    ("jig_hand", [None, (("y",), None), (("x",), ())], "west_asada", {"mixed", "hold", "force per simulation"}),
    ("jig_hand", [(("x",), ()), (("phi", "x"), None), (("y",), None)], "west_asada", {"mixed", "hold"}),
    ("jig_hand", [(("y",), None), None], "no_force", {"mixed", "no force"}),
    ("jig_hand", [None, (("y",), None)], "p_ap", {"p_ap"}),
    ("peg_in_hole", [None, (("y",), None)], "west_asada", {"closed"}),  # a residual angle in the closure violation
    ("peg_in_hole", [None, ((), ("fx",)), (("y",), None)], "west_asada", {"mixed", "hold"}),
    ("peg_in_hole", [None], "selection", {"selection"}),  # the contact at the end effector: T = I
    ("jig_hand", [None, (None, ())], "selection", {"selection", "mixed"}),  # the contact away from it: T
    ("two_robot_grasp", [None], "selection", {"selection"}),  # a grasp: two contacts carried to the ee
    ("peg_in_hole", [(None, ("mz",)), None, ((), ())], "p_ap", {"p_ap", "mixed"}),
    ("two_robot_grasp", [None], "west_asada", {"eq. (30)"}),
    ("two_robot_grasp", [None, (("phi",), ("mz",)), (("y", "x"), ("fx", "fy"))], "west_asada",
     {"mixed", "eq. (30)"}),
    ("two_robot_grasp", [(None, ()), (("phi",), ())], "west_asada", {"mixed", "force per simulation"}),
    ("two_robot_grasp", [None], "p_ap", {"p_ap", "eq. (30)"}),
    # Fewer joints than task coordinates (J_t of rank 2): J_t^+ by the joints that move the end effector.
    (f"{SCENES}/arm2_surface.toml", [None], "west_asada", {"columns", "square"}),
    (f"{SCENES}/arm2_surface.toml", [None], "p_ap", {"columns", "p_ap"}),
    (f"{SCENES}/arm2_surface.toml", [None, (None, ())], "selection", {"columns", "selection", "mixed"}),
    (f"{SCENES}/two_link_arm_holds_bar.toml", [(("x",), None)], "west_asada", {"columns", "gram", "hold"}),
    (f"{SCENES}/two_link_arm_holds_bar.toml", [None, (("y",), None)], "no_force", {"columns", "mixed", "hold"}),
    # A moving feature: the slides and the residual drift with t, the feedforward filtered.
    (f"{SCENES}/rising_table.toml", [None], "west_asada", {"moving", "feedforward", "square"}),
    (f"{SCENES}/rising_table.toml", [(("y",), None)], "west_asada", {"moving", "feedforward", "gram", "hold"}),
    (f"{SCENES}/rising_table.toml", [None, (("x",), ()), (("y",), None)], "west_asada", {"moving", "mixed", "hold"}),
    (f"{SCENES}/rising_table.toml", [None], "p_ap", {"moving", "feedforward", "p_ap"}),
    (f"{SCENES}/rising_table.toml", [None], "selection", {"moving", "feedforward", "selection"}),
    (f"{SCENES}/moving_hole_arm3.toml", [None], "west_asada", {"moving", "feedforward"}),  # the hole's own axis
    (f"{SCENES}/moving_hole_arm3.toml", [None], "p_ap", {"moving", "feedforward", "p_ap"}),
    # A passive robot joint: W (wrenches that load no passive joint) at each step's configuration.
    (f"{SCENES}/arm4_passive_wrist_peg.toml", [None], "west_asada", {"W per step", "eq. (30)"}),
    (f"{SCENES}/arm4_passive_wrist_peg.toml", [None, ((), ()), ((), ("mz",))], "west_asada",
     {"W per step", "mixed", "eq. (30)"}),
    (f"{SCENES}/arm4_passive_wrist_peg.toml", [None], "p_ap", {"W per step", "p_ap"}),
    (f"{SCENES}/arm4_passive_wrist_peg.toml", [None], "selection", {"selection"}),
    (f"{SCENES}/arm4_passive_wrist_peg.toml", [None], "no_force", {"no force"}),
]


def _forms(group: batch._Group) -> set[str]:
    arrays, B, n, nr, k3, u, *ints = group._stepper_arguments()
    force, hold_mode, _width, motion = ints[18:22]
    ntc, moving, feed, npas = ints[25:29]
    forms = {{0: "no force", 1: "force in the map", 2: "force per simulation", 3: "eq. (30)", 4: "selection"}[force],
             {0: "closed", 1: "p_ap", 2: "selection"}[motion]}
    if motion == 0:
        forms.add("square" if group.slice_K is not None else "gram")
    if group.mixed:
        forms.add("mixed")
    if hold_mode:
        forms.add("hold")
    for name, on in (("columns", ntc), ("moving", moving), ("feedforward", feed), ("W per step", npas and force == 3)):
        if on:
            forms.add(name)
    return forms


@pytest.mark.parametrize("scene_name, choices, mode, forms", CASES)
def test_the_compiled_step_equals_the_reference(scene_name, choices, mode, forms):
    """The new state, ok, the torques and the row against each member's reference step, at random states."""
    sims = _sims(scene_name, choices, mode)
    group = batch._Group(sims, [1] * len(sims))
    assert forms <= _forms(group), _forms(group)
    rng = np.random.default_rng(9)
    B, nr, k3, st = len(sims), group.nr, group.k3, group.state
    sq_err, lost, sq_force, n_force = np.zeros(B), np.zeros(B), np.zeros(B), np.zeros(B)
    for trial in range(10):
        st["theta_d"][...] += rng.normal(0.0, 0.01, st["theta_d"].shape)
        st["integral"][...] = rng.normal(0.0, 0.1, st["integral"].shape)
        st["steps"][...] = rng.integers(0, len(group.path) + 50, B)
        st["first"][...] = rng.random(B) < 0.3
        st["x0"][...] = np.where(rng.random((B, 1)) < 0.3, np.nan, np.array([sim._controller._x0 for sim in sims]))
        st["offset"][...] = st["applied"] + rng.normal(0.0, 0.01, (B, 3)) * (rng.random((B, 1)) < 0.7)
        theta = np.array([s._plant.read_state()[0] for s in sims]) + rng.normal(0.0, 0.02, (B, nr))
        contact = np.ones(B) if trial % 3 else (rng.random(B) > 0.3).astype(float)
        raw = np.hstack((theta, rng.normal(0.0, 0.3, (B, nr)), rng.normal(0.0, 5.0, (B, k3)), contact[:, None]))
        if trial % 4 == 3:  # large requests: torques past the joints' limits
            raw[:, nr:2 * nr] *= 300.0
        before = {name: value.copy() for name, value in st.items()}
        all_ok = _step(group, raw)
        assert all(np.array_equal(st[name], value, equal_nan=True) for name, value in before.items()), "state kept"
        assert all_ok and group.ok.all(), f"trial {trial}: every row within the guards here"
        for i in range(B):
            what = f"{scene_name} {mode} {choices[i % len(choices)]} trial {trial} row {i}"
            out, c = _reference(group, i, raw[i])
            assert np.allclose(group.new["theta_d"][i], c.theta_d, rtol=0, atol=REL * max(1.0, np.abs(c.theta_d).max())), what
            assert np.allclose(group.new["integral"][i], c.integral, rtol=0, atol=1e-12), what
            assert np.allclose(group.new["applied"][i], c.applied_offset, rtol=0, atol=1e-15), what
            assert np.allclose(group.new["x0"][i], c._x0, rtol=0, atol=1e-12), what
            assert np.allclose(group.tau[i], out.tau[:nr], rtol=0, atol=REL * max(1.0, np.abs(out.tau).max())), what
            _assert_row_is_the_reference(group, i, group.rows[0, i], out, contact[i], what)
            sq_err[i] += float(np.sum(out.essential_error ** 2))
            lost[i] += contact[i] < 0.5
            if st["steps"][i] >= 1 and st["steps"][i] * group.dt >= group.settle:
                sq_force[i] += float(np.sum((c.E_f.T @ (raw[i, 2 * nr:-1] - out.force_target)) ** 2))
                n_force[i] += 1
        if trial % 4 == 3:
            assert group.rows[0, :, -2].any(), "some torques were clipped (saturation bits)"
        assert group._commit(B, 0)
        assert np.array_equal(st["steps"], before["steps"] + 1) and not st["first"].any()
        assert np.array_equal(st["theta_d"], group.new["theta_d"]) and np.array_equal(st["x0"], group.new["x0"])
    figures = group.figures  # the running figures of the ten committed steps, against the reference's
    assert np.allclose(group.squared_errors.sum(axis=1), sq_err, rtol=1e-9, atol=1e-18)
    assert np.array_equal(figures[:, 0], lost) and np.array_equal(figures[:, -1], np.full(B, 10.0))
    assert np.array_equal(figures[:, 6], n_force) and np.allclose(figures[:, 4], sq_force, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("scene_name", ["jig_hand", "two_robot_grasp"])
def test_selection_away_from_the_end_effector_runs_as_the_reference(scene_name):
    """Raibert and Craig's force command carried from contacts away from the end effector (the jig hand's
    foot, the grasp): 300 steps of the lock-step at B = 1 against the reference, series to rounding (a
    short run: the jig hand under selection is the paper's failing case, whose rounding grows later)."""
    scene = load_scene(scene_name)
    sim, reference = Simulation(scene, "selection", record_every=1), Simulation(scene, "selection", fast=False,
                                                                                record_every=1)
    assert batch.alone_reason(sim) is None
    for _ in range(10):
        assert not isinstance(batch.step_many([sim], [30])[0], Exception)
    reference.step(300)
    x, y = sim.series(), reference.series()
    for key in ("q", "tau", "contact_force", "essential_error"):
        assert np.allclose(x[key], y[key], rtol=0, atol=1e-8 * max(1.0, float(np.abs(y[key]).max()))), key


# ------------------------------------------------------------------------------------- guards
def _bound(G: np.ndarray) -> float:
    """k tr(G) tr(G^-1) of a Gram matrix G (k x k): the guard's bound on its 1-norm condition number."""
    return G.shape[0] * np.trace(G) * np.trace(np.linalg.inv(G)) if len(G) else 0.0


def _expected_bound(group: batch._Group, i: int, raw_i: np.ndarray) -> float:
    """The largest guard bound of member i's step at readings raw_i, from the reference's Jacobians
    (Controller.measure, Pinocchio): what the compiled step must compare with FAST_COND_LIMIT."""
    c, nr = group.sims[i]._controller, group.nr
    _, _, J_t, J_c = c.measure(raw_i[:nr], raw_i[nr:2 * nr], 0.0)
    if group.mode in ("p_ap", "selection"):
        return max(_bound(J_t @ J_t.T), _bound(J_c @ J_c.T))
    A = np.vstack((J_c, c.E_p.T @ J_t))
    if group.slice_K is not None:  # the square form: K = [W^T J_cr; E_p^T J_tr]
        K = np.vstack((group.W.T @ J_c[:, :nr], (c.E_p.T @ J_t)[:, :nr]))
        return np.linalg.norm(K, 1) * np.linalg.norm(np.linalg.inv(K), 1)
    bounds = [_bound(A @ A.T)]
    if group.hold_any:
        bounds.append(_bound(J_t @ J_t.T))
    return max(bounds)


@pytest.mark.parametrize("scene_name, choices, mode", [
    ("jig_hand", [None], "west_asada"), ("jig_hand", [(("y",), None)], "west_asada"),
    ("peg_in_hole", [None], "p_ap"), ("peg_in_hole", [None], "selection"), ("two_robot_grasp", [None], "no_force")])
def test_the_guards_are_the_condition_bounds(monkeypatch, scene_name, choices, mode):
    """At random configurations, each row is ok exactly where its bound (computed here from the reference's
    Jacobians) is within FAST_COND_LIMIT: the limit set just above and just below one row's bound."""
    sims = _sims(scene_name, choices, mode, size=4)
    group = batch._Group(sims, [1] * len(sims))
    rng = np.random.default_rng(3)
    B, nr, k3 = len(sims), group.nr, group.k3
    theta = np.array([s._plant.read_state()[0] for s in sims]) + rng.normal(0.0, 0.3, (B, nr))
    raw = np.hstack((theta, np.zeros((B, nr)), np.zeros((B, k3)), np.ones((B, 1))))
    bounds = np.array([_expected_bound(group, i, raw[i]) for i in range(B)])
    order = np.argsort(bounds)
    assert bounds[order[-1]] > bounds[order[0]] * (1 + 1e-6), "the configurations' bounds differ"
    for limit, expected in ((bounds[order[1]] * (1 + 1e-7), bounds <= bounds[order[1]]),
                            (bounds[order[1]] * (1 - 1e-7), bounds < bounds[order[1]])):
        monkeypatch.setattr(control, "FAST_COND_LIMIT", limit)
        group._stepper = group._make_stepper()
        _step(group, raw)
        assert group.ok.tolist() == expected.tolist(), (bounds, limit, group.ok)


def _crafted(group: batch._Group, out: np.ndarray) -> batch._Group:
    """The group's stepper with an affine map whose output is `out` (W,) at every configuration."""
    group.L = np.zeros_like(group.L)
    group.b = out
    group._stepper = group._make_stepper()
    return group


def _unit(rng, n: int) -> np.ndarray:
    v = rng.normal(size=n)
    return v / np.linalg.norm(v)


@pytest.mark.parametrize("scene_name, choices, mode", [
    ("jig_hand", [None], "west_asada"), ("jig_hand", [(("y",), None)], "west_asada"),
    ("peg_in_hole", [None], "west_asada"), ("peg_in_hole", [None], "p_ap")])
def test_singular_and_not_finite_rows_are_refused(scene_name, choices, mode):
    """An essential motion (or, under p_ap, a contact row) that repeats another row of A (a singular A A^T
    or K), nearly repeats it (cond about 1e8), repeats it to 1e-9 (numerically singular) and a map output
    not finite, or readings not finite: not ok; the map's own output ok."""
    sims = _sims(scene_name, choices, mode, size=1)
    rng = np.random.default_rng(5)
    group = batch._Group(sims, [1])
    nr, n, k3, a = group.nr, group.n, group.k3, group.slice_A.start
    theta = np.array(sims[0]._plant.read_state()[0])
    raw = np.concatenate((theta, np.zeros(nr + k3), [1.0]))[None]
    z = group.kin.features(theta[None])
    base = (z @ group.L + group.b)[0]
    assert _step(_crafted(batch._Group(sims, [1]), base.copy()), raw), "the map's own output passes"
    if mode == "p_ap":  # the rows p_ap inverts: J_c J_c^T (and J_t J_t^T)
        first, second = a, a + n
    else:  # A = [J_c; M]: M's first row against J_c's first
        first, second = a, a + k3 * n
    square = group.slice_K is not None and mode != "p_ap"
    for what, scale in (("singular", 0.0), ("nearly singular", 1e-4), ("numerically singular", 1e-9)):
        out = base.copy()
        row = out[first:first + n]
        out[second:second + n] = row * (1 + scale) if scale == 1e-9 else row + scale * np.linalg.norm(row) * _unit(rng, n)
        if what == "numerically singular":
            out[second:second + n] += 1e-12
        if square:  # the square form inverts K, whose last row is M_r and first W^T J_cr
            K = group.slice_K.start
            krow = out[K:K + nr]
            out[K + (nr - 1) * nr:K + nr * nr] = (krow * (1 + 1e-15) if scale == 1e-9 else
                                                  krow + scale * 1e-4 * np.linalg.norm(krow) * _unit(rng, nr))
        assert not _step(_crafted(batch._Group(sims, [1]), out), raw), what
    out = base.copy()
    out[second] = np.nan
    assert not _step(_crafted(batch._Group(sims, [1]), out), raw), "not finite"
    assert not _step(_crafted(batch._Group(sims, [1]), base.copy()), raw * np.nan), "readings not finite"


def test_the_loose_hold_refuses_a_singular_J_t():
    """The hold of the arbitrary directions inverts J_t J_t^T: a J_t of repeated rows is refused."""
    sims = _sims("jig_hand", [(("y",), None)], size=1)
    group = batch._Group(sims, [1])
    assert group.hold_all
    theta = np.array(sims[0]._plant.read_state()[0])
    raw = np.concatenate((theta, np.zeros(group.nr + group.k3), [1.0]))[None]
    out = (group.kin.features(theta[None]) @ group.L + group.b)[0]
    t0, n = group.kin._slices[1].start, group.n
    out[t0 + 2 * n:t0 + 3 * n] = out[t0:t0 + n]  # J_t's angle row repeats its x row
    assert not _step(_crafted(group, out), raw)


def test_a_row_past_a_guard_keeps_its_state_and_the_others_commit():
    """commit(b) takes the new state of the rows that are ok only; the row past its guard keeps its own."""
    sims = _sims("jig_hand", [None], size=3)
    group = batch._Group(sims, [1] * 3)
    nr, k3 = group.nr, group.k3
    theta = np.array([s._plant.read_state()[0] for s in sims])
    raw = np.hstack((theta, np.zeros((3, nr + k3)), np.ones((3, 1))))
    raw[1, 0] = np.nan
    before = {name: value.copy() for name, value in group.state.items()}
    assert not _step(group, raw) and group.ok.tolist() == [True, False, True]
    assert not group._commit(3, 0)
    assert group.figures[:, -1].tolist() == [1.0, 0.0, 1.0], "the step counted in the committed rows' figures only"
    st = group.state
    assert np.array_equal(st["theta_d"][1], before["theta_d"][1]) and st["steps"][1] == before["steps"][1]
    assert np.array_equal(st["theta_d"][[0, 2]], group.new["theta_d"][[0, 2]])
    assert np.array_equal(st["steps"][[0, 2]], before["steps"][[0, 2]] + 1)


# --------------------------------------------------------------------------------- interface
def test_wrong_buffers_are_refused_with_their_names(kernel):
    group = batch._Group(_sims("jig_hand", [None, (("y",), None)], size=3), [1] * 3)
    arrays, *dimensions = group._stepper_arguments()
    at = batch.STEPPER_ARRAYS.index("theta_d")
    wrong = arrays[:at] + (arrays[at][:, :2].copy(),) + arrays[at + 1:]
    with pytest.raises(ValueError, match="theta_d has"):
        kernel.Stepper(wrong, *dimensions)
    at = batch.STEPPER_ARRAYS.index("tau")
    read_only = arrays[at].copy()
    read_only.flags.writeable = False
    with pytest.raises((ValueError, BufferError)):
        kernel.Stepper(arrays[:at] + (read_only,) + arrays[at + 1:], *dimensions)
    with pytest.raises(ValueError, match="_lockstep.Stepper: (inconsistent dimensions|a block lies outside)"):
        kernel.Stepper(arrays, dimensions[0], dimensions[1] + 1, *dimensions[2:])
    stepper = kernel.Stepper(arrays, *dimensions)
    B, RW = len(group.sims), group.raw_width
    with pytest.raises(ValueError, match="bind_rows first"):
        stepper.control(np.zeros((B, RW)), B, 0)
    with pytest.raises(ValueError, match="rows must be"):
        stepper.bind_rows(np.zeros((2, B, group.width)))
    stepper.bind_rows(np.zeros((2, B, group.width + 3)))
    with pytest.raises(ValueError, match="raw has"):
        stepper.control(np.zeros((B, RW - 1)), B, 0)
    with pytest.raises(ValueError, match="raw has 3 numbers"):
        stepper.control([0.0, 0.0, 0.0], B, 0)
    with pytest.raises(ValueError, match="s = 2 outside"):
        stepper.control(np.zeros((B, RW)), B, 2)
    with pytest.raises(ValueError, match="b = 4 outside"):
        stepper.commit(4, 0)
    with pytest.raises(TypeError):
        stepper.control(np.zeros((B, RW)))
    assert kernel.ABI == compiled.ABI
    assert len(batch.STEPPER_ARRAYS) == len(arrays)


def test_readings_as_a_list_or_a_buffer_step_alike():
    """The plants' readings as one flat list (the loose plants') or an array (a shared space's): the same step."""
    sims = _sims("peg_in_hole", [None], size=2)
    group = batch._Group(sims, [1] * 2)
    nr, k3 = group.nr, group.k3
    theta = np.array([s._plant.read_state()[0] for s in sims])
    raw = np.hstack((theta, np.full((2, nr), 0.1), np.ones((2, k3)), np.ones((2, 1))))
    _step(group, raw)
    rows, tau = group.rows.copy(), group.tau.copy()
    group._control(raw.ravel().tolist(), 2, 0)
    assert np.array_equal(group.rows, rows) and np.array_equal(group.tau, tau)
    group._control([*raw[0].tolist()], 1, 0)  # a prefix of the group: the rows still stepping
    assert np.array_equal(group.rows[0, 0], rows[0, 0])


@pytest.mark.parametrize("what, scene_name, mode", [
    ("J_t's columns' form", f"{SCENES}/arm2_surface.toml", "p_ap"),
    ("J_t's columns' form in the loose hold", f"{SCENES}/two_link_arm_holds_bar.toml", "west_asada"),
    ("W at each step", f"{SCENES}/arm4_passive_wrist_peg.toml", "west_asada")])
def test_the_general_forms_refuse_a_singular_matrix(what, scene_name, mode):
    """The inverses the general forms add are guarded as the others: the two joints that move a 2-joint
    arm's end effector given equal columns of J_t (its S^T S singular), or a passive wrist's column of J_c
    made a multiple of the hole's slide (its Householder R singular): not ok; the map's own output ok."""
    choices = [(("x",), None)] if "hold" in what else [None]
    sims = _sims(scene_name, choices, mode, size=1)
    group = batch._Group(sims, [1])
    n, nr, k3 = group.n, group.nr, group.k3
    theta = np.array(sims[0]._plant.read_state()[0])
    raw = np.concatenate((theta, np.zeros(nr + k3), [1.0]))[None]
    base = (group.kin.features(theta[None]) @ group.L + group.b)[0]
    assert _step(_crafted(batch._Group(sims, [1]), base.copy()), raw), "the map's own output passes"
    out = base.copy()
    if "W" in what:
        assert sorted(group.passive_cols[0].tolist()) == [nr - 1, n - 1]  # the wrist and the hole's slide
        a0 = group.slice_A.start
        for r in range(k3):
            out[a0 + r * n + nr - 1] = 2.0 * out[a0 + r * n + n - 1]
    else:
        columns = group.kin.task_columns
        assert len(columns) == 2 < nr or len(columns) == nr == 2, columns
        t0 = group.kin._slices[1].start
        for i in range(3):
            out[t0 + i * n + columns[1]] = out[t0 + i * n + columns[0]]
    assert not _step(_crafted(batch._Group(sims, [1]), out), raw), what

"""The compiled motion loop (hybridviz/sim/_lockstep.c) against the numpy path it replaces.

``_Group._essential_motion`` (numpy, checked against ``Controller.update``'s SVD filters in
tests/test_batch.py) is the reference: at random configurations of every scene whose groups take the
closed form (square K, the Gram form of one choice, mixed choices with padding, the loose hold of some
or all members, contact lost on some rows), the compiled loop gives the same theta_d and torques to
rounding and the same guard verdicts, including rows made singular, ill-conditioned or not finite.
The whole runs, compiled and not, are checked against simulations stepped alone in test_batch.py.
"""

from __future__ import annotations

import numpy as np
import pytest

from hybridviz.sim import batch, compiled
from hybridviz.analysis import Settings
from hybridviz.scene import load_scene
from hybridviz.sim.plant import Simulation


@pytest.fixture(autouse=True)
def kernel():
    assert compiled.lockstep is not None, "hybridviz.sim._lockstep is not built: pip install -e . with a C compiler"
    return compiled.lockstep


def _group(scene_name: str, choices: list) -> batch._Group:
    scene = load_scene(scene_name)
    base = Settings.from_scene(scene)
    sims = []
    for i in range(max(8, len(choices))):
        choice = choices[i % len(choices)]
        settings = base if choice is None else base.with_names(scene, position=choice[0], force=choice[1])
        sims.append(Simulation(scene, "west_asada", settings=settings))
    for sim in sims:
        sim.step(5)
    return batch._Group(sims, [1] * len(sims))


def _inputs(group: batch._Group, rng, contact: np.ndarray) -> tuple:
    """What _control hands the motion loop, at configurations perturbed from the simulations' own."""
    B, nr = len(group.sims), group.nr
    theta = np.array([sim._plant.read_state()[0] for sim in group.sims]) + rng.normal(0.0, 0.05, (B, nr))
    raw = np.hstack((theta, rng.normal(0.0, 0.3, (B, nr)), rng.normal(0.0, 1.0, (B, group.k3)), contact[:, None]))
    st = group._prefix(B)
    st["theta_d"][...] += rng.normal(0.0, 0.02, st["theta_d"].shape)
    group.fresh = True
    z = group.kin.features(theta)
    out = z @ group.L + group.b
    q, pose, J_t, *_ = group.kin.unpack(theta, out, z)
    qd = group._rates(out, raw[:, nr:2 * nr])
    _, error_pose, v_r = group._target(st, pose, {})
    return st, out, q, qd, raw, J_t, v_r, error_pose


def _both(group, st, out, q, qd, raw, J_t, v_r, error_pose):
    nr = group.nr
    group.everyone_in_contact = bool(raw[:, -1].all())
    numpy = group._essential_motion(st, out, q, qd, raw[:, :nr], raw[:, nr:2 * nr], J_t, v_r, error_pose,
                                    raw[:, -1:])
    compiled = group._compiled_motion(st, out, q, qd, raw, v_r, error_pose)
    return numpy, compiled


def _assert_agree(numpy, compiled, what: str) -> None:
    (theta_d, tau, ok), (theta_d_c, tau_c, ok_c) = numpy, compiled
    assert np.array_equal(np.broadcast_to(ok, ok_c.shape), ok_c), f"{what}: guards {ok} against {ok_c}"
    assert np.allclose(theta_d_c[ok_c], theta_d[ok_c], rtol=0, atol=1e-12), what
    scale = max(1.0, float(np.abs(tau[ok_c]).max(initial=0.0)))
    assert np.allclose(tau_c[ok_c], tau[ok_c], rtol=0, atol=1e-10 * scale), what


def _unit(rng, n: int) -> np.ndarray:
    v = rng.normal(size=n)
    return v / np.linalg.norm(v)


CASES = [
    ("jig_hand", [None], "square"),  # x and y essential: K = [W^T J_cr; M_r] is square
    ("jig_hand", [(("y",), None)], "gram"),  # one essential motion: the Gram form, every member holds
    ("jig_hand", [None, (("y",), None)], "mixed"),  # padding, the hold of some members
    ("jig_hand", [(("x",), ()), (("phi", "x"), None), (("y",), None)], "mixed"),
    ("peg_in_hole", [None, ((), ("fx",)), (("y",), None)], "mixed"),
    ("two_robot_grasp", [None], None),
    ("two_robot_grasp", [None, (("phi",), ("mz",)), (("y", "x"), ("fx", "fy"))], "mixed"),
]


@pytest.mark.parametrize("scene_name, choices, form", CASES)
def test_compiled_motion_equals_the_numpy_path(scene_name, choices, form):
    group = _group(scene_name, choices)
    assert group.fast_motion
    if form is not None:
        assert {"square": group.slice_K is not None and not group.mixed,
                "gram": group.slice_K is None and not group.mixed and group.hold_all,
                "mixed": group.mixed and group.hold_any}[form], form
    rng = np.random.default_rng(3)
    B = len(group.sims)
    for trial in range(20):
        contact = np.ones(B) if trial % 2 else (rng.random(B) > 0.3).astype(float)
        numpy, compiled = _both(group, *_inputs(group, rng, contact))
        assert compiled[2].any(), "some rows pass the guard"
        _assert_agree(numpy, compiled, f"{scene_name} {choices} trial {trial}")


@pytest.mark.parametrize("scene_name, choices", [("jig_hand", [None]), ("jig_hand", [None, (("y",), None)]),
                                                 ("peg_in_hole", [None, ((), ("fx",))])])
def test_rows_past_the_guard_are_refused_by_both(scene_name, choices):
    """A row of the map's output not finite, one whose essential motion repeats a contact row (a
    singular A A^T or K), one nearly so (cond about 1e8) and one numerically singular (equal to 1e-9,
    where numpy's inverse is noise and its trace can come out negative): not ok on both paths; the
    other rows as before."""
    group = _group(scene_name, choices)
    rng = np.random.default_rng(5)
    st, out, q, qd, raw, J_t, v_r, error_pose = _inputs(group, rng, np.ones(len(group.sims)))
    n, k3, a = group.n, group.k3, group.slice_A.start
    out = out.copy()
    out[0, group.slice_A] = np.nan  # A = [J_c; M]
    if group.slice_K is not None:
        out[0, group.slice_K] = np.nan
    M = a + k3 * n  # the first essential motion's row of A (a member that holds it: row 1 or 2)
    bad = [i for i in range(1, len(group.sims)) if not group.mixed or st["keep_A"][i, k3, 0]][:3]
    assert len(bad) == 3
    out[bad[0], M:M + n] = out[bad[0], a:a + n]  # repeats J_c's first row: singular
    row = out[bad[1], a:a + n]  # nearly repeats it: cond(A A^T) about 1e8 > FAST_COND_LIMIT
    out[bad[1], M:M + n] = row + 1e-4 * np.linalg.norm(row) * _unit(rng, n)
    row = out[bad[2], a:a + n]  # numerically singular: numpy's inverse of A A^T is noise
    out[bad[2], M:M + n] = row * (1 + 1e-9) + 1e-12
    if group.slice_K is not None:  # the square form inverts K: its last row is M_r
        K = group.slice_K.start
        nr = group.nr
        out[bad[0], K + (nr - 1) * nr:K + nr * nr] = out[bad[0], K:K + nr]
        row = out[bad[1], K:K + nr]
        out[bad[1], K + (nr - 1) * nr:K + nr * nr] = row + 1e-8 * np.linalg.norm(row) * _unit(rng, nr)
        out[bad[2], K + (nr - 1) * nr:K + nr * nr] = out[bad[2], K:K + nr] * (1 + 1e-15)
    numpy, compiled = _both(group, st, out, q, qd, raw, J_t, v_r, error_pose)
    assert not compiled[2][0] and not compiled[2][bad].any()
    assert compiled[2][[i for i in range(len(group.sims)) if i not in (0, *bad)]].all()
    _assert_agree(numpy, compiled, "rows past the guard")


def test_wrong_buffers_are_refused_with_their_names(kernel):
    group = _group("jig_hand", [None, (("y",), None)])
    rng = np.random.default_rng(2)
    st, out, q, qd, raw, J_t, v_r, error_pose = _inputs(group, rng, np.ones(len(group.sims)))
    group.everyone_in_contact = True
    with pytest.raises(ValueError, match="theta_d has"):
        group._compiled_motion({**st, "theta_d": st["theta_d"][:, :2].copy()}, out, q, qd, raw, v_r, error_pose)
    with pytest.raises(ValueError, match="raw has"):
        group._compiled_motion(st, out, q, qd, raw[:-1], v_r, error_pose)
    with pytest.raises(ValueError, match="not C-contiguous"):
        group._compiled_motion(st, out[:, ::2], q, qd, raw, v_r, error_pose)
    with pytest.raises(TypeError):
        kernel.essential_motion(out)
    assert kernel.ABI == compiled.ABI


WHOLE = [
    ("jig_hand", [None], "west_asada"),  # the square K, J_c^T M_f in the map
    ("jig_hand", [None, (("y",), None), (("x",), ())], "west_asada"),  # mixed: M_fT per simulation
    ("jig_hand", [(("y",), None), None], "no_force"),
    ("peg_in_hole", [None, (("y",), None)], "west_asada"),  # a residual angle in the closure violation
    ("two_robot_grasp", [(None, ()), (("phi",), ())], "west_asada"),  # no virtual joints; M_f = 0
]


@pytest.mark.parametrize("scene_name, choices, mode", WHOLE)
def test_the_compiled_step_equals_the_numpy_one(scene_name, choices, mode):
    """_lockstep.control against _Group._control on the numpy path: the new state, ok, the torques and
    the step's row, at random states: first steps (x0 from the pose, no force reading yet), a target
    offset followed at its rate limit or snapped, contact lost on some rows, torques past the limits next
    to a row that is not finite (which does not stop the others' clipping)."""
    scene = load_scene(scene_name)
    base = Settings.from_scene(scene)
    sims = []
    for i in range(8):
        choice = choices[i % len(choices)]
        settings = base if choice is None else base.with_names(scene, position=choice[0], force=choice[1])
        sims.append(Simulation(scene, mode, settings=settings))
    for sim in sims:
        sim.step(5)
    group = batch._Group(sims, [1] * len(sims))
    assert group._whole_step is not None, "the compiled step covers this group"
    rng = np.random.default_rng(9)
    B, nr, k3 = len(sims), group.nr, group.k3
    group.rows = np.zeros((2, B, group.width + 3))
    for trial in range(12):
        st = group._prefix(B)
        st["theta_d"][...] += rng.normal(0.0, 0.02, st["theta_d"].shape)
        st["integral"][...] = rng.normal(0.0, 0.1, st["integral"].shape)
        st["steps"][...] = rng.integers(0, len(group.path) + 50, B)
        group.fresh = bool(trial % 3 == 0)
        st["first"][...] = group.fresh & (rng.random(B) < 0.5)
        st["x0"][...] = np.where(rng.random((B, 1)) < 0.3, np.nan, rng.normal(0.0, 0.01, (B, 3)) + 0.3)
        if not group.fresh:
            st["x0"][...] = np.nan_to_num(st["x0"], nan=0.3)
        group.dragging = bool(trial % 2)
        st["offset"][...] = st["applied"] + rng.normal(0.0, 0.01, (B, 3)) * (rng.random((B, 1)) < 0.7)
        theta = np.array([s._plant.read_state()[0] for s in sims]) + rng.normal(0.0, 0.05, (B, nr))
        contact = np.ones(B) if trial % 4 else (rng.random(B) > 0.3).astype(float)
        raw = np.hstack((theta, rng.normal(0.0, 0.5, (B, nr)), rng.normal(0.0, 10.0, (B, k3)), contact[:, None]))
        if trial % 5 == 4:  # large requests: torques past the joints' limits, and one row not finite
            raw[:, nr:2 * nr] *= 200.0
            raw[0, 0] = np.nan
        before = {name: value.copy() for name, value in st.items() if isinstance(value, np.ndarray)}
        new_c, ok_c, tau_c = group._compiled_control(st, raw, group.rows[0])
        whole, group._whole_step = group._whole_step, None
        try:
            new, ok, tau = group._control(st, raw, group.rows[1])
        finally:
            group._whole_step = whole
        assert all(np.array_equal(st[name], value, equal_nan=True) for name, value in before.items()), "inputs kept"
        what = f"{scene_name} {mode} trial {trial}"
        assert np.array_equal(ok_c, np.broadcast_to(ok, ok_c.shape)), what
        assert ok_c.any(), what
        assert new_c.keys() == new.keys(), what
        for name, value in new.items():
            if np.ndim(value) == 0:  # first: False
                assert new_c[name] == value, (what, name)
                continue
            assert np.allclose(new_c[name][ok_c], value[ok_c], rtol=1e-12, atol=1e-12), (what, name)
        scale = max(1.0, float(np.abs(tau[ok_c]).max()))
        assert np.allclose(tau_c[ok_c], tau[ok_c], rtol=0, atol=1e-10 * scale), what
        rows_c, rows = group.rows[0][ok_c], group.rows[1][ok_c]
        assert np.allclose(rows_c, rows, rtol=1e-11, atol=1e-10 * scale), (what, np.argwhere(~np.isclose(rows_c, rows)))
        if trial % 5 == 4:  # the others clipped all the same
            assert not ok_c[0] and rows[:, -2].any(), "some torques were clipped (saturation bits)"


def test_groups_the_compiled_step_does_not_cover_take_the_numpy_one():
    """A force filter that is not constant (the grasp's one essential force of three wrench rows), a
    mode with no closed form (p_ap): _control's numpy path, the motion loop compiled where it applies."""
    scene = load_scene("two_robot_grasp")
    group = batch._Group([Simulation(scene, "west_asada") for _ in range(3)], [1] * 3)
    assert group._whole_step is None and group.fast_motion and group._compiled is not None
    group = batch._Group([Simulation(load_scene("jig_hand"), "p_ap") for _ in range(3)], [1] * 3)
    assert group._whole_step is None and not group.fast_motion

"""Figure 7 as SVG text: well formed, every block and signal labelled, the filters with their
equations, and each signal showing the number of a real simulation record it stands for."""

from __future__ import annotations

import re
import xml.etree.ElementTree as ElementTree
from types import SimpleNamespace

import numpy as np
import pytest

from hybridviz import figure7
from hybridviz.scene import load_scene
from hybridviz.sim.plant import Simulation

SVG = "{http://www.w3.org/2000/svg}"


def _parse(svg: str):
    root = ElementTree.fromstring(svg)
    assert root.tag == f"{SVG}svg"
    return root


def _signal_values(root) -> dict[str, str]:
    """The value line of each signal's label (the second tspan), by signal name."""
    out = {}
    for element in root.iter(f"{SVG}text"):
        name = element.get("data-signal")
        if name in ("t", "contact"):
            out[name] = element.text
        elif name:
            out[name] = list(element.iter(f"{SVG}tspan"))[1].text
    return out


def _numbers(text: str) -> list[float]:
    return [float(t) for t in re.findall(r"[-+]?\d+(?:\.\d+)?(?:e[-+]?\d+)?", text.replace("−", "-"))]


def test_the_diagram_has_every_block_the_reading_notes_reconstruct_and_the_filters_equations():
    root = _parse(figure7.figure7_svg())
    blocks = {g.get("data-block"): "".join(g.itertext()) for g in root.iter(f"{SVG}g") if g.get("data-block")}
    for name in ("reference", "selection", "F_p", "position_loop", "plant", "sensors", "force_target", "J_cT",
                 "F_f", "gravity", "position_sum", "force_sum", "torque_sum"):
        assert name in blocks, f"Figure 7 lacks the block {name}"
    assert "eq. (29)" in blocks["F_p"] and "P_ap (jP_ep P_ap)⁺ jP_ep" in blocks["F_p"]
    assert "eq. (30)" in blocks["F_f"] and "P_af (jP_ef P_af)⁺ jP_ef" in blocks["F_f"]
    assert "g(θ)" in blocks["gravity"] and "E_p" in blocks["selection"]
    shown = _signal_values(root)
    assert set(shown) == set(figure7.SIGNALS), "a signal has no label on the diagram"
    assert all(figure7.NO_VALUE in value for value in shown.values()), "a value is shown with no run"
    assert root.get("data-running") == "false"


def test_each_signal_shows_its_number_of_a_real_simulation_record():
    scene = load_scene("jig_hand")
    sim = Simulation(scene)
    sim.step(300)
    record = sim.last_record
    values = figure7.record_values(record, ("x", "y"), ("fy",))
    root = _parse(figure7.figure7_svg(values, running=True))
    shown = _signal_values(root)
    assert root.get("data-running") == "true"
    expected = {
        "x_r": record.ee_target, "x": [*record.ee_position, record.ee_angle], "e": record.essential_error,
        "theta": record.q, "f_c": record.force_target, "f_m": record.contact_force, "tau": record.tau,
    }
    for name, want in expected.items():
        got = np.array(_numbers(shown[name]))
        want = np.asarray(want, float)
        assert got.shape == want.shape, f"{name}: {shown[name]} for {want}"
        assert np.all(np.abs(got - want) <= 5e-3 * np.abs(want) + 1e-12), f"{name}: {shown[name]} is not {want}"
    assert shown["e"].startswith("x ") and ", y " in shown["e"], "the essential error is not named by its axes"
    assert shown["t"] == f"t = {record.t:.3g} s" and shown["contact"] == "contact: yes"
    assert record.in_contact and abs(record.contact_force[1] + 20.0) < 5.0  # the diagram shows a held contact


@pytest.mark.parametrize("value", ["<script>alert(1)</script>", "a & b", '"><g onload="x">'])
def test_values_are_text_not_markup(value):
    svg = figure7.figure7_svg({"tau": value, "contact": value})
    root = _parse(svg)
    assert not any(e.tag.endswith(("script", "foreignObject")) for e in root.iter())
    assert not any(k.startswith("on") for e in root.iter() for k in e.attrib)
    assert value in _signal_values(root)["tau"]


def test_numbers_have_three_significant_digits_and_a_true_minus_sign():
    assert figure7.number(-0.012345) == "−0.0123"
    assert figure7.number(1e-14) == "0"
    assert figure7.vector([1.0, -20.0, 12345.0]) == "(1, −20, 1.23e+04)"
    assert figure7.named([0.001, -0.5], ("x", "y")) == "x 0.001, y −0.5"
    assert figure7.named([1.0, 2.0], ("x",)) == "(1, 2)"  # names that do not match the values: unnamed
    record = SimpleNamespace(t=0.5, q=np.zeros(5), qd=np.zeros(5), ee_target=np.array([1.0, 2.0, 0.5]),
                             ee_position=np.array([1.0, 2.0]), ee_angle=0.5, essential_error=np.zeros(0),
                             contact_force=np.zeros(3), force_target=np.zeros(3), tau=np.zeros(5), in_contact=False)
    assert figure7.record_values(record)["e"] == figure7.NO_VALUE  # no essential motion: nothing to show

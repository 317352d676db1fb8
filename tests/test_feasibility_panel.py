"""The Feasibility folder's drawing, without a browser: the map's image is one pixel per sampled cell in
the colour of its value (decoded by Pillow, an independent PNG reader), the current configuration is
ringed where its end effector is, and the table's rows carry the core's verdicts."""

from __future__ import annotations

import base64
import io
import re

import numpy as np
from PIL import Image

from hybridviz.analysis import Settings
from hybridviz.feasibility import feasibility_map, feasibility_table
from hybridviz.mechanism import Mechanism
from hybridviz.scene import load_scene
from hybridviz.ui.feasibility import UNREACHABLE, VIRIDIS, colors_of, map_svg, png, table_html


def test_colours_run_from_the_scale_start_to_its_end_and_zero_is_marked():
    values = np.array([0.0, 1e-6, 0.5, 1.0, 2.0])
    rgb = colors_of(values, top=1.0)
    assert tuple(rgb[0]) == UNREACHABLE
    assert np.abs(rgb[1].astype(int) - VIRIDIS[0]).max() <= 1
    assert tuple(rgb[2]) == tuple(VIRIDIS[2].astype(int))  # the middle stop
    assert tuple(rgb[3]) == tuple(VIRIDIS[-1].astype(int)) == tuple(rgb[4])  # clipped at the top


def test_png_is_read_back_by_pillow():
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, size=(7, 5, 4), dtype=np.uint8)
    decoded = np.asarray(Image.open(io.BytesIO(png(image))).convert("RGBA"))
    assert np.array_equal(decoded, image)


def test_the_map_image_has_each_sample_in_its_cell_and_the_current_one_ringed():
    scene = load_scene("jig_hand")
    mechanism = Mechanism(scene)
    result = feasibility_map(mechanism, mechanism.q_start, Settings.from_scene(scene), max_samples=200)
    positions = np.array([s.position for s in result.samples])
    values = np.array([s.value for s in result.samples])
    svg = map_svg(positions, values, result.cell, [(0.5, 0.1), (0.6, 0.1)], "x, y")
    data = re.search(r'href="data:image/png;base64,([^"]+)"', svg).group(1)
    image = np.asarray(Image.open(io.BytesIO(base64.b64decode(data))).convert("RGBA"))
    keys = np.floor(positions / result.cell + 0.5).astype(int)
    lo, hi = keys.min(axis=0), keys.max(axis=0)
    assert image.shape[:2] == (hi[1] - lo[1] + 1, hi[0] - lo[0] + 1)
    colours = colors_of(values, values.max())
    for (kx, ky), colour in zip(keys, colours):
        assert tuple(image[hi[1] - ky, kx - lo[0]]) == (*colour, 255)  # y up: the top row is the highest cell
    assert np.count_nonzero(image[..., 3]) == len(set(map(tuple, keys)))  # nothing drawn where nothing was sampled
    # The ring: at the current end effector's cell centre on the picture.
    x, y = (float(v) for v in re.search(r'<circle data-current cx="([-\d.]+)" cy="([-\d.]+)"', svg).groups())
    ix, iy = (float(v) for v in re.search(r'<image x="([-\d.]+)" y="([-\d.]+)"', svg).groups())
    width = float(re.search(r'<image [^>]*width="([\d.]+)"', svg).group(1))
    scale = width / image.shape[1]
    p = mechanism.end_effector_pose(mechanism.q_start)[0]
    assert abs(ix + (p[0] / result.cell - (lo[0] - 0.5)) * scale - x) < 0.1
    assert abs(iy + ((hi[1] + 0.5) - p[1] / result.cell) * scale - y) < 0.1
    assert "data-run-path" in svg


def test_the_table_rows_carry_the_core_verdicts_and_one_click_handler():
    scene = load_scene("jig_hand")
    mechanism = Mechanism(scene)
    settings = Settings.from_scene(scene)
    table = feasibility_table(mechanism, mechanism.q_start, settings)
    text = table_html(table, (settings.essential_position, settings.essential_force), "uuid-1")
    rows = re.findall(r'<tr data-row="(\d+)" data-position="([^"]*)" data-force="([^"]*)" data-verdict="(\w+)"', text)
    assert [(int(i), p, f, v) for i, p, f, v in rows] == [
        (i + 1, " ".join(r.position), " ".join(r.force), "feasible" if r.feasible else "infeasible")
        for i, r in enumerate(table.rows)]
    assert text.count("data-current") == 1 and text.count("onclick=") == 1
    assert f'{sum(r.feasible for r in table.rows)} of 64 choices are feasible' in text

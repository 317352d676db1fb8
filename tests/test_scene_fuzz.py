"""Fuzz the scene loader (issue 20): mutations of valid scene files, including the inputs that once gave
tracebacks. Loading a scene (reading, parsing, building and checking its mechanism) either succeeds or
raises one of the project's errors, whose message is one line naming the file and the field (or the
place in the text), and no case takes more than a few seconds."""

import re
import tempfile
import time
from pathlib import Path

from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from hybridviz.errors import HybridvizError
from hybridviz.mechanism import Mechanism
from hybridviz.scene import discover, load_scene

HERE = Path(__file__).resolve().parent / "scenes"
SEEDS = [p.read_bytes() for p in sorted(discover().values())] + [
    (HERE / f"{name}.toml").read_bytes() for name in ("inclined_hole", "inclined_surface", "two_link_arm_holds_bar")]
HOSTILE = [b"1e300", b"-1e300", b"0", b"-0.0", b"1e-12", b"1e9", b"1000000000", b"nan", b"inf", b"-inf",
           b"9" * 400, b"9" * 5000, b"true", b'"x"', b'""', b"[]", b"{}", b"[" * 3000 + b"]" * 3000,
           b"[[1, 2], [3]]", b"\"\xe9t\xe9\"", b"\x00", b"-1", b"3.141592653589793", b"62.8", b"1e-5"]
NUMBER = re.compile(rb"-?\d+(\.\d+)?(e-?\d+)?")
# A message names where the problem is: a field, or a place in the text of the file.
WHERE = re.compile(r"field '[^']+'|not valid TOML|not UTF-8 text|cannot read the file|larger than")


@st.composite
def mutated_scene(draw) -> bytes:
    data = draw(st.sampled_from(SEEDS))
    for _ in range(draw(st.integers(1, 3))):
        kind = draw(st.sampled_from(("number", "number", "number", "delete", "duplicate", "bytes", "key")))
        if kind == "number":
            spans = [m.span() for m in NUMBER.finditer(data)]
            start, end = draw(st.sampled_from(spans))
            data = data[:start] + draw(st.sampled_from(HOSTILE)) + data[end:]
        elif kind == "delete":
            start = draw(st.integers(0, len(data) - 1))
            data = data[:start] + data[start + draw(st.integers(1, 40)):]
        elif kind == "duplicate":
            lines = data.split(b"\n")
            i = draw(st.integers(0, len(lines) - 1))
            data = b"\n".join(lines[:i + 1] + [lines[i]] + lines[i + 1:])
        elif kind == "bytes":
            start = draw(st.integers(0, len(data)))
            data = data[:start] + draw(st.binary(min_size=1, max_size=4)) + data[start:]
        else:  # a known key where it does not belong, or an unknown one
            key = draw(st.sampled_from((b"closure_limit = 0.0", b"dt = 0.05", b"mass = -1", b"velocity = [1e9, 0]",
                                        b"friction = 1e300", b"iterations = 0", b"bogus = 1", b"depth = 1e-9")))
            lines = data.split(b"\n")
            i = draw(st.integers(0, len(lines)))
            data = b"\n".join(lines[:i] + [key] + lines[i:])
    return data


JIG = SEEDS[0]
assert b'title = "Jig hand on a surface"' in JIG


def _jig(old: bytes, new: bytes) -> bytes:
    assert old in JIG
    return JIG.replace(old, new, 1)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(data=mutated_scene())
# The inputs of issue 20, item 6, and of issue 18, item 5, each once for certain.
@example(data=_jig(b"length = 1.0", b"length = 1e300"))
@example(data=_jig(b"contact_force = [0.0, -20.0, 0.0]", b"contact_force = [0.0, -1e300, 0.0]"))
@example(data=JIG + b"\n[control]\niterations = 0\n")
@example(data=JIG + b"\n[control]\niterations = 1e9\n")
@example(data=b"dt = 1e-12\n" + JIG)
@example(data=_jig(b"Jig hand on a surface", "Main gabarit à surface".encode("latin-1")))
@example(data=_jig(b"dr = [0.02, 0.01, 0.0]", b"dr = " + b"[" * 5000 + b"]" * 5000))
@example(data=_jig(b"length = 1.0", b"length = " + b"9" * 5000))
@example(data=_jig(b"point = [0.0, 0.0]\ndirection", b"point = [0.0, -0.5]\ndirection"))
def test_loading_a_mutated_scene_gives_a_scene_or_one_line_naming_file_and_field(data):
    with tempfile.TemporaryDirectory() as directory:
        path = Path(directory) / "mutated.toml"
        path.write_bytes(data)
        start = time.monotonic()
        try:
            Mechanism(load_scene(path))
        except HybridvizError as exc:
            text = str(exc)
            assert text.startswith(f"{path}: "), text
            assert "\n" not in text and WHERE.search(text), text
        assert time.monotonic() - start < 10.0, "loading one scene took more than a few seconds"

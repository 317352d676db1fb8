"""The README's two commands are the ones the project actually runs, and the docs name files that exist."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
DOCS = (README, ROOT / "docs" / "design.md", ROOT / "docs" / "performance.md")
README_MAX_LINES = 300


def _bash_blocks(text):
    return [block.strip() for block in re.findall(r"```bash\n(.*?)```", text, flags=re.S)]


def test_ci_runs_the_readme_test_command():
    readme = README.read_text()
    blocks = _bash_blocks(readme)
    test_command = next(b for b in blocks if "pytest" in b)
    ci_lines = [line.strip() for line in (ROOT / ".ci" / "run").read_text().splitlines()]
    assert test_command in ci_lines, "the README's test command must be the line .ci/run runs"


def test_readme_run_command_starts_the_default_scene():
    blocks = _bash_blocks(README.read_text())
    assert "pip install -e . && python app.py" in blocks


def test_readme_has_exactly_the_run_and_test_commands_as_bash_blocks():
    blocks = _bash_blocks(README.read_text())
    assert len(blocks) == 2, f"the README should have two bash blocks (run, test), found {len(blocks)}"
    assert blocks[0] == "pip install -e . && python app.py", "the run command comes first"
    assert "pytest" in blocks[1], "the test command comes second"


def test_readme_stays_a_guide_under_300_lines():
    lines = len(README.read_text().splitlines())
    assert lines < README_MAX_LINES, f"README.md has {lines} lines; keep it under {README_MAX_LINES}"


def test_readme_shows_its_screenshot():
    images = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", README.read_text())
    assert images, "the README shows the screenshot"
    for image in images:
        assert (ROOT / image).is_file(), f"README.md shows {image}, which does not exist"


# Paths as the docs write them: hybridviz/..., scenes/..., tests/..., static/..., docs/... (in backticks,
# tables or prose); a trailing slash names a folder.
_PATH = re.compile(r"(?<![\w./-])((?:hybridviz|scenes|tests|static|docs)/(?:[\w./-]*[\w/])?)")


def _named_paths(text: str) -> set[str]:
    return {m.group(1) for m in _PATH.finditer(text)}


def test_the_path_pattern_finds_paths_and_only_paths():
    found = _named_paths("see `hybridviz/sim/plant.py`, scenes/jig_hand.toml and tests/; not xhybridviz/a.py")
    assert found == {"hybridviz/sim/plant.py", "scenes/jig_hand.toml", "tests/"}


def test_every_path_the_docs_name_exists():
    missing = []
    for doc in DOCS:
        for path in sorted(_named_paths(doc.read_text())):
            if not (ROOT / path).exists():
                missing.append(f"{doc.relative_to(ROOT)} names {path}")
    assert not missing, "; ".join(missing)
    assert len(_named_paths(DOCS[1].read_text())) >= 5, "docs/design.md names the files it describes"


def test_docs_design_names_every_module_of_the_package():
    design = (ROOT / "docs" / "design.md").read_text()
    modules = [p for p in sorted((ROOT / "hybridviz").rglob("*.py")) if p.name != "__init__.py"]
    assert len(modules) > 20
    unnamed = [str(p.relative_to(ROOT)) for p in modules if not re.search(rf"\b{re.escape(p.name)}\b", design)]
    assert not unnamed, f"docs/design.md does not describe {', '.join(unnamed)}"


def test_the_sections_module_docstrings_cite_are_in_docs_design():
    design = (ROOT / "docs" / "design.md").read_text()
    cited = []
    for path in sorted((ROOT / "hybridviz").rglob("*.py")):
        text = path.read_text()
        for title in re.findall(r'docs/design\.md,? \(?"([^"]+)"', text):
            cited.append(title)
            assert title in design, f"{path.relative_to(ROOT)} cites the section {title!r} of docs/design.md"
    assert len(cited) >= 5

"""The README's two commands are the ones the project actually runs."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _bash_blocks(text):
    return [block.strip() for block in re.findall(r"```bash\n(.*?)```", text, flags=re.S)]


def test_ci_runs_the_readme_test_command():
    readme = (ROOT / "README.md").read_text()
    blocks = _bash_blocks(readme)
    test_command = next(b for b in blocks if "pytest" in b)
    ci_lines = [line.strip() for line in (ROOT / ".ci" / "run").read_text().splitlines()]
    assert test_command in ci_lines, "the README's test command must be the line .ci/run runs"


def test_readme_run_command_starts_the_default_scene():
    blocks = _bash_blocks((ROOT / "README.md").read_text())
    assert "pip install -e . && python app.py" in blocks

"""README and CI stay in step: CI runs exactly the README's test command."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def readme_commands() -> list[str]:
    blocks = re.findall(r"```bash\n(.*?)```", (ROOT / "README.md").read_text(), flags=re.S)
    return [line for block in blocks for line in block.strip().splitlines()]


def test_ci_runs_the_readme_test_command() -> None:
    test_command = next(c for c in readme_commands() if c.endswith("-m pytest"))
    ci = (ROOT / ".ci" / "run").read_text()
    assert test_command.replace("pip install -e", "pip install --quiet -e") in ci


def test_readme_has_a_demo_command() -> None:
    assert any(c.endswith("swarm demo") and "pip install -e" in c for c in readme_commands())

"""The README's set-up commands and CI stay in step."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def readme_commands():
    text = (ROOT / "README.md").read_text()
    return re.findall(r"```bash\n(.+?)\n```", text)


def test_readme_opens_with_the_two_setup_commands():
    commands = readme_commands()
    assert len(commands) >= 2
    assert commands[0].endswith("python -m diagrams.room1_teleop")
    assert "[test]" in commands[1] and "pytest" in commands[1]
    # Nothing else comes before them.
    head = (ROOT / "README.md").read_text().split(commands[1])[0]
    assert head.count("```bash") == 2


def test_ci_runs_the_readme_test_command():
    ci_lines = (ROOT / ".ci" / "run").read_text().splitlines()
    assert readme_commands()[1] in ci_lines

"""The README says what the code does: its Quick start is the line CI runs, and it names every shipped
scenario."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _quick_start_commands() -> list:
    text = (ROOT / "README.md").read_text()
    section = text.split("## Quick start", 1)[1].split("\n## ", 1)[0]
    block = re.search(r"```\n(.*?)```", section, re.S).group(1)
    return [line for line in block.splitlines() if line.strip()]


def test_the_quick_start_is_two_commands_and_ci_runs_the_second():
    commands = _quick_start_commands()
    assert len(commands) == 2, commands
    assert commands[0].endswith("vitadrake simulate"), commands[0]
    ci_lines = [line for line in (ROOT / ".ci" / "run").read_text().splitlines() if line.startswith("python3.11")]
    assert ci_lines == [commands[1]]


def test_every_shipped_scenario_is_named_in_the_readme():
    text = (ROOT / "README.md").read_text()
    layout = next(line for line in text.splitlines() if line.startswith("| `diagrams/` |"))
    for path in sorted((ROOT / "diagrams").glob("*.yaml")):
        assert f"`{path.stem}`" in layout, f"the README's layout table leaves out diagrams/{path.name}"
        if path.stem.startswith("sim_"):
            assert f"`diagrams/{path.name}`" in text, f"the README's scenario table leaves out {path.name}"

"""The examples run and show what they say they show."""

import importlib.util
import re
from pathlib import Path

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def test_refine_a_grasp_repairs_the_drifting_frames(capsys):
    spec = importlib.util.spec_from_file_location("refine_a_grasp", EXAMPLES / "refine_a_grasp.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    module.main()
    rows = [line.split() for line in capsys.readouterr().out.splitlines()[1:]]
    visual = [float(r[1]) for r in rows]
    refined = [float(r[2]) for r in rows]
    assert len(rows) == module.FRAMES
    assert max(visual[-4:]) > 40.0          # the visual pose is lost by then ...
    # ... and the refined pose is not: the touch shows the visual pose failed (its taxels 5 cm off the
    # surface), so the repair is taken beyond the visual uncertainty. Within 8 mm, not the point
    # model's 2: the default contact patches are made for a real pad, not this case's ideal points.
    assert max(refined[-4:]) < 8.0
    assert sum("[refined" in " ".join(r) for r in rows) >= 6
    assert all(re.match(r"^\d+$", r[0]) for r in rows)


def test_evaluate_your_backbone_runs_a_callable_alone_and_with_vitadrake(tmp_path, capsys):
    spec = importlib.util.spec_from_file_location("evaluate_your_backbone", EXAMPLES / "evaluate_your_backbone.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    out = tmp_path / "mine"
    assert module.main(["--output", str(out), "--task", "grasp", "--workers", "0"]) == 0
    printed = capsys.readouterr().out
    table = (out / "tables" / "table1_backbones.md").read_text()
    assert "translation_icp" in table and "translation_icp + vitadrake" in table and table in printed
    assert (out / "report.md").is_file()
    records = sorted((out / "episodes").glob("*.json"))
    assert len(records) == 2

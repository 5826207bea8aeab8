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
    assert max(refined[-4:]) < 2.0          # ... and the refined pose is not
    assert sum("[refined" in " ".join(r) for r in rows) >= 6
    assert all(re.match(r"^\d+$", r[0]) for r in rows)

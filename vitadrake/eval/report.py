"""The files of an evaluation: each table as Markdown and CSV, ``results.json``, the plots and ``report.md``.

Tables are built by ``vitadrake.eval.tables`` and plots drawn by ``vitadrake.eval.plots``; this module
writes both, so neither of them needs the other's writer.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from vitadrake.eval.bench import machine_description
from vitadrake.eval.tables import PAPER_GOALS, SYNTHETIC_LABEL, Table, build_tables, goal_figures, percent

def _write(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_results(records: Sequence[dict], output, suite_name: str = "", run_info: Optional[dict] = None,
                  plots: bool = True, progress: bool = False) -> dict:
    """Writes ``tables/<name>.md`` and ``.csv`` for every table, ``results.json``, the plots
    (``plots/``) and ``report.md`` into ``output``; returns the results dict. ``progress``: say on
    stderr when the tables are written and how far the plots' per-frame errors are."""
    output = Path(output)
    (output / "tables").mkdir(parents=True, exist_ok=True)
    tables = build_tables(records)
    for t in tables:
        _write(output / "tables" / f"{t.name}.md", t.to_markdown())
        _write(output / "tables" / f"{t.name}.csv", t.to_csv())
    failures = [{"id": r["id"], "status": r["status"], "error": r.get("error")} for r in records if r.get("status") != "ok"]
    figures = []
    if progress:
        sys.stderr.write(f"vitadrake evaluate: tables written to {output / 'tables'}\n")
    if plots:
        from vitadrake.eval.plots import write_plots  # matplotlib only when plots are asked for

        figures = write_plots(records, output, tables, progress=progress)
    results = {
        "suite": suite_name, "written": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "machine": machine_description(),
        "run": run_info or {}, "tables": {t.name: t.to_dict() for t in tables}, "goals": goal_figures(records),
        "failures": failures, "figures": figures,
        "episodes": [{"id": r["id"], **{k: r["spec"][k] for k in ("object", "task", "backbone", "seed", "variant")},
                      "status": r["status"], "error": r.get("error"),
                      "visual": (r.get("metrics") or {}).get("visual"), "refined": (r.get("metrics") or {}).get("refined"),
                      "refined_frames": (r.get("metrics") or {}).get("refined_frames"),
                      "task_success": ((r.get("metrics") or {}).get("task_success") or {}).get("success"),
                      "wall_s": r.get("wall_s")} for r in records],
    }
    _write(output / "results.json", json.dumps(results, indent=1, default=_default) + "\n")
    _write(output / "report.md", report_markdown(results, tables, figures))
    return results


def _default(value):
    if isinstance(value, (np.floating,)):
        return float(value)
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    raise TypeError(f"not JSON serializable: {type(value).__name__}")


def _pct(v) -> str:
    return percent(v)


def report_markdown(results: dict, tables: Sequence[Table], figures: Sequence[dict]) -> str:
    run = results.get("run", {})
    m = results["machine"]
    lines = [f"# vitadrake evaluation: suite `{results['suite']}`", "",
             f"Written {results['written']} on {m['cpu']} ({m['cores']} cores), Python {m['python']}. "
             f"{run.get('episodes', len(results['episodes']))} episodes ({run.get('ran', '?')} run now, "
             f"{run.get('reused', '?')} reused from earlier runs, {len(results['failures'])} failed), runner: "
             f"{run.get('runner', '?')}, wall time of this run {run.get('wall_time_s', 0):.0f} s.", "",
             "Scenes are vitadrake's simulated ones (not the paper's real objects and robot). Every cell is the mean "
             "over episodes of the per-episode figure; compared rows use the same episodes. A backbone labelled "
             "'synthetic' is ground truth plus noise: a controlled study, not a perception result.", "",
             "## Against the paper's goal figures", "",
             "| Backbone | ADD-S AUC change | ADD AUC change | PE change | episodes |", "|---|---:|---:|---:|---:|",
             f"| paper: FoundationPose + ViTa-Zero | {_pct(PAPER_GOALS['add_s_auc_change_pct'])} | "
             f"{_pct(PAPER_GOALS['add_auc_change_pct'])} | {_pct(PAPER_GOALS['pe_change_pct'])} | |"]
    for backbone, g in results["goals"]["backbones"].items():
        name = (SYNTHETIC_LABEL if backbone == "synthetic" else f"{backbone} (synthetic: ground truth + noise)") \
            if g.get("synthetic") else backbone
        lines.append(f"| {name} + vitadrake | {_pct(g.get('add_s_auc_change_pct'))} | {_pct(g.get('add_auc_change_pct'))} "
                     f"| {_pct(g.get('pe_change_pct'))} | {g.get('episodes', 0)} |")
    for backbone, g in results["goals"].get("vision_loss", {}).items():
        name = SYNTHETIC_LABEL if g.get("synthetic") and backbone == "synthetic" else backbone
        lines.append(f"| {name} + vitadrake, vision lost | {_pct(g.get('add_s_auc_change_pct'))} | "
                     f"{_pct(g.get('add_auc_change_pct'))} | {_pct(g.get('pe_change_pct'))} | {g.get('episodes', 0)} |")
    lines.append("")
    for backbone, g in results["goals"]["backbones"].items():
        for variant, c in g.get("variants_vs_ours", {}).items():
            verdict = "equal to" if c["equal"] else ("worse than" if c["worse_than_ours"] else "BETTER than")
            lines.append(f"- {backbone}: `{variant}` ADD-S AUC {c['add_s_auc']:.2f} is {verdict} ours "
                         f"({c['ours_add_s_auc']:.2f}, difference {c['add_s_auc'] - c['ours_add_s_auc']:+.2f}); the paper "
                         f"has every ablation and ICP worse.")
    lines.append("")
    lines += ["## Tables", "", "Also as CSV in `tables/` and as numbers in `results.json`.", ""]
    for t in tables:
        lines += [t.to_markdown(), ""]
    if figures:
        lines += ["## Figures", ""]
        for f in figures:
            lines += [f"### {f['title']}", "", f"![{f['title']}]({f['path']})", ""]
    lines += ["## Failures", ""]
    if results["failures"]:
        for f in results["failures"]:
            lines.append(f"- `{f['id']}` ({f['status']}): {f['error']}")
    else:
        lines.append("None: every episode ran to the end.")
    lines.append("")
    return "\n".join(lines)

"""The paper's tables (and the static control) from episode records of ``vitadrake evaluate``.

Every builder takes a list of episode records (the JSON of ``OUTPUT/episodes/<id>.json``: ``status``,
``spec`` with ``object``/``task``/``backbone``/``seed``/``variant``, and ``metrics`` as
``vitadrake.eval.episode.run_episode`` returns them) and returns a :class:`Table`. Only records with
status "ok" count. How a cell is made, so that it can be checked by hand:

- an accuracy cell (ADD-S AUC, ADD AUC, percent) or a PE cell (mm) is the **mean over episodes** of
  the per-episode figure (each episode's AUC is over its own frames, as ``run_episode`` computes it);
- rows that are compared are computed over the same episodes: the (object, task, backbone, seed)
  keys that every row of the comparison has (an episode missing or failed in one row drops that key
  from all of them), so a failure never biases a comparison;
- a relative change is ``(new - old) / old`` in percent, as the paper's "+55% ADD-S" and "80% lower
  PE" (written -80%); it is empty when ``old`` is 0;
- Table V: for each stage, the median over episodes of the per-episode median and of the per-episode
  90th percentile (ms), and the rate 1000 / median (Hz).

Tables I-IV use the manipulation tasks (every task but ``static`` and the vision-loss tasks); the
static control uses ``static`` only; ``table1_vision_loss`` is Table I on the vision-loss tasks
(``VISION_LOSS_TASKS``: the camera loses the object while the hand carries it), and ``goal_figures``
gives their changes under ``vision_loss``. ``per_object`` splits Table I by object, task and backbone
(every task but ``static``), with the differences (+ vitadrake minus alone) and the seeds at which
vitadrake is worse, so harm on one object, or at one seed, is not averaged away. Table I compares the
backbone alone (the ``visual`` pose of the ``visual_only`` variant, which never refines and so never
reseeds the tracker) with the estimator's output (the ``refined`` pose of ``ours``). Tables II-IV compare the ``refined`` pose of each variant. A backbone made from ground truth
(``synthetic``) is labelled so in every row that uses it.
"""

from __future__ import annotations

import csv
import dataclasses
import io
from typing import Dict, List, Optional, Sequence

import numpy as np

METRICS = (("add_s_auc", "ADD-S AUC"), ("add_auc", "ADD AUC"), ("pe_mm", "PE (mm)"))
SYNTHETIC_LABEL = "synthetic (ground truth + noise)"

# The paper's figures (FoundationPose backbone, Table I and the text).
PAPER_GOALS = {"add_s_auc_change_pct": 55.0, "add_auc_change_pct": 60.0, "pe_change_pct": -80.0}
PAPER_TABLES = {
    "table1": [("FoundationPose", 26.30, 21.09, 0.24), ("FP + ViTa-Zero", 40.68, 33.68, 0.05),
               ("MegaPose", 21.90, 16.88, 0.25), ("MP + ViTa-Zero", 26.19, 21.48, 0.09)],
    "table2": [("Without Attractive Loss", 39.91, 32.70, 0.06), ("Without Penetration Loss", 37.04, 30.83, 0.05),
               ("Without L2 Loss", 37.24, 30.68, 0.05), ("All Loss", 40.68, 33.68, 0.05)],
    "table3": [("ICP", 28.37, 23.64, 0.05), ("Ours", 40.68, 33.68, 0.05)],
    "table4": [("Without Init", 39.83, 35.85, 0.06), ("With Init", 40.68, 33.68, 0.05)],
    "table5": [("Pose tracking", 11.0), ("Feasibility checking", 6.0), ("Test-time optimization", 51.0)],
}


@dataclasses.dataclass
class Table:
    """A table: ``rows`` are dicts keyed by ``columns`` (numbers stay numbers; None is an empty cell)."""

    name: str
    title: str
    columns: List[str]
    rows: List[dict]
    notes: List[str] = dataclasses.field(default_factory=list)
    # The one cell of a table without rows: why it has none.
    empty: str = "(no episodes)"

    def to_markdown(self) -> str:
        def numeric(c):   # numbers and percentages right-aligned, text left-aligned
            values = [row.get(c) for row in self.rows if row.get(c) is not None]
            return bool(values) and all(isinstance(v, (int, float, np.number)) and not isinstance(v, bool)
                                        or (isinstance(v, str) and (v.endswith("%") or "/" in v)) for v in values)

        lines = [f"**{self.title}**", "", "| " + " | ".join(self.columns) + " |",
                 "|" + "|".join("---:" if numeric(c) else "---" for c in self.columns) + "|"]
        for row in self.rows:
            lines.append("| " + " | ".join(_format(c, row.get(c)) for c in self.columns) + " |")
        if not self.rows:
            lines.append("| " + " | ".join([self.empty] + [""] * (len(self.columns) - 1)) + " |")
        for note in self.notes:
            lines += ["", note]
        return "\n".join(lines) + "\n"

    def to_csv(self) -> str:
        out = io.StringIO()
        writer = csv.writer(out, lineterminator="\n")
        writer.writerow(self.columns)
        for row in self.rows:
            writer.writerow(["" if row.get(c) is None else row.get(c) for c in self.columns])
        return out.getvalue()

    def to_dict(self) -> dict:
        return {"title": self.title, "columns": self.columns, "rows": self.rows, "notes": self.notes}


def _format(column: str, value) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, float):
        if column.endswith(" diff") or " diff " in column:   # a difference keeps its sign: harm stands out
            return f"{value:+.2f}"
        if column.startswith("change") or column.startswith("vs "):
            return percent(value)
        if "(mm)" in column or "(ms)" in column:
            return f"{value:.1f}" if abs(value) >= 0.1 or value == 0 else f"{value:.2f}"
        if "Hz" in column:
            return f"{value:.1f}"
        return f"{value:.2f}"
    return str(value)


def percent(value: Optional[float]) -> str:
    """A relative change as the paper writes it: "+55%", "-80%"; one decimal below 10% ("+0.4%")."""
    if value is None:
        return "n/a"
    return f"{value:+.1f}%" if abs(value) < 9.95 else f"{value:+.0f}%"


def relative_change(new: Optional[float], old: Optional[float]) -> Optional[float]:
    """``(new - old) / old`` in percent; None when either is missing or ``old`` is 0."""
    if new is None or old is None or old == 0 or not np.isfinite(old) or not np.isfinite(new):
        return None
    return float((new - old) / old * 100.0)


# ---------------------------------------------------------------------------------------------------
# Selecting episodes


def ok_records(records: Sequence[dict]) -> List[dict]:
    return [r for r in records if r.get("status") == "ok" and r.get("metrics")]


def _key(record: dict) -> tuple:
    s = record["spec"]
    return (s["object"], s["task"], s["backbone"], int(s["seed"]))


# The scenarios where the camera loses the object (vision lost, pose kept): Table I reports them on
# their own (table1_vision_loss), not mixed into the manipulation tasks' Table I.
VISION_LOSS_TASKS = ("pick_occluded", "pick_out_of_view")


def _select(records, variant: str, backbone: str, static: bool, vision_loss: Optional[bool] = None) -> Dict[tuple, dict]:
    """The ok records of ``variant`` and ``backbone`` by key: the static control or the other tasks,
    and of those (``vision_loss`` True / False) only the vision-loss tasks or only the others."""
    out = {}
    for r in ok_records(records):
        s = r["spec"]
        if vision_loss is not None and (s["task"] in VISION_LOSS_TASKS) != vision_loss:
            continue
        if s["variant"] == variant and s["backbone"] == backbone and (s["task"] == "static") == static:
            if r["metrics"].get("visual") is not None:
                out[_key(r)] = r
    return out


def backbones_of(records: Sequence[dict]) -> List[str]:
    seen = []
    for r in records:
        b = r["spec"]["backbone"]
        if b not in seen:
            seen.append(b)
    return seen


def is_synthetic(records: Sequence[dict], backbone: str) -> bool:
    for r in records:
        if r["spec"]["backbone"] == backbone and r.get("metrics"):
            return bool(r["metrics"].get("backbone_synthetic")) or backbone == "synthetic"
    return backbone == "synthetic"


def backbone_label(records: Sequence[dict], backbone: str) -> str:
    if not is_synthetic(records, backbone):
        return backbone
    return SYNTHETIC_LABEL if backbone == "synthetic" else f"{backbone} (synthetic: ground truth + noise)"


def summarize(records: Sequence[dict], pose: str) -> dict:
    """Mean over ``records`` of the ``pose`` ("visual" or "refined") metrics, and counts."""
    values = {name: [] for name, _ in METRICS}
    for r in records:
        m = r["metrics"][pose]
        values["add_s_auc"].append(m["add_s_auc"])
        values["add_auc"].append(m["add_auc"])
        if m.get("pe_mean_m") is not None:
            values["pe_mm"].append(1000.0 * m["pe_mean_m"])
    out = {name: (float(np.mean(v)) if v else None) for name, v in values.items()}
    out["episodes"] = len(records)
    out["task_success"] = sum(bool((r["metrics"].get("task_success") or {}).get("success")) for r in records)
    out["refined_frames"] = float(np.mean([r["metrics"].get("refined_frames", 0) for r in records])) if records else None
    return out


def _row(label: str, summary: dict, extra: Optional[dict] = None) -> dict:
    row = {"Method": label, "ADD-S AUC": summary["add_s_auc"], "ADD AUC": summary["add_auc"],
           "PE (mm)": summary["pe_mm"], "episodes": summary["episodes"],
           "task success": f"{summary['task_success']}/{summary['episodes']}"}
    row.update(extra or {})
    return row


def _change_row(label: str, new: dict, old: dict) -> dict:
    return {"Method": label, "ADD-S AUC": relative_change(new["add_s_auc"], old["add_s_auc"]),
            "ADD AUC": relative_change(new["add_auc"], old["add_auc"]),
            "PE (mm)": relative_change(new["pe_mm"], old["pe_mm"]), "change": True}


def _empty(records: Sequence[dict], needed: Sequence[str], any_of: bool = False) -> str:
    """A row-less table's cell: no episodes at all, or which variants it compares and which ran."""
    ran = sorted({r["spec"]["variant"] for r in records if r.get("metrics")})
    if not ran:
        return "(no episodes)"
    if ("ours" in ran and any(v in ran for v in needed)) if any_of else set(needed) <= set(ran):
        return "(no episodes of the tasks it covers, with both variants)"
    how = "ours and one of " if any_of else ""
    return (f"(none: this table compares {how}the variants {', '.join(needed)} over the same episodes; "
            f"this evaluation ran {', '.join(ran)})")


# ---------------------------------------------------------------------------------------------------
# Tables


def table1(records: Sequence[dict], vision_loss: bool = False) -> Table:
    """Each backbone alone vs + vitadrake, with the relative change: on the manipulation tasks, or
    (``vision_loss``) on the tasks where the camera loses the object."""
    rows = []
    for backbone in backbones_of(records):
        alone = _select(records, "visual_only", backbone, static=False, vision_loss=vision_loss)
        ours = _select(records, "ours", backbone, static=False, vision_loss=vision_loss)
        keys = sorted(set(alone) & set(ours))
        if not keys:
            continue
        label = backbone_label(records, backbone)
        a = summarize([alone[k] for k in keys], "visual")
        o = summarize([ours[k] for k in keys], "refined")
        rows += [_row(label, a), _row(f"{label} + vitadrake", o), _change_row("change", o, a)]
    columns = ["Method", "ADD-S AUC", "ADD AUC", "PE (mm)", "episodes", "task success"]
    empty = _empty(records, ("visual_only", "ours"))
    if vision_loss:
        return _finish(Table("table1_vision_loss", "Table I on vision loss (" + ", ".join(VISION_LOSS_TASKS)
                             + "): each backbone alone vs + vitadrake", columns, rows,
                             ["The camera loses the object behind the hand and arm, or the carry takes it out of "
                              "the image and back. Backbone alone: its own pose (never reseeded); + vitadrake: the "
                              "estimator's output, held by touch while the backbone says lost. Paper (FoundationPose, "
                              "all scenes): +55% ADD-S, +60% ADD, -80% PE."], empty))
    return _finish(Table("table1_backbones", "Table I: each backbone alone vs + vitadrake (ADD-S/ADD AUC, higher "
                         "is better; PE, lower is better)", columns, rows,
                         ["Backbone alone: the visual pose of a run that never refines (and never reseeds the "
                          "tracker); + vitadrake: the estimator's output. Change rows: (new - old) / old. "
                          "Paper (FoundationPose): +55% ADD-S, +60% ADD, -80% PE."], empty))


PER_OBJECT_COLUMNS = ["Object", "Task", "Backbone", "ADD-S alone", "ADD-S + vitadrake", "ADD-S diff", "ADD alone",
                      "ADD + vitadrake", "ADD diff", "PE alone (mm)", "PE + vitadrake (mm)", "PE diff (mm)",
                      "episodes", "worse in", "worse at seeds"]
# Per metric: its short name in "worse at seeds", and whether a difference (+ vitadrake minus alone) is
# harm: a lower AUC or a larger position error with vitadrake than without.
_HARM = {"add_s_auc": ("ADD-S", lambda d: d < 0), "add_auc": ("ADD", lambda d: d < 0),
         "pe_mm": ("PE", lambda d: d > 0)}


def _differences(alone: dict, ours: dict) -> dict:
    return {m: (None if alone[m] is None or ours[m] is None else ours[m] - alone[m]) for m, _ in METRICS}


def _worse(diff: dict) -> List[str]:
    """The metrics (keys of METRICS) whose difference is harm."""
    return [m for m, _ in METRICS if diff[m] is not None and _HARM[m][1](diff[m])]


def _signed(d: float) -> str:
    # Two decimals, as the diff columns; a smaller harm keeps a digit rather than reading "-0.00".
    return f"{d:+.2f}" if abs(d) >= 0.005 else f"{d:+.1g}"


def _worse_at_seeds(alone: dict, ours: dict, keys) -> Optional[str]:
    """Each seed (of ``keys``) at which vitadrake is worse in any metric, with its differences:
    "s1: ADD-S -0.72, ADD -1.73, PE +1.53 mm; s3: ..."; None when there is none."""
    parts = []
    for key in keys:
        diff = _differences(summarize([alone[key]], "visual"), summarize([ours[key]], "refined"))
        worse = _worse(diff)
        if worse:
            figures = [f"{_HARM[m][0]} {_signed(diff[m])}" + (" mm" if m == "pe_mm" else "") for m in worse]
            parts.append(f"s{key[3]}: " + ", ".join(figures))
    return "; ".join(parts) or None


def per_object(records: Sequence[dict]) -> Table:
    """Table I split by (object, task, backbone): the backbone alone vs + vitadrake and the difference
    (+ vitadrake minus alone; AUC points, mm), over the seeds both have, so that harm on any one object
    or task is visible rather than averaged away: ``worse in`` names the metrics whose mean is worse,
    ``worse at seeds`` each seed whose own pair (alone, + vitadrake) is worse in any metric, with its
    differences. Every task but ``static`` (vision-loss tasks too)."""
    alone, ours = {}, {}
    for backbone in backbones_of(records):
        for store, variant in ((alone, "visual_only"), (ours, "ours")):
            for key, r in _select(records, variant, backbone, static=False).items():
                store.setdefault(key[:3], {})[key] = r
    rows = []
    for group in sorted(set(alone) & set(ours)):
        keys = sorted(set(alone[group]) & set(ours[group]))
        if not keys:
            continue
        a = summarize([alone[group][k] for k in keys], "visual")
        o = summarize([ours[group][k] for k in keys], "refined")
        diff = _differences(a, o)
        worse = [label for m, label in METRICS if m in _worse(diff)]
        obj, task, backbone = group
        rows.append({"Object": obj, "Task": task, "Backbone": backbone_label(records, backbone),
                     "ADD-S alone": a["add_s_auc"], "ADD-S + vitadrake": o["add_s_auc"], "ADD-S diff": diff["add_s_auc"],
                     "ADD alone": a["add_auc"], "ADD + vitadrake": o["add_auc"], "ADD diff": diff["add_auc"],
                     "PE alone (mm)": a["pe_mm"], "PE + vitadrake (mm)": o["pe_mm"], "PE diff (mm)": diff["pe_mm"],
                     "episodes": len(keys), "worse in": ", ".join(worse) or None,
                     # The mean can hide a seed's harm: each (alone, ours) pair of one seed on its own.
                     "worse at seeds": _worse_at_seeds(alone[group], ours[group], keys)})
    return Table("per_object", "Per object, task and backbone: alone vs + vitadrake", list(PER_OBJECT_COLUMNS), rows,
                 ["Backbone alone: the visual pose of the visual_only run; + vitadrake: the estimator's output of the "
                  "ours run, over the seeds both have. diff = + vitadrake minus alone (AUC points; PE in mm): a "
                  "negative AUC diff or a positive PE diff is harm, listed under 'worse in' (of the means) and, "
                  "with each seed's own differences, under 'worse at seeds' (s1: seed 1)."],
                 _empty(records, ("visual_only", "ours")))


def _finish(table: Table) -> Table:
    # Change rows show percentages in the metric columns.
    for row in table.rows:
        if row.pop("change", False):
            for c in ("ADD-S AUC", "ADD AUC", "PE (mm)"):
                v = row.get(c)
                row[c] = None if v is None else percent(v)
    return table


def _variant_table(records, name: str, title: str, variants: Sequence[tuple], note: str) -> Table:
    """Rows ``(variant, label)`` of the refined pose, per backbone, over the keys all of them have."""
    rows = []
    for backbone in backbones_of(records):
        selected = {v: _select(records, v, backbone, static=False, vision_loss=False) for v, _ in variants}
        present = [(v, label) for v, label in variants if selected[v]]
        if len(present) < 2 or "ours" not in selected or not selected["ours"]:
            continue
        keys = sorted(set.intersection(*(set(selected[v]) for v, _ in present)))
        if not keys:
            continue
        blabel = backbone_label(records, backbone)
        ours = summarize([selected["ours"][k] for k in keys], "refined")
        for v, label in present:
            s = summarize([selected[v][k] for k in keys], "refined")
            rows.append(_row(label, s, {"Backbone": blabel, "refined frames": s["refined_frames"],
                                        "vs ours ADD-S": relative_change(s["add_s_auc"], ours["add_s_auc"])
                                        if v != "ours" else None}))
    columns = ["Backbone", "Method", "ADD-S AUC", "ADD AUC", "PE (mm)", "vs ours ADD-S", "refined frames",
               "episodes", "task success"]
    return Table(name, title, columns, rows, [note], _empty(records, [v for v, _ in variants if v != "ours"], True))


def table2(records) -> Table:
    return _variant_table(records, "table2_losses", "Table II: ablation of the loss terms",
                          [("no_attraction", "without attractive loss"), ("no_repulsion", "without penetration loss"),
                           ("no_regularization", "without L2 loss"), ("ours", "all losses")],
                          "Refined pose of each variant over the same episodes. Paper: each ablation worse than all "
                          "losses (ADD-S 39.91 / 37.04 / 37.24 vs 40.68).")


def table3(records) -> Table:
    return _variant_table(records, "table3_refinement", "Table III: ICP refinement vs ours",
                          [("icp", "ICP (point-to-point)"), ("paper_adam", "paper optimizer (Adam, 10 it.)"),
                           ("ours", "ours (converged solve)")],
                          "Paper: ICP 28.37 ADD-S vs ours 40.68.")


def table4(records) -> Table:
    return _variant_table(records, "table4_initialization", "Table IV: with vs without initialization",
                          [("no_init", "without initialization"), ("ours", "with initialization")],
                          "Paper: 39.83 ADD-S without vs 40.68 with.")


STAGE_ROWS = (("backbone", "pose tracking (backbone)"), ("tactile", "tactile point cloud"),
              ("feasibility", "feasibility checking"), ("refinement", "test-time optimization"),
              ("total", "estimator total"))


def table5(records) -> Table:
    """Median and p90 time of each stage, per backbone, over the ``ours`` episodes of every task."""
    rows = []
    for backbone in backbones_of(records):
        episodes = [r for r in ok_records(records) if r["spec"]["backbone"] == backbone and r["spec"]["variant"] == "ours"]
        if not episodes:
            continue
        label = backbone_label(records, backbone)
        for stage, stage_label in STAGE_ROWS:
            stats = []
            for r in episodes:
                t = r.get("backbone_timing_ms") if stage == "backbone" else (r["metrics"].get("timing_ms") or {}).get(stage)
                if t:
                    stats.append(t)
            if not stats:
                continue
            median = float(np.median([t["median"] for t in stats]))
            p90 = float(np.median([t["p90"] for t in stats]))
            rows.append({"Backbone": label, "Module": stage_label, "median (ms)": median, "p90 (ms)": p90,
                         "Hz": 1000.0 / median if median > 0 else None,
                         "frames": int(sum(t.get("frames", 0) for t in stats)), "episodes": len(stats)})
    return Table("table5_runtime", "Table V: running time of each stage", ["Backbone", "Module", "median (ms)",
                 "p90 (ms)", "Hz", "frames", "episodes"], rows,
                 ["Median over episodes of each episode's median and 90th percentile. Pose tracking is the "
                  "backbone's update per frame as the station logs it (BackboneStatus.time_ms); in simulation it includes rendering "
                  "(and adding noise to) the camera images it reads, which the station renders on demand. The "
                  "test-time optimization runs only on refined frames. Paper (i9-14900K + RTX 4090, real camera): "
                  "pose tracking 11 ms, feasibility 6 ms, optimization 51 ms."])


def static_control(records) -> Table:
    """The static scene: refinement must not make the pose worse."""
    rows = []
    for backbone in backbones_of(records):
        episodes = list(_select(records, "ours", backbone, static=True).values())
        if not episodes:
            continue
        v, r = summarize(episodes, "visual"), summarize(episodes, "refined")
        not_worse = all(
            e["metrics"]["refined"]["add_s_auc"] >= e["metrics"]["visual"]["add_s_auc"] - 1e-6
            and e["metrics"]["refined"]["add_auc"] >= e["metrics"]["visual"]["add_auc"] - 1e-6
            and (e["metrics"]["refined"]["pe_mean_m"] or 0.0) <= (e["metrics"]["visual"]["pe_mean_m"] or 0.0) + 1e-9
            for e in episodes)
        rows.append({"Backbone": backbone_label(records, backbone), "ADD-S visual": v["add_s_auc"],
                     "ADD-S refined": r["add_s_auc"], "ADD visual": v["add_auc"], "ADD refined": r["add_auc"],
                     "PE visual (mm)": v["pe_mm"], "PE refined (mm)": r["pe_mm"],
                     "refined frames": r["refined_frames"], "episodes": len(episodes),
                     "not worse": "yes" if not_worse else "NO"})
    return Table("static_control", "Static control: the object rests untouched; refinement must not make it worse",
                 ["Backbone", "ADD-S visual", "ADD-S refined", "ADD visual", "ADD refined", "PE visual (mm)",
                  "PE refined (mm)", "refined frames", "episodes", "not worse"], rows,
                 ["'not worse': in every static episode the refined ADD-S and ADD AUC are at least the visual ones "
                  "and the refined PE at most the visual one."])


def task_table(records) -> Table:
    """Task success and episode status of every (task, object, backbone, variant)."""
    groups: Dict[tuple, list] = {}
    for r in records:
        s = r["spec"]
        groups.setdefault((s["task"], s["object"], s["backbone"], s["variant"]), []).append(r)
    rows = []
    for (task, obj, backbone, variant), rs in groups.items():
        ok = ok_records(rs)
        success = sum(bool((x["metrics"].get("task_success") or {}).get("success")) for x in ok)
        rows.append({"Task": task, "Object": obj, "Backbone": backbone_label(records, backbone), "Variant": variant,
                     "episodes": len(rs), "failed episodes": len(rs) - len(ok), "task success": f"{success}/{len(ok)}",
                     "refined frames": float(np.mean([x["metrics"].get("refined_frames", 0) for x in ok])) if ok else None})
    return Table("tasks", "Episodes and task success", ["Task", "Object", "Backbone", "Variant", "episodes",
                 "failed episodes", "task success", "refined frames"], rows,
                 ["A failed task (the object not held or not lifted at the end) is a result; a failed episode "
                  "(crash, timeout) has no metrics and is listed under Failures."])


def build_tables(records: Sequence[dict]) -> List[Table]:
    return [table1(records), table1(records, vision_loss=True), per_object(records), table2(records), table3(records),
            table4(records), table5(records), static_control(records), task_table(records)]


# ---------------------------------------------------------------------------------------------------
# Goals


def goal_figures(records: Sequence[dict]) -> dict:
    """Per backbone: the refined-vs-alone relative changes next to the paper's, and the ablation checks."""
    out = {"paper": PAPER_GOALS, "backbones": {}, "vision_loss": {}}
    for backbone in backbones_of(records):
        entry = {"synthetic": is_synthetic(records, backbone)}
        entry.update(_changes(records, backbone, vision_loss=False))
        vision_loss = _changes(records, backbone, vision_loss=True)
        if vision_loss:
            out["vision_loss"][backbone] = {"synthetic": entry["synthetic"], **vision_loss}
        ours = _select(records, "ours", backbone, static=False, vision_loss=False)
        checks = {}
        for variant in ("no_attraction", "no_repulsion", "no_regularization", "icp", "no_init"):
            sel = _select(records, variant, backbone, static=False, vision_loss=False)
            common = sorted(set(sel) & set(ours))
            if common:
                v = summarize([sel[k] for k in common], "refined")["add_s_auc"]
                o = summarize([ours[k] for k in common], "refined")["add_s_auc"]
                checks[variant] = {"add_s_auc": v, "ours_add_s_auc": o, "worse_than_ours": bool(v < o),
                                   "equal": bool(abs(v - o) < 1e-9)}
        entry["variants_vs_ours"] = checks
        out["backbones"][backbone] = entry
    return out


def _changes(records, backbone: str, vision_loss: bool) -> dict:
    """The refined-vs-alone relative changes of ``backbone`` over the keys both have ({} if none)."""
    alone = _select(records, "visual_only", backbone, static=False, vision_loss=vision_loss)
    ours = _select(records, "ours", backbone, static=False, vision_loss=vision_loss)
    keys = sorted(set(alone) & set(ours))
    if not keys:
        return {}
    a = summarize([alone[k] for k in keys], "visual")
    o = summarize([ours[k] for k in keys], "refined")
    return {"add_s_auc_change_pct": relative_change(o["add_s_auc"], a["add_s_auc"]),
            "add_auc_change_pct": relative_change(o["add_auc"], a["add_auc"]),
            "pe_change_pct": relative_change(o["pe_mm"], a["pe_mm"]), "episodes": len(keys)}

"""Plots of ``vitadrake evaluate`` (matplotlib, Agg backend, PNG), referenced from ``report.md``.

- ``plots/episode_<id>.png``: one episode's ADD-S and position error over time, the estimator's
  output (refined) against the visual pose of the same run and, when the suite has it, the backbone
  alone (the ``visual_only`` run of the same object, task, backbone and seed); refined frames are
  marked along the time axis.
- ``plots/accuracy_<metric>.png``: accuracy (share of frames with error <= threshold) against the
  threshold, 0 to 10 cm, for the backbone alone and + vitadrake, frames pooled over the manipulation
  episodes of each backbone (one panel per backbone). The area under each curve is the AUC.
- ``plots/runtime.png``: Table V as bars (median) with the 90th percentile as a whisker.

Per-frame errors are recomputed from each episode's ``trajectory.npz`` with the object model's points
(``vitadrake.eval.metrics``), exactly as the episode's own metrics are.
"""

from __future__ import annotations

import functools
import sys
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np

MAX_EPISODE_PLOTS = 24
THRESHOLDS_M = np.linspace(0.0, 0.1, 101)


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


@functools.lru_cache(maxsize=None)
def _model_points(obj: str) -> np.ndarray:
    from vitadrake.geometry.object_model import load_object_model
    from vitadrake.paths import models_dir

    return np.asarray(load_object_model(models_dir() / "objects" / obj / f"{obj}.yaml").points_O)


def episode_errors(npz_path, points_O: np.ndarray) -> dict:
    """Per frame: ``time`` (s), ``refined_flags``, and ADD-S / ADD / PE (m) of ``visual`` and
    ``refined`` (inf where the frame has no pose)."""
    from vitadrake.eval.metrics import add_error, adds_errors, position_error

    with np.load(npz_path) as data:
        d = {k: data[k] for k in data.files}
    out = {"time": d["time"], "refined_flags": d["refined"].astype(bool)}
    for pose in ("visual", "refined"):
        X, T = d[f"X_{pose}"], d["X_true"]
        out[pose] = {
            "adds": adds_errors(points_O, X, T),
            "add": np.array([add_error(points_O, x, t) for x, t in zip(X, T)]),
            "pe": np.array([position_error(x, t) for x, t in zip(X, T)]),
        }
    return out


def accuracy_curve(errors_m: np.ndarray) -> np.ndarray:
    e = np.where(np.isnan(errors_m), np.inf, np.asarray(errors_m, dtype=float))
    return (e[None, :] <= THRESHOLDS_M[:, None]).mean(axis=1) if len(e) else np.zeros_like(THRESHOLDS_M)


class _Errors:
    """Per-frame errors of the records' trajectories, computed once each."""

    def __init__(self, output: Path):
        self.output = output
        self.cache: Dict[str, Optional[dict]] = {}

    def __call__(self, record: dict) -> Optional[dict]:
        rid = record["id"]
        if rid not in self.cache:
            path = self.output / "episodes" / f"{rid}.npz"
            try:
                self.cache[rid] = episode_errors(path, _model_points(record["spec"]["object"])) if path.exists() else None
            except Exception:  # noqa: BLE001 - a plot never stops the report
                self.cache[rid] = None
        return self.cache[rid]


def _mm(e: np.ndarray) -> np.ndarray:
    return np.where(np.isfinite(e), 1000.0 * e, np.nan)


def plot_episode(record: dict, errors: dict, alone: Optional[dict], path: Path) -> None:
    plt = _pyplot()
    fig, axes = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True)
    t = errors["time"]
    for ax, key, label in ((axes[0], "adds", "ADD-S (mm)"), (axes[1], "pe", "position error (mm)")):
        if alone is not None and len(alone["time"]):
            ax.plot(alone["time"], _mm(alone["visual"][key]), color="0.6", lw=1.2, label="backbone alone")
        ax.plot(t, _mm(errors["visual"][key]), color="tab:red", lw=1.2, label="visual (this run)")
        ax.plot(t, _mm(errors["refined"][key]), color="tab:green", lw=1.4, label="refined (vitadrake)")
        refined_t = t[errors["refined_flags"]]
        if len(refined_t):
            ax.plot(refined_t, np.zeros_like(refined_t), "|", color="tab:blue", ms=10, mew=1.5,
                    label="refinement event")
        ax.set_ylabel(label)
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, loc="upper left")
    axes[1].set_xlabel("time (s)")
    s = record["spec"]
    synth = " (synthetic: ground truth + noise)" if s["backbone"] == "synthetic" else ""
    fig.suptitle(f"{s['task']} {s['object']}, {s['backbone']}{synth}, {s['variant']}, seed {s['seed']}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_accuracy(curves: Dict[str, Dict[str, np.ndarray]], metric_label: str, path: Path) -> None:
    """``curves``: backbone label -> {curve label: per-frame errors (m)}."""
    plt = _pyplot()
    n = max(1, len(curves))
    fig, axes = plt.subplots(1, n, figsize=(4.5 * n, 3.8), squeeze=False)
    for ax, (backbone, series) in zip(axes[0], curves.items()):
        for (label, errors), color in zip(series.items(), ("0.5", "tab:green", "tab:red")):
            acc = accuracy_curve(errors)
            area = float(np.sum(0.5 * (acc[1:] + acc[:-1]) * np.diff(THRESHOLDS_M)) / 0.1 * 100)
            ax.plot(100 * THRESHOLDS_M, 100 * acc, color=color, lw=1.6, label=f"{label} (AUC {area:.1f})")
        ax.set_title(backbone, fontsize=9)
        ax.set_xlabel(f"{metric_label} threshold (cm)")
        ax.set_ylabel("accuracy (%)")
        ax.set_xlim(0, 10)
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_runtime(rows: Sequence[dict], path: Path) -> None:
    plt = _pyplot()
    backbones = list(dict.fromkeys(r["Backbone"] for r in rows))
    modules = list(dict.fromkeys(r["Module"] for r in rows))
    fig, ax = plt.subplots(figsize=(8, 4))
    width = 0.8 / max(1, len(backbones))
    for i, backbone in enumerate(backbones):
        by_module = {r["Module"]: r for r in rows if r["Backbone"] == backbone}
        x = np.arange(len(modules)) + (i - (len(backbones) - 1) / 2) * width
        med = np.array([by_module[m]["median (ms)"] if m in by_module else np.nan for m in modules])
        p90 = np.array([by_module[m]["p90 (ms)"] if m in by_module else np.nan for m in modules])
        ax.bar(x, med, width, label=backbone)
        ax.errorbar(x, med, yerr=[np.zeros_like(med), np.clip(p90 - med, 0, None)], fmt="none", ecolor="k", capsize=3)
    ax.set_xticks(np.arange(len(modules)))
    ax.set_xticklabels(modules, rotation=15, fontsize=8)
    ax.set_ylabel("time per frame (ms): median, whisker p90")
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def write_plots(records: Sequence[dict], output, tables, progress: bool = False) -> List[dict]:
    """Writes the plots into ``output/plots``; returns [{"title", "path"}] (paths relative to ``output``).
    ``progress``: a line on stderr as the per-frame errors are computed (about half a second an
    episode: a paper suite's take minutes)."""
    from vitadrake.eval.tables import backbone_label, ok_records

    output = Path(output)
    folder = output / "plots"
    folder.mkdir(parents=True, exist_ok=True)
    errors = _Errors(output)
    figures = []
    ok = ok_records(records)
    by_key = {}
    for r in ok:
        s = r["spec"]
        by_key[(s["object"], s["task"], s["backbone"], s["seed"], s["variant"])] = r

    # The curves' episodes and their per-frame errors first (the episode plots below reuse them).
    plotted = [r for r in ok if r["spec"]["task"] != "static" and r["spec"]["variant"] in ("ours", "visual_only")]
    step = max(1, len(plotted) // 10)
    for k, r in enumerate(plotted, 1):
        errors(r)
        if progress and (k % step == 0 or k == len(plotted)):
            sys.stderr.write(f"vitadrake evaluate: plots: per-frame errors of {k}/{len(plotted)} episodes\n")
            sys.stderr.flush()

    # Accuracy-vs-threshold curves.
    for metric, metric_label in (("adds", "ADD-S"), ("add", "ADD")):
        curves: Dict[str, Dict[str, np.ndarray]] = {}
        for r in plotted:
            s = r["spec"]
            e = errors(r)
            if e is None:
                continue
            series = curves.setdefault(backbone_label(records, s["backbone"]), {"backbone alone": [], "+ vitadrake": []})
            if s["variant"] == "visual_only":
                series["backbone alone"].append(e["visual"][metric])
            else:
                series["+ vitadrake"].append(e["refined"][metric])
        curves = {b: {k: np.concatenate(v) for k, v in series.items() if v} for b, series in curves.items()}
        curves = {b: s for b, s in curves.items() if s}
        if curves:
            path = folder / f"accuracy_{metric}.png"
            plot_accuracy(curves, metric_label, path)
            figures.append({"title": f"{metric_label} accuracy vs threshold (manipulation episodes, frames pooled)",
                            "path": str(path.relative_to(output))})

    # Runtime.
    table5 = next((t for t in tables if t.name == "table5_runtime"), None)
    if table5 is not None and table5.rows:
        path = folder / "runtime.png"
        plot_runtime(table5.rows, path)
        figures.append({"title": "Running time of each stage", "path": str(path.relative_to(output))})

    # Per-episode errors over time: the estimator's runs (variant ours), then the rest, up to a limit.
    ordered = sorted(ok, key=lambda r: (r["spec"]["variant"] != "ours", r["spec"]["task"] == "static"))
    for r in [r for r in ordered if r["spec"]["variant"] != "visual_only"][:MAX_EPISODE_PLOTS]:
        e = errors(r)
        if e is None:
            continue
        s = r["spec"]
        alone_record = by_key.get((s["object"], s["task"], s["backbone"], s["seed"], "visual_only"))
        alone = errors(alone_record) if alone_record is not None else None
        path = folder / f"episode_{r['id']}.png"
        plot_episode(r, e, alone, path)
        figures.append({"title": f"Errors over time: {r['id']}", "path": str(path.relative_to(output))})
    return figures

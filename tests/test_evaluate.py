"""``vitadrake evaluate``: the table builders on hand-made episode records (numbers checkable by
hand), the episode store (a rerun never overwrites or loses a finished result), the local pool (a
failing, a crashing and a timed-out episode are recorded and the rest goes on), Ray against the pool
on a local Ray instance (identical results for the same seeds), and the CLI writing its files.

Real episodes here are the static scene with the synthetic backbone for one simulated second (a
few seconds of wall time each); nothing asserts a duration."""

import dataclasses
import json
import os
import time

import numpy as np
import pytest

from conftest import sigint_default, stderr_until
from vitadrake.eval import evaluate as ev
from vitadrake.eval import report
from vitadrake.eval import tables as tb


# ---------------------------------------------------------------------------------------------------
# Hand-made records


def record(variant, backbone="fp", obj="camera", task="pick", seed=0, visual=(26.30, 21.09, 0.24),
           refined=None, status="ok", refined_frames=10, success=True, timing=None, backbone_timing=None):
    refined = visual if refined is None else refined

    def pose(v):
        return {"add_s_auc": v[0], "add_auc": v[1], "pe_mean_m": v[2], "frames_with_pose": 100}

    metrics = None
    if status == "ok":
        metrics = {"backbone": backbone, "backbone_synthetic": backbone == "synthetic", "frames": 100,
                   "visual": pose(visual), "refined": pose(refined), "refined_frames": refined_frames,
                   "task_success": {"success": success}, "timing_ms": timing or {}}
    rid = f"{task}-{obj}-{backbone}-{variant}-s{seed}"
    return {"id": rid, "status": status, "error": None if status == "ok" else "boom",
            "spec": {"object": obj, "task": task, "backbone": backbone, "seed": seed, "variant": variant},
            "metrics": metrics, "backbone_timing_ms": backbone_timing}


def rows_by_method(table):
    return {r["Method"]: r for r in table.rows}


def test_a_table_without_rows_says_which_variants_it_needs():
    # A suite of `variants: [ours]` printed "(no episodes)" under Table I: it read as if nothing ran.
    only_ours = [record("ours"), record("ours", seed=1)]
    cell = tb.table1(only_ours).to_markdown().splitlines()[4]
    assert cell.startswith("| (none: this table compares the variants visual_only, ours over the same episodes; "
                           "this evaluation ran ours)")
    assert "this evaluation ran ours)" in tb.per_object(only_ours).to_markdown()
    assert "compares ours and one of the variants no_init" in tb.table4(only_ours).to_markdown()
    # Both variants, but no episode of the tasks it covers; and nothing at all.
    both = [record("ours", task="static"), record("visual_only", task="static")]
    assert "(no episodes of the tasks it covers, with both variants)" in tb.table1(both).to_markdown()
    assert "| (no episodes) |" in tb.table1([record("ours", status="failed")]).to_markdown()


def test_table1_alone_vs_vitadrake_with_relative_change():
    records = [
        record("visual_only", visual=(26.30, 21.09, 0.24)),
        record("ours", visual=(30.0, 25.0, 0.2), refined=(40.68, 33.68, 0.05)),
        # A key with only the "ours" run is left out of both rows (compared rows use the same episodes).
        record("ours", seed=1, refined=(0.0, 0.0, 1.0)),
        # A failed episode counts nowhere.
        record("visual_only", seed=2, status="failed"),
        record("ours", seed=2, refined=(0.0, 0.0, 1.0)),
    ]
    t = tb.table1(records)
    assert t.columns == ["Method", "ADD-S AUC", "ADD AUC", "PE (mm)", "episodes", "task success"]
    assert [r["Method"] for r in t.rows] == ["fp", "fp + vitadrake", "change"]
    alone, ours, change = t.rows
    assert alone["ADD-S AUC"] == pytest.approx(26.30) and alone["PE (mm)"] == pytest.approx(240.0)
    assert ours["ADD AUC"] == pytest.approx(33.68) and ours["episodes"] == 1 and ours["task success"] == "1/1"
    # (40.68 - 26.30) / 26.30 = +54.7%, (33.68 - 21.09) / 21.09 = +59.7%, (0.05 - 0.24) / 0.24 = -79.2%
    assert change["ADD-S AUC"] == "+55%" and change["ADD AUC"] == "+60%" and change["PE (mm)"] == "-79%"
    md = t.to_markdown()
    assert "| fp + vitadrake | 40.68 | 33.68 | 50.0 | 1 | 1/1 |" in md and "| change | +55% | +60% | -79% |" in md
    csv_lines = t.to_csv().splitlines()
    assert csv_lines[0] == "Method,ADD-S AUC,ADD AUC,PE (mm),episodes,task success"
    assert csv_lines[3].startswith("change,+55%,+60%,-79%")


def test_table1_on_vision_loss_is_its_own_table():
    records = [record("visual_only", visual=(30.0, 20.0, 0.04)), record("ours", refined=(35.0, 25.0, 0.02)),
               record("visual_only", task="pick_occluded", visual=(20.0, 10.0, 0.10)),
               record("ours", task="pick_occluded", refined=(40.0, 30.0, 0.01))]
    main, loss = tb.table1(records), tb.table1(records, vision_loss=True)
    assert rows_by_method(main)["fp"]["ADD-S AUC"] == 30.0        # the vision-loss episode is not in it
    assert loss.name == "table1_vision_loss"
    assert rows_by_method(loss)["fp"]["ADD-S AUC"] == 20.0 and rows_by_method(loss)["fp + vitadrake"]["PE (mm)"] == 10.0
    assert rows_by_method(loss)["change"]["ADD-S AUC"] == "+100%" and rows_by_method(loss)["change"]["PE (mm)"] == "-90%"
    goals = tb.goal_figures(records)
    assert goals["vision_loss"]["fp"]["pe_change_pct"] == pytest.approx(-90.0)
    assert goals["backbones"]["fp"]["pe_change_pct"] == pytest.approx(-50.0)
    assert "table1_vision_loss" in {t.name for t in tb.build_tables(records)}


def test_table1_labels_a_synthetic_backbone_and_averages_episodes():
    records = [record("visual_only", backbone="synthetic", seed=s, visual=(50.0 + 10 * s, 40.0, 0.01)) for s in (0, 1)]
    records += [record("ours", backbone="synthetic", seed=s, refined=(60.0 + 10 * s, 40.0, 0.02)) for s in (0, 1)]
    rows = rows_by_method(tb.table1(records))
    label = tb.SYNTHETIC_LABEL
    assert set(rows) == {label, f"{label} + vitadrake", "change"}
    assert rows[label]["ADD-S AUC"] == pytest.approx(55.0) and rows[f"{label} + vitadrake"]["ADD-S AUC"] == pytest.approx(65.0)
    assert rows["change"]["ADD-S AUC"] == "+18%" and rows["change"]["ADD AUC"] == "+0.0%" and rows["change"]["PE (mm)"] == "+100%"


def test_relative_change_and_its_format():
    assert tb.percent(54.68) == "+55%" and tb.percent(-79.2) == "-79%" and tb.percent(0.44) == "+0.4%"
    assert tb.percent(-2.5) == "-2.5%" and tb.percent(None) == "n/a"
    assert tb.relative_change(40.68, 26.30) == pytest.approx(54.68, abs=0.01)
    assert tb.relative_change(0.05, 0.24) == pytest.approx(-79.17, abs=0.01)
    assert tb.relative_change(1.0, 0.0) is None and tb.relative_change(None, 1.0) is None


def test_tables_2_3_4_compare_variants_on_common_episodes():
    values = {"ours": (40.0, 30.0, 0.05), "no_attraction": (39.0, 29.0, 0.06), "no_repulsion": (37.0, 30.0, 0.05),
              "no_regularization": (38.0, 31.0, 0.05), "icp": (28.0, 23.0, 0.05), "no_init": (40.0, 36.0, 0.06)}
    records = [record(v, refined=x) for v, x in values.items()]
    records.append(record("icp", seed=5, refined=(99.0, 99.0, 0.0)))   # no "ours" for seed 5: ignored
    t2 = tb.table2(records)
    assert t2.columns[:6] == ["Backbone", "Method", "ADD-S AUC", "ADD AUC", "PE (mm)", "vs ours ADD-S"]
    rows = rows_by_method(t2)
    assert list(rows) == ["without attractive loss", "without penetration loss", "without L2 loss", "all losses"]
    assert rows["without penetration loss"]["ADD-S AUC"] == pytest.approx(37.0)
    assert rows["without attractive loss"]["vs ours ADD-S"] == pytest.approx(-2.5)   # (39 - 40) / 40
    assert rows["all losses"]["vs ours ADD-S"] is None and rows["all losses"]["PE (mm)"] == pytest.approx(50.0)
    rows3 = rows_by_method(tb.table3(records))
    assert list(rows3) == ["ICP (point-to-point)", "ours (converged solve)"]   # no paper_adam episodes: no row
    assert rows3["ICP (point-to-point)"]["ADD-S AUC"] == pytest.approx(28.0) and rows3["ICP (point-to-point)"]["episodes"] == 1
    rows4 = rows_by_method(tb.table4(records))
    assert rows4["without initialization"]["ADD AUC"] == pytest.approx(36.0)
    assert rows4["with initialization"]["ADD AUC"] == pytest.approx(30.0)
    goals = tb.goal_figures(records)["backbones"]["fp"]["variants_vs_ours"]
    assert goals["icp"]["worse_than_ours"] and not goals["no_init"]["worse_than_ours"] and goals["no_init"]["equal"]


def test_table5_median_of_episode_medians_and_hz():
    def timing(m):
        return {"tactile": {"median": m, "p90": 2 * m, "frames": 10}, "feasibility": {"median": 3.0, "p90": 4.0, "frames": 10},
                "refinement": None, "total": None}
    records = [record("ours", seed=s, timing=timing(m), backbone_timing={"median": 10.0 * (s + 1), "p90": 20.0, "frames": 10})
               for s, m in enumerate((1.0, 2.0, 4.0))]
    records.append(record("icp", timing=timing(100.0)))   # only the "ours" variant is timed
    t = tb.table5(records)
    rows = {r["Module"]: r for r in t.rows}
    assert list(rows) == ["pose tracking (backbone)", "tactile point cloud", "feasibility checking"]
    assert rows["tactile point cloud"]["median (ms)"] == pytest.approx(2.0) and rows["tactile point cloud"]["p90 (ms)"] == pytest.approx(4.0)
    assert rows["tactile point cloud"]["Hz"] == pytest.approx(500.0) and rows["tactile point cloud"]["frames"] == 30
    assert rows["pose tracking (backbone)"]["median (ms)"] == pytest.approx(20.0) and rows["pose tracking (backbone)"]["episodes"] == 3


def test_static_control_flags_a_refinement_that_makes_it_worse():
    records = [record("ours", task="static", visual=(90.0, 80.0, 0.002), refined_frames=0),
               record("ours", task="static", backbone="bad", visual=(90.0, 80.0, 0.002), refined=(85.0, 80.0, 0.003))]
    rows = {r["Backbone"]: r for r in tb.static_control(records).rows}
    assert rows["fp"]["not worse"] == "yes" and rows["bad"]["not worse"] == "NO"
    assert rows["bad"]["ADD-S refined"] == pytest.approx(85.0) and rows["bad"]["PE refined (mm)"] == pytest.approx(3.0)
    # Static episodes never enter Tables I-IV.
    assert tb.table1(records).rows == []


def test_write_results_writes_every_table_results_and_report(tmp_path):
    records = [record("visual_only"), record("ours", refined=(40.68, 33.68, 0.05)), record("icp", refined=(30.0, 20.0, 0.1)),
               record("ours", task="static"), record("no_init", status="failed")]
    results = report.write_results(records, tmp_path, suite_name="hand", plots=False)
    names = ["table1_backbones", "table1_vision_loss", "per_object", "table2_losses", "table3_refinement",
             "table4_initialization", "table5_runtime", "static_control", "tasks"]
    for name in names:
        assert (tmp_path / "tables" / f"{name}.md").read_text().startswith("**")
        assert (tmp_path / "tables" / f"{name}.csv").exists()
    on_disk = json.loads((tmp_path / "results.json").read_text())
    assert set(on_disk["tables"]) == set(names) and on_disk == json.loads(json.dumps(results))
    assert on_disk["failures"] == [{"id": "pick-camera-fp-no_init-s0", "status": "failed", "error": "boom"}]
    assert on_disk["goals"]["backbones"]["fp"]["add_s_auc_change_pct"] == pytest.approx(54.68, abs=0.01)
    text = (tmp_path / "report.md").read_text()
    assert "Table I" in text and "Table V" in text and "Static control" in text and "pick-camera-fp-no_init-s0" in text
    assert "Per object, task and backbone" in text
    assert on_disk["tables"]["per_object"]["rows"][0]["ADD-S diff"] == pytest.approx(40.68 - 26.30)
    assert "worse at seeds" in on_disk["tables"]["per_object"]["columns"] and "| worse at seeds |" in text


def test_per_object_table_names_a_seed_made_worse_when_the_mean_is_better():
    # An L-bracket grasp: seed 1 worse by -0.72 ADD-S, -1.73 ADD and +1.53 mm PE, the 2-seed mean better,
    # and "worse in" empty: the seed's harm was averaged away.
    records = [
        record("visual_only", obj="l_bracket", task="grasp", seed=0, visual=(80.0, 60.0, 0.0100)),
        record("ours", obj="l_bracket", task="grasp", seed=0, refined=(85.0, 66.0, 0.0050)),
        record("visual_only", obj="l_bracket", task="grasp", seed=1, visual=(90.0, 70.0, 0.0040)),
        record("ours", obj="l_bracket", task="grasp", seed=1, refined=(89.28, 68.27, 0.00553)),
        # Seed 2 worse in PE alone; seed 3 has no pair and is left out.
        record("visual_only", obj="l_bracket", task="grasp", seed=2, visual=(80.0, 60.0, 0.0040)),
        record("ours", obj="l_bracket", task="grasp", seed=2, refined=(85.0, 66.0, 0.0045)),
        record("ours", obj="l_bracket", task="grasp", seed=3, refined=(0.0, 0.0, 1.0)),
    ]
    row = tb.per_object(records).rows[0]
    assert row["episodes"] == 3 and row["worse in"] is None
    assert row["ADD-S diff"] > 0 and row["ADD diff"] > 0 and row["PE diff (mm)"] < 0
    assert row["worse at seeds"] == "s1: ADD-S -0.72, ADD -1.73, PE +1.53 mm; s2: PE +0.50 mm"
    md = tb.per_object(records).to_markdown()
    assert "| 3 |  | s1: ADD-S -0.72, ADD -1.73, PE +1.53 mm; s2: PE +0.50 mm |" in md
    assert tb.per_object(records).to_csv().splitlines()[1].endswith(
        ',3,,"s1: ADD-S -0.72, ADD -1.73, PE +1.53 mm; s2: PE +0.50 mm"')


def test_per_object_table_shows_each_objects_difference_and_harm():
    records = [
        # camera pick: two seeds, vitadrake better on average.
        record("visual_only", seed=0, visual=(20.0, 10.0, 0.030)), record("ours", seed=0, refined=(30.0, 16.0, 0.010)),
        record("visual_only", seed=1, visual=(30.0, 20.0, 0.020)), record("ours", seed=1, refined=(40.0, 24.0, 0.012)),
        record("ours", seed=2, refined=(0.0, 0.0, 1.0)),               # no visual_only for seed 2: left out
        # mug pick: vitadrake makes it worse in ADD-S and PE (the harm an average over objects hides).
        record("visual_only", obj="mug", visual=(50.0, 40.0, 0.005)), record("ours", obj="mug", refined=(45.0, 41.0, 0.008)),
        # camera on a vision-loss task: its own row.
        record("visual_only", task="pick_occluded", visual=(10.0, 5.0, 0.1)),
        record("ours", task="pick_occluded", refined=(20.0, 15.0, 0.02)),
        # The static control and a failed episode are in no row.
        record("ours", task="static"), record("visual_only", obj="box", status="failed"), record("ours", obj="box"),
    ]
    t = tb.per_object(records)
    assert t.columns == tb.PER_OBJECT_COLUMNS
    rows = {(r["Object"], r["Task"], r["Backbone"]): r for r in t.rows}
    assert list(rows) == [("camera", "pick", "fp"), ("camera", "pick_occluded", "fp"), ("mug", "pick", "fp")]
    cam = rows[("camera", "pick", "fp")]
    assert cam["episodes"] == 2 and cam["ADD-S alone"] == pytest.approx(25.0) and cam["ADD-S + vitadrake"] == pytest.approx(35.0)
    assert cam["ADD-S diff"] == pytest.approx(10.0) and cam["ADD diff"] == pytest.approx(5.0)
    assert cam["PE alone (mm)"] == pytest.approx(25.0) and cam["PE diff (mm)"] == pytest.approx(-14.0)
    assert cam["worse in"] is None
    mug = rows[("mug", "pick", "fp")]
    assert mug["ADD-S diff"] == pytest.approx(-5.0) and mug["ADD diff"] == pytest.approx(1.0)
    assert mug["PE diff (mm)"] == pytest.approx(3.0) and mug["worse in"] == "ADD-S AUC, PE (mm)"
    assert rows[("camera", "pick_occluded", "fp")]["ADD-S diff"] == pytest.approx(10.0)
    md = t.to_markdown()
    assert ("| mug | pick | fp | 50.00 | 45.00 | -5.00 | 40.00 | 41.00 | +1.00 | 5.0 | 8.0 | +3.00 | 1 | ADD-S AUC, PE (mm) "
            "| s0: ADD-S -5.00, PE +3.00 mm |") in md
    assert cam["worse at seeds"] is None      # better at each seed: no seed listed
    assert t.to_csv().splitlines()[0] == ",".join(tb.PER_OBJECT_COLUMNS)


# ---------------------------------------------------------------------------------------------------
# Suites and the store


def test_shipped_suites_expand_to_distinct_deterministic_episodes():
    quick = ev.expand_suite(ev.SUITES["quick"])
    assert len(quick) == len({s.id for s in quick}) == 21
    assert [s.id for s in quick] == [s.id for s in ev.expand_suite(ev.SUITES["quick"])]
    assert {s.variant for s in quick} == set(ev.TABLE_VARIANTS)
    assert {s.task for s in quick} == {"pick", "static", "pick_occluded", "pick_out_of_view"}
    # The vision-loss picks: each backbone alone and + vitadrake.
    loss = {(s.task, s.backbone, s.variant) for s in quick if s.task in tb.VISION_LOSS_TASKS}
    assert loss == {(t, b, v) for t in tb.VISION_LOSS_TASKS for b in ("depth_tracker", "synthetic")
                    for v in ("ours", "visual_only")}
    paper = ev.expand_suite(ev.SUITES["paper"])
    assert len(paper) == len({s.id for s in paper}) == 3480
    assert {s.task for s in paper} >= set(tb.VISION_LOSS_TASKS)
    # Every episode's overrides load into a valid scenario.
    from vitadrake.scenario import validate_scenario

    for spec in quick:
        scenario = ev.load_episode_scenario(spec)
        validate_scenario(scenario)
        assert scenario.random_seed == spec.seed and scenario.objects[0].name == spec.object
        if spec.variant == "icp":
            assert scenario.estimator.refiner.method == "icp"
        if spec.variant == "no_repulsion":
            assert scenario.estimator.refiner.repulsion is False


def test_a_shipped_object_is_drawn_where_the_scenario_draws_its_object():
    from vitadrake.paths import diagrams_dir
    from vitadrake.scenario import load_scenario

    base = load_scenario(diagrams_dir() / "sim_pick.yaml")
    swapped = ev.with_shipped_object(base, "spray_nozzle")
    assert swapped.objects[0].name == "spray_nozzle" and base.objects[0].name == "camera"
    t_base, t_new = base.objects[0].X_WO_initial.translation, swapped.objects[0].X_WO_initial.translation
    if hasattr(t_base, "min"):
        np.testing.assert_allclose(np.asarray(t_new.min)[:2], np.asarray(t_base.min)[:2])
        np.testing.assert_allclose(np.asarray(t_new.max)[:2], np.asarray(t_base.max)[:2])
        assert np.asarray(t_new.min)[2] == np.asarray(t_new.max)[2] == pytest.approx(0.0001, abs=1e-6)
    else:
        np.testing.assert_allclose(np.asarray(t_new)[:2], np.asarray(t_base)[:2])
    assert ev.with_shipped_object(base, "camera") is base


def test_store_never_overwrites_a_finished_result(tmp_path):
    store = ev.EpisodeStore(tmp_path)
    ok = dict(record("ours"), trajectory_npz=b"first")
    assert store.save(ok)
    before = store.path(ok["id"]).read_bytes()
    assert not store.save(dict(record("ours", refined=(1.0, 1.0, 1.0)), trajectory_npz=b"second"), replace=True)
    assert store.path(ok["id"]).read_bytes() == before and store.trajectory_path(ok["id"]).read_bytes() == b"first"
    failed = record("icp", status="failed")
    assert store.save(failed)
    assert not store.save(record("icp"))                 # a failed record stays unless retried ...
    assert store.save(record("icp"), replace=True)       # ... which replaces it
    assert store.load(failed["id"])["status"] == "ok"
    assert not [p for p in tmp_path.rglob("*") if ".tmp" in p.name]


def test_rerun_reuses_records_already_written(tmp_path):
    suite = ev.Suite("one", (ev.Group(("camera",), ("static",), ("synthetic",), (0,), ("ours",), duration_s=1.0),))
    (spec,) = ev.expand_suite(suite)
    store = ev.EpisodeStore(tmp_path)
    store.save(dict(record("ours", task="static", backbone="synthetic"), id=spec.id, spec=spec.to_dict()))
    before = store.path(spec.id).read_bytes()
    summary = ev.run_suite(suite, tmp_path, workers=0, progress=False, report=False)
    assert summary["ran"] == 0 and summary["reused"] == 1
    assert store.path(spec.id).read_bytes() == before


# ---------------------------------------------------------------------------------------------------
# Real episodes: the pool, failures, Ray, the CLI

TINY = ev.Suite("tiny", (ev.Group(("camera",), ("static",), ("synthetic",), (0,), ("ours",), duration_s=1.0),),
                timeout_s=300.0)


def raising_backbone(scenario, object_model, camera_info, object_label):
    raise RuntimeError("this backbone cannot be built")


def crashing_backbone(scenario, object_model, camera_info, object_label):
    os._exit(7)


def sleeping_backbone(scenario, object_model, camera_info, object_label):
    time.sleep(600)


def comparable(rec):
    """The deterministic part of a record: everything but timings, hosts and process ids."""
    m = dict(rec["metrics"])
    for key in ("timing_ms", "wall_time_s", "build_time_s", "real_time_factor", "profile"):
        m.pop(key, None)
    return m


@pytest.fixture(scope="module")
def pool_run(tmp_path_factory):
    """The tiny suite plus a raising, a crashing and a timed-out custom backbone, in a pool of 2."""
    out = tmp_path_factory.mktemp("pool")
    backbones = {"raising": ev.BackboneFactory(raising_backbone, base="synthetic"),
                 "crashing": ev.BackboneFactory(crashing_backbone, base="synthetic")}
    suite = ev.Suite("tiny_faults", TINY.groups + (ev.Group(("camera",), ("static",), ("raising", "crashing"), (0,),
                                                             ("ours",), duration_s=1.0),), timeout_s=300.0)
    summary = ev.run_suite(suite, out, workers=2, progress=False, backbones=backbones)
    return out, summary


def test_pool_records_failures_and_goes_on(pool_run):
    out, summary = pool_run
    by_backbone = {r["spec"]["backbone"]: r for r in summary["records"]}
    assert set(by_backbone) == {"synthetic", "raising", "crashing"}
    assert by_backbone["synthetic"]["status"] == "ok"
    m = by_backbone["synthetic"]["metrics"]
    assert m["frames"] >= 29 and m["visual"]["add_s_auc"] > 0 and m["backbone_synthetic"]   # 1 s at 30 Hz
    assert by_backbone["synthetic"]["backbone_timing_ms"]["frames"] >= m["frames"]
    assert by_backbone["raising"]["status"] == "failed"
    assert "this backbone cannot be built" in by_backbone["raising"]["error"]
    assert "RuntimeError" in by_backbone["raising"]["traceback"]
    assert by_backbone["crashing"]["status"] == "failed" and "exit code 7" in by_backbone["crashing"]["error"]
    for r in summary["records"]:
        assert json.loads((out / "episodes" / f"{r['id']}.json").read_text())["status"] == r["status"]
    assert (out / "episodes" / f"{by_backbone['synthetic']['id']}.npz").exists()
    results = json.loads((out / "results.json").read_text())
    assert {f["status"] for f in results["failures"]} == {"failed"} and len(results["failures"]) == 2
    assert "static_control" in results["tables"] and (out / "report.md").exists()
    assert any(p.name.startswith("episode_static-camera-synthetic") for p in (out / "plots").glob("*.png"))


def test_pool_rerun_keeps_finished_results(pool_run):
    out, summary = pool_run
    ok = next(r for r in summary["records"] if r["status"] == "ok")
    before = (out / "episodes" / f"{ok['id']}.json").read_bytes()
    again = ev.run_suite(TINY, out, workers=2, progress=False, report=False)
    assert again["ran"] == 0 and again["reused"] == 1
    assert (out / "episodes" / f"{ok['id']}.json").read_bytes() == before


def test_pool_times_out_an_episode_and_runs_the_next(tmp_path):
    (ok_spec,) = ev.expand_suite(TINY)
    (slow,) = ev.expand_suite(TINY, backbones={"sleeping": ev.BackboneFactory(sleeping_backbone, base="synthetic")})
    slow = dataclasses.replace(ok_spec, id="slow", backbone="sleeping", timeout_s=3.0,
                               factory=ev.BackboneFactory(sleeping_backbone, base="synthetic"))
    records = []
    ev.run_pool([slow, ok_spec], workers=1, on_done=records.append)
    assert [r["id"] for r in records] == ["slow", ok_spec.id]
    assert records[0]["status"] == "timeout" and "timed out" in records[0]["error"]
    assert records[1]["status"] == "ok"


def test_ray_gives_the_pools_results(pool_run, tmp_path):
    ray = pytest.importorskip("ray")
    out, summary = pool_run
    pool_record = next(r for r in summary["records"] if r["status"] == "ok")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"VITADRAKE_CACHE": os.environ["VITADRAKE_CACHE"]}})
    try:
        ray_summary = ev.run_suite(TINY, tmp_path, ray_address="auto", progress=False)
    finally:
        ray.shutdown()
    (ray_record,) = ray_summary["records"]
    assert ray_record["status"] == "ok", ray_record["error"]
    assert ray_record["id"] == pool_record["id"]
    assert comparable(ray_record) == comparable(pool_record)
    with np.load(out / "episodes" / f"{pool_record['id']}.npz") as a, np.load(tmp_path / "episodes" / f"{ray_record['id']}.npz") as b:
        assert set(a.files) == set(b.files)
        for key in a.files:
            np.testing.assert_array_equal(a[key], b[key])
    assert "ray" in json.loads((tmp_path / "results.json").read_text())["run"]["runner"]


def test_cli_evaluate_writes_tables_plots_and_report(tmp_path, capsys):
    from vitadrake.cli import main

    suite_file = tmp_path / "suite.json"
    suite_file.write_text(json.dumps({"name": "cli", "groups": [{"objects": ["camera"], "tasks": ["static"],
                                      "backbones": ["synthetic"], "seeds": [1], "variants": ["ours"], "duration_s": 1.0}]}))
    out = tmp_path / "out"
    assert main(["evaluate", "--suite", str(suite_file), "--output", str(out), "--workers", "0", "--quiet"]) == 0
    for name in ("table1_backbones", "table2_losses", "table3_refinement", "table4_initialization", "table5_runtime",
                 "static_control"):
        assert (out / "tables" / f"{name}.md").exists() and (out / "tables" / f"{name}.csv").exists()
    results = json.loads((out / "results.json").read_text())
    assert results["suite"] == "cli" and len(results["episodes"]) == 1 and results["episodes"][0]["status"] == "ok"
    static = results["tables"]["static_control"]["rows"]
    assert len(static) == 1 and static[0]["not worse"] == "yes"
    report = (out / "report.md").read_text()
    assert "plots/runtime.png" in report and (out / "plots" / "runtime.png").stat().st_size > 0
    assert "1 episodes (1 run" in capsys.readouterr().out
    assert main(["evaluate", "--suite", "no-such-suite", "--output", str(out)]) == 2


def test_suite_files_are_checked(tmp_path, capsys):
    from vitadrake.cli import main

    good = tmp_path / "good.yaml"
    good.write_text("name: mine\ngroups:\n  - {objects: [camera], tasks: [grasp], backbones: [depth_tracker], seeds: [0, 1], "
                    "variants: [ours, icp]}\n")
    suite = ev.load_suite(good)
    assert suite.name == "mine" and len(ev.expand_suite(suite)) == 4
    assert main(["evaluate", "--suite", str(good), "--list"]) == 0
    listed = capsys.readouterr().out.split()
    assert listed == [s.id for s in ev.expand_suite(suite)]
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"groups": [{"objects": ["camera"], "tasks": ["grasp"], "backbones": ["x"], "seeds": [0],
                                           "variant": ["ours"]}]}))
    with pytest.raises(ValueError, match="missing \\['variants'\\], unknown \\['variant'\\]"):
        ev.load_suite(bad)
    with pytest.raises(ValueError, match="unknown estimator variant"):
        ev.expand_suite(ev.Suite("v", (ev.Group(("camera",), ("grasp",), ("synthetic",), (0,), ("nope",)),)))
    with pytest.raises(ValueError, match="unknown backbone"):
        ev.expand_suite(ev.Suite("b", (ev.Group(("camera",), ("grasp",), ("mine",), (0,), ("ours",)),)))


# ---------------------------------------------------------------------------------------------------
# Your own meshes in a suite (issue 12, item 5)


def _mesh_files(folder):
    import trimesh

    from vitadrake.geometry.mesh_io import write_obj_with_normals

    (folder / "parts").mkdir(parents=True, exist_ok=True)
    write_obj_with_normals(trimesh.creation.box(extents=(0.05, 0.04, 0.07)), folder / "mine.obj")
    trimesh.creation.cylinder(radius=20.0, height=70.0, sections=32).export(folder / "parts" / "part.stl")   # mm
    open_box = trimesh.creation.box(extents=(0.05, 0.04, 0.07))
    open_box.update_faces(np.arange(1, len(open_box.faces)))   # one triangle missing: a hole
    write_obj_with_normals(open_box, folder / "open.obj")
    leaning = trimesh.creation.box(extents=(0.05, 0.05, 0.08))    # on one edge, turned 60 degrees: it falls
    leaning.apply_transform(trimesh.transformations.rotation_matrix(np.radians(60), [1, 0, 0]))
    write_obj_with_normals(leaning, folder / "leaning.obj")
    (folder / "folder.obj").mkdir(exist_ok=True)
    return folder


def test_suite_objects_may_be_your_own_meshes(tmp_path):
    from vitadrake.paths import diagrams_dir
    from vitadrake.scenario import load_scenario, validate_scenario

    _mesh_files(tmp_path)
    suite_file = tmp_path / "mine.yaml"
    suite_file.write_text("name: mine\ngroups:\n  - objects: [camera, mine.obj, {mesh: parts/part.stl, scale: 0.001}]\n"
                          "    tasks: [pick]\n    backbones: [synthetic]\n    seeds: [0, 1]\n    variants: [ours]\n")
    suite = ev.load_suite(suite_file)
    camera, mine, part = suite.groups[0].objects
    assert camera == "camera"
    assert mine == ev.MeshObject(str((tmp_path / "mine.obj").resolve()), 1.0)          # relative to the suite file
    assert part.mesh == str((tmp_path / "parts" / "part.stl").resolve()) and part.scale == 0.001
    specs = ev.expand_suite(suite)
    assert [s.object for s in specs] == ["camera", "camera", "mine", "mine", "part", "part"]   # named by file stem
    assert all(s.id.startswith(f"pick-{s.object}-synthetic-ours-s") for s in specs)
    assert [s.id for s in specs] == [s.id for s in ev.expand_suite(ev.load_suite(suite_file))]   # deterministic
    # The shipped object's ids are the same in any suite; editing a mesh makes new episodes.
    shipped = ev.expand_suite(ev.Suite("c", (ev.Group(("camera",), ("pick",), ("synthetic",), (0, 1), ("ours",)),)))
    assert [s.id for s in specs[:2]] == [s.id for s in shipped]
    base = load_scenario(diagrams_dir() / "sim_pick.yaml")
    for spec in specs[2:]:
        scenario = validate_scenario(ev.load_episode_scenario(spec))
        obj = scenario.objects[0]
        assert obj.name == spec.object and obj.mesh and not obj.description and obj.mesh_scale == 1.0
        # Drawn where the scenario draws its object, standing on the table: a metre copy, recentred.
        t, t_base = obj.X_WO_initial.translation, base.objects[0].X_WO_initial.translation
        np.testing.assert_allclose(np.asarray(t.min)[:2], np.asarray(t_base.min)[:2])
        import trimesh

        recentred = trimesh.load(obj.mesh, force="mesh")
        np.testing.assert_allclose(recentred.center_mass, 0.0, atol=1e-9)        # its frame: its centre of mass
        assert np.asarray(t.min)[2] == pytest.approx(-recentred.bounds[0, 2] + 0.0001)
    assert np.ptp(trimesh.load(ev.load_episode_scenario(specs[4]).objects[0].mesh, force="mesh").bounds[:, 2]) \
        == pytest.approx(0.07)                                                   # millimetres became metres
    # A Python suite may name meshes too.
    (py_spec,) = ev.expand_suite(ev.Suite("p", (ev.Group((str(tmp_path / "mine.obj"),), ("pick",), ("synthetic",), (0,),
                                                       ("ours",)),)))
    assert py_spec.object == "mine" and py_spec.id == specs[2].id


@pytest.mark.parametrize("objects, match", [
    ("[camera, nowhere.obj]", r"groups\[0\]\.objects\[1\]: mesh file .*nowhere\.obj' does not exist"),
    ("[folder.obj]", r"groups\[0\]\.objects\[0\]: '.*folder\.obj' is a folder; expected a mesh file"),
    ("[camra]", r"groups\[0\]\.objects\[0\]: 'camra' is neither a shipped object .* nor a mesh file"),
    ("[{mesh: mine.obj, scael: 2}]", r"groups\[0\]\.objects\[0\]: a mesh object is"),
    ("[{mesh: mine.obj, scale: 0}]", r"groups\[0\]\.objects\[0\]\.scale: must be a positive number"),
    ("[{mesh: parts/part.stl}]", r"groups\[0\]\.objects\[0\]: 'part\.stl' is 4000 x 4000 x 7000 cm|"
                                 r"groups\[0\]\.objects\[0\]: 'part\.stl' is 40 x 40 x 70 m, too big for the hand"),
    ("[mine.obj, {mesh: parts/part.stl, scale: 0.001, name: mine}]", r"groups\[0\]\.objects\[1\]: the name 'mine' is taken"),
    ("[]", r"groups\[0\]\.objects: a non-empty list"),
    ("[camera, open.obj]", r"groups\[0\]\.objects\[1\]: mesh '.*open\.obj' is not watertight"),
    ("[leaning.obj]", r"groups\[0\]\.objects\[0\]: 'leaning\.obj' would not stand on the table upright as its "
                      r"file has it: its centre of mass lies 22\.1 mm outside"),
])
def test_suite_mesh_objects_are_checked_naming_the_entry(tmp_path, objects, match):
    _mesh_files(tmp_path)
    suite_file = tmp_path / "bad.yaml"
    suite_file.write_text(f"groups:\n  - {{objects: {objects}, tasks: [pick], backbones: [synthetic], seeds: [0], "
                          "variants: [ours]}\n")
    with pytest.raises((ValueError, FileNotFoundError), match=match):
        ev.load_suite(suite_file)


@pytest.mark.parametrize("progress", [True, False])
def test_a_users_mesh_is_baked_once_before_the_pool_not_by_every_worker(tmp_path, capfd, progress):
    """Two workers, two episodes of a mesh no one has baked yet (its size drawn for this run, so no cache
    holds it): its signed-distance grid is baked once, by the suite, and both episodes use it. Without
    progress (``evaluate --quiet``) the bake is silent too."""
    import trimesh

    from vitadrake.geometry.mesh_io import write_obj_with_normals

    size = 0.04 + 0.01 * np.random.default_rng().random()
    write_obj_with_normals(trimesh.creation.box(extents=(size, 0.04, 0.06)), tmp_path / "fresh.obj")
    suite = ev.Suite("fresh", (ev.Group((str(tmp_path / "fresh.obj"),), ("static",), ("synthetic",), (0, 1), ("ours",),
                                        duration_s=0.5),), timeout_s=300.0)
    summary = ev.run_suite(suite, tmp_path / "out", workers=2, progress=progress, report=False)
    assert [r["status"] for r in summary["records"]] == ["ok", "ok"], [r.get("traceback") for r in summary["records"]]
    err = capfd.readouterr().err
    assert err.count("baking signed distance of fresh: 100%") == (1 if progress else 0), err
    if not progress:
        assert "baking" not in err, err


def test_an_unplannable_mesh_is_recorded_as_a_failed_task_not_a_failed_episode(tmp_path):
    """The washer of tests/test_station.py (same bytes, so its grids are baked once) in a suite: its grasp
    cannot be planned; the episode is ``ok`` and its task failed, with the reason."""
    from test_station import washer_mesh

    from vitadrake.geometry.mesh_io import write_obj_with_normals

    write_obj_with_normals(washer_mesh(), tmp_path / "washer.obj")
    suite = ev.Suite("w", (ev.Group((str(tmp_path / "washer.obj"),), ("grasp",), ("synthetic",), (0,), ("ours",)),))
    (spec,) = ev.expand_suite(suite)
    # A shorter grasp than the shipped one (approach 0.5 s, close 0.2 s), to keep the test short.
    text = json.loads(spec.scenario_text)
    text.update(duration_s=1.2, task={"name": "grasp", "parameters": {"approach_s": 0.5, "close_s": 0.2}})
    record = ev.execute_episode(dataclasses.replace(spec, scenario_text=json.dumps(text)))
    assert record["status"] == "ok", record["traceback"]
    task = record["metrics"]["task_success"]
    assert task["success"] is False and task["checks"]["planned"] is False
    assert task["reason"].startswith("no arm motion could be planned") and record["metrics"]["object"] == "washer"
    assert record["trajectory_npz"]
    (row,) = tb.task_table([record]).rows
    assert row["Object"] == "washer" and row["failed episodes"] == 0 and row["task success"] == "0/1"


@pytest.mark.parametrize("group, match", [
    ("{objects: [camera], tasks: pick, backbones: [synthetic], seeds: [0], variants: [ours]}", r"groups\[0\]\.tasks: a non-empty list"),
    ("{objects: [camera], tasks: [pick], backbones: [synthetic], seeds: [zero], variants: [ours]}", r"groups\[0\]\.seeds\[0\]: a non-negative integer"),
    ("{objects: [camera], tasks: [pick], backbones: [synthetic], seeds: [-1], variants: [ours]}", r"groups\[0\]\.seeds\[0\]: a non-negative integer is needed, got -1"),
    ("{objects: [camera], tasks: [pick], backbones: [synthetic], seeds: [0], variants: [ours], duration_s: -1}",
     r"groups\[0\]\.duration_s: a positive number"),
    ("{objects: [camera], tasks: [[pick]], backbones: [synthetic], seeds: [0], variants: [ours]}", r"groups\[0\]\.tasks\[0\]: a name"),
    ("just text", r"groups\[0\]: a group is a mapping"),
    ("{objects: [camera", r"not valid JSON or YAML"),
])
def test_malformed_suite_files_are_one_line_errors(tmp_path, capsys, group, match):
    import re

    from vitadrake.cli import main

    suite_file = tmp_path / "bad.yaml"
    suite_file.write_text(f"groups:\n  - {group}\n")
    assert main(["evaluate", "--suite", str(suite_file), "--list"]) == 2
    err = capsys.readouterr().err
    assert re.search(match, err) and "Traceback" not in err, err


def test_a_suite_file_names_a_shipped_backbone_with_parameters_of_its_own(tmp_path, monkeypatch):
    """``backbones: {dt_incl: {base: depth_tracker, parameters: {exclude_robot: false}}}``: its episodes
    are the depth tracker's with those parameters, under their own name (their own rows in the tables,
    their own ids); a short sim_static episode runs with the option off, through the worker's path."""
    path = tmp_path / "mine.yaml"
    path.write_text("name: mine\nbackbones:\n  dt_incl: {base: depth_tracker, parameters: {exclude_robot: false}}\n"
                    "groups:\n  - {objects: [camera], tasks: [static], backbones: [depth_tracker, dt_incl], "
                    "seeds: [0], variants: [visual_only]}\n")
    suite = ev.load_suite(path)
    plain, named = ev.expand_suite(suite)
    assert named.backbone == "dt_incl" and plain.id != named.id
    assert json.loads(named.scenario_text)["backbone"] == {"name": "depth_tracker", "parameters": {"exclude_robot": False}}
    from vitadrake.backbones.depth_tracker import DepthTracker

    masks, real = [], DepthTracker.read_robot_mask

    def recording(self, context):
        masks.append(real(self, context))
        return masks[-1]

    monkeypatch.setattr(DepthTracker, "read_robot_mask", recording)
    text = json.loads(named.scenario_text)
    text.update(duration_s=0.2)
    record = ev.execute_episode(dataclasses.replace(named, scenario_text=json.dumps(text)))
    assert record["status"] == "ok", record["traceback"]
    assert record["metrics"]["backbone"] == "dt_incl" and record["metrics"]["first_registration"] is not None
    assert masks and all(m is None for m in masks)   # the option was off (on by default: a mask each frame)
    plain_text = json.loads(plain.scenario_text)
    plain_text.update(duration_s=0.2)
    masks.clear()
    assert ev.execute_episode(dataclasses.replace(plain, scenario_text=json.dumps(plain_text)))["status"] == "ok"
    assert masks and all(m is not None and m.shape == (240, 320) for m in masks)
    for entry, match in (("{depth_tracker: {base: depth_tracker}}", "name of a shipped backbone"),
                         ("{mine: {base: nope}}", "needs base"),
                         ("{mine: {base: depth_tracker, parameters: {a: [1]}}}", "mine.parameters"),
                         # refused before any episode runs, as each episode would refuse them
                         ("{mine: {base: depth_tracker, parameters: {support_plane_ring_px: -3}}}",
                          r"mine\.parameters: .*support_plane_ring_px must be a non-negative integer"),
                         ("{mine: {base: depth_tracker, parameters: {nope: 3}}}", r"mine\.parameters: .*nope"),
                         ("{mine: {base: synthetic, parameters: {nope: 3}}}", r"mine\.parameters: .*synthetic")):
        path.write_text(f"backbones: {entry}\ngroups:\n  - {{objects: [camera], tasks: [static], "
                        "backbones: [depth_tracker], seeds: [0], variants: [ours]}\n")
        with pytest.raises(ValueError, match=match):
            ev.load_suite(path)


@pytest.mark.parametrize("how", ["SIGTERM to evaluate", "Ctrl-C to its process group"])
def test_evaluate_stopped_keeps_its_finished_episodes_and_stops_its_workers(tmp_path, how):
    """A real signal to a real `vitadrake evaluate` while its two workers run long episodes, one short one
    finished. SIGTERM (as `timeout` sends it) killed the parent alone, silently (exit code -15), and left its
    workers running their episodes; Ctrl-C printed a worker's KeyboardInterrupt traceback."""
    import signal
    import subprocess
    import sys
    from pathlib import Path

    suite_file = tmp_path / "suite.json"
    group = {"objects": ["camera"], "tasks": ["static"], "backbones": ["synthetic"], "variants": ["ours"]}
    suite_file.write_text(json.dumps({"name": "stopped", "groups": [{**group, "seeds": [0], "duration_s": 0.3},
                                                                    {**group, "seeds": [1, 2], "duration_s": 60.0}]}))
    out = tmp_path / "out"
    # With SIGINT's default action in it: a suite started in the background of a script runs with SIGINT
    # ignored, which the child would inherit, and the Ctrl-C would never reach it.
    proc = subprocess.Popen([sys.executable, "-m", "vitadrake.cli", "evaluate", "--suite", str(suite_file),
                             "--output", str(out), "--workers", "2"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            start_new_session=True, preexec_fn=sigint_default)
    err = b""
    try:
        err = stderr_until(proc, b"1/3 episodes", 300)
        assert b"1/3 episodes" in err, err[-2000:]
        children = [int(p) for p in Path(f"/proc/{proc.pid}/task/{proc.pid}/children").read_text().split()]
        workers = [pid for pid in children if b"spawn_main" in Path(f"/proc/{pid}/cmdline").read_bytes()]
        if how == "SIGTERM to evaluate":
            proc.send_signal(signal.SIGTERM)
        else:
            os.killpg(proc.pid, signal.SIGINT)
        _, rest = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    err = (err + rest).decode()
    assert proc.returncode == (143 if how == "SIGTERM to evaluate" else 130), err[-3000:]
    assert "Traceback" not in err, err
    said = "terminated (SIGTERM)" if how == "SIGTERM to evaluate" else "interrupted"
    assert f"vitadrake evaluate: {said}; the finished episodes are kept in {out / 'episodes'}" in err, err
    records = [json.loads(p.read_text()) for p in (out / "episodes").glob("*.json")]
    assert [(r["spec"]["seed"], r["status"]) for r in records] == [(0, "ok")]
    time.sleep(1.0)
    running = [pid for pid in workers if Path(f"/proc/{pid}").exists()
               and Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] != "Z"]
    assert len(workers) >= 2 and not running, (workers, running)


def test_an_episode_recorded_before_its_shipped_scenario_changed_is_not_reused(tmp_path, monkeypatch):
    """The id covers the shipped scenario file's content: a rerun into the same folder after a scenario
    changed (sim_pick_out_of_view's return, turned a quarter turn) runs its episodes again."""
    import shutil

    import vitadrake.paths
    from vitadrake.paths import diagrams_dir

    suite = ev.Suite("c", (ev.Group(("camera",), ("pick", "grasp"), ("synthetic",), (0,), ("ours",)),))
    before = [s.id for s in ev.expand_suite(suite)]
    copy = tmp_path / "diagrams"
    shutil.copytree(diagrams_dir(), copy)
    monkeypatch.setattr(vitadrake.paths, "diagrams_dir", lambda: copy)
    assert [s.id for s in ev.expand_suite(suite)] == before                  # the same files: the same ids
    text = (copy / "sim_pick.yaml").read_text()
    (copy / "sim_pick.yaml").write_text(text.replace("duration_s: 8.0", "duration_s: 9.0"))
    assert "duration_s: 9.0" in (copy / "sim_pick.yaml").read_text()
    pick, grasp = [s.id for s in ev.expand_suite(suite)]
    assert pick != before[0] and grasp == before[1]                           # only the changed scenario's



def test_an_episode_recorded_by_other_code_or_another_model_of_its_object_is_not_reused(tmp_path, monkeypatch):
    """The id covers vitadrake's source and the shipped object's files: a rerun into the same folder after
    the refiner changed (the table became a support plane), or after an object's mesh was edited, runs
    the episodes again instead of reusing records the current code would not write."""
    import shutil

    import vitadrake.paths
    from vitadrake.paths import models_dir

    suite = ev.Suite("c", (ev.Group(("camera", "mug"), ("pick",), ("synthetic",), (0,), ("ours",)),))
    before = [s.id for s in ev.expand_suite(suite)]
    assert [s.id for s in ev.expand_suite(suite)] == before                  # deterministic
    copy = tmp_path / "models"
    shutil.copytree(models_dir(), copy)
    monkeypatch.setattr(vitadrake.paths, "models_dir", lambda: copy)
    assert [s.id for s in ev.expand_suite(suite)] == before                  # the same files: the same ids
    obj = copy / "objects" / "mug" / "mug.obj"
    obj.write_text(obj.read_text() + "\n# edited\n")
    camera, mug = [s.id for s in ev.expand_suite(suite)]
    assert camera == before[0] and mug != before[1]                           # only the edited object's
    monkeypatch.setattr(ev, "source_digest", lambda: "other code")
    assert all(a != b for a, b in zip([s.id for s in ev.expand_suite(suite)], before))
    # The digest itself follows the source: an edited module changes it.
    package = tmp_path / "pkg"
    package.mkdir()
    (package / "a.py").write_text("x = 1\n")
    first = ev._tree_digest(package, "*.py")
    (package / "a.py").write_text("x = 2\n")
    assert ev._tree_digest(package, "*.py") != first


def test_the_report_says_when_its_tables_are_written_and_how_far_the_plots_are(pool_run, tmp_path, capsys):
    """A paper suite's plots compute every episode's per-frame errors, about half a second each: minutes
    of silence after the last episode, unless the report says where it is."""
    import shutil

    from vitadrake.eval import report

    out, summary = pool_run
    ok = next(r for r in summary["records"] if r["status"] == "ok")
    (tmp_path / "episodes").mkdir()
    records = []
    for k in range(3):   # the static episode's record and trajectory, as three picks of it
        rid = f"{ok['id']}-as-pick-{k}"
        shutil.copy(out / "episodes" / f"{ok['id']}.npz", tmp_path / "episodes" / f"{rid}.npz")
        records.append({**ok, "id": rid, "spec": {**ok["spec"], "id": rid, "task": "pick", "seed": k}})
    capsys.readouterr()
    report.write_results(records, tmp_path, suite_name="progress", progress=True)
    err = capsys.readouterr().err
    assert f"tables written to {tmp_path / 'tables'}" in err
    assert "plots: per-frame errors of 3/3 episodes" in err
    report.write_results(records, tmp_path / "quiet", suite_name="progress", plots=False)
    assert capsys.readouterr().err == ""

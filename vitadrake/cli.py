"""The ``vitadrake`` command line."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _simulate(args) -> int:
    import numpy as np

    from vitadrake.eval.episode import print_profile, print_summary, run_episode
    from vitadrake.paths import diagrams_dir
    from vitadrake.scenario import load_scenario, validate_scenario, with_object_in_frame

    filename = args.scenario if args.scenario else diagrams_dir() / "sim_pick.yaml"
    scenario = load_scenario(filename, args.scenario_name, args.scenario_text)
    notes = {}
    if args.object:
        # The poses are of the mesh's centre of mass: p_MO, where that is in the file.
        scenario, p_MO = with_object_in_frame(scenario, args.object, args.object_scale)
        notes["object_frame"] = {"mesh": str(Path(args.object).resolve()), "mesh_scale": float(args.object_scale),
                                 "p_MO_m": [float(v) for v in p_MO],
                                 "about": "the object's frame O is the mesh's centre of mass (of the solid); p_MO_m "
                                          "is where it lies in the mesh file's frame M (its axes, "
                                          "scaled to metres), so X_WM = X_WO * [I, -p_MO_m]"}
        if np.any(np.abs(p_MO) > 1e-9):
            shown = (np.round(p_MO, 4) + 0.0).tolist()      # + 0.0: no "-0.0"
            print(f"vitadrake simulate: the object's poses are of its centre of mass, at {shown} m in "
                  f"{args.object}'s frame", file=sys.stderr)
    validate_scenario(scenario)   # before anything reads the scenario: errors name the field
    if args.meshcat:
        scenario.meshcat = True
    output = Path(args.output)
    print(f"vitadrake simulate: {filename} (task {scenario.task.name}, object {scenario.objects[0].name}, backbone "
          f"{scenario.backbone.name}) -> {output}/", file=sys.stderr)
    metrics = run_episode(scenario, str(output), progress=not args.quiet, keep_on_interrupt=True, notes=notes)
    if metrics.get("interrupted"):
        # As `vitadrake run` ends on Ctrl-C: what was simulated is written and summarised (exit code 0);
        # the comparison run is not started.
        print_summary(metrics)
        print(f"interrupted at t = {metrics['sim_time_s']:.2f} s of {scenario.duration_s:g} s; wrote what was "
              f"simulated: {output / 'metrics.json'}, {output / 'trajectory.npz'}, {output / 'recording.html'}")
        return 0
    if args.compare:
        _compare(scenario, metrics, output, progress=not args.quiet)
    print_summary(metrics)
    if args.profile:
        print_profile(metrics)
    print(f"wrote {output / 'metrics.json'}, {output / 'trajectory.npz'}, {output / 'recording.html'}")
    return 0


def _compare(scenario, metrics: dict, output: Path, progress: bool) -> None:
    """``simulate --compare``: the same episode (same seed, so the same scene and noise) again with the
    backbone alone -- the ``visual_only`` variant of ``vitadrake evaluate``, which never refines and so
    never reseeds the tracker -- and its figures added to ``metrics`` and metrics.json as ``visual_only``."""
    from vitadrake.eval.episode import run_episode
    from vitadrake.eval.evaluate import _write_atomic, visual_only_block, with_variant

    print("vitadrake simulate --compare: the same episode with the backbone alone (never refined, never "
          "reseeded)", file=sys.stderr)
    variant = with_variant(scenario, "visual_only")
    variant.meshcat = False   # one live Meshcat (the first episode's) is enough
    alone = run_episode(variant, None, progress=progress, record=False)
    metrics["visual_only"] = visual_only_block(alone)
    # Rewritten whole through a temporary name: metrics.json is never half written.
    _write_atomic(output / "metrics.json", (json.dumps(metrics, indent=2) + "\n").encode())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="vitadrake", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    bench = sub.add_parser("bench", help="time the feasibility check and the refinement on seeded cases")
    bench.add_argument("--output", help="write the figures as JSON to this file")
    bench.add_argument("--cases", type=int, default=60, help="number of seeded cases (default 60)")
    bench.add_argument("--seed", type=int, default=0)
    bench.add_argument("--starts", type=int, default=200, help="robustness starts (default 200)")
    bench.add_argument("--json", action="store_true",
                       help="print the figures as JSON on stdout (each estimator stage's share in "
                            "estimator_frame.share) instead of the table")
    simulate = sub.add_parser("simulate", help="run a simulated scenario end to end (default: diagrams/sim_pick.yaml) "
                                               "and write metrics.json, trajectory.npz and recording.html")
    simulate.add_argument("--scenario", help="scenario YAML file (default: the shipped diagrams/sim_pick.yaml)")
    simulate.add_argument("--scenario-name", help="which scenario of a file that holds several")
    simulate.add_argument("--scenario-text", default="{}", help="YAML overrides applied on top, e.g. '{random_seed: 3}'")
    simulate.add_argument("--object", help="track this OBJ or STL mesh instead of the scenario's first object")
    simulate.add_argument("--object-scale", type=float, default=1.0,
                          help="scale of --object to metres (e.g. 0.001 for millimetres; default 1)")
    simulate.add_argument("--output", default="vitadrake_output", help="output folder (default ./vitadrake_output)")
    simulate.add_argument("--meshcat", action="store_true", help="print the live Meshcat URL")
    simulate.add_argument("--quiet", action="store_true", help="no progress bar")
    simulate.add_argument("--compare", action="store_true",
                          help="run the same episode again with the backbone alone (never refined, never reseeded) "
                               "and add it to the table and to metrics.json as 'visual_only'")
    simulate.add_argument("--profile", action="store_true",
                          help="print where the wall time went (plant step, render, depth noise, backbone, estimator, "
                               "...; always in metrics.json's 'profile')")
    for name, text in (("virtual-hand", "serve a virtual PSYONIC Ability Hand on a new pseudo-terminal (prints its path first)"),
                       ("virtual-ur", "serve a virtual UR5e controller (RTDE, dashboard, script ports) on a loopback "
                                      "address (prints it first)"),
                       ("run", "run the hardware station of a scenario in real time (--scenario FILE [--duration S] "
                               "[--output DIR]), recording session.mcap"),
                       ("replay", "run the estimator on a recorded session (LOG [--output DIR]), as fast as possible"),
                       ("evaluate", "run an evaluation suite (--suite quick|paper) and write the paper's tables, plots "
                                    "and report.md")):
        sub.add_parser(name, add_help=False, help=text)
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["virtual-hand"]:
        from vitadrake.hardware.virtual.ability_hand import main as virtual_hand_main

        return virtual_hand_main(argv[1:])
    if argv[:1] == ["evaluate"]:
        from vitadrake.eval.evaluate import main as evaluate_main

        return evaluate_main(argv[1:])
    if argv[:1] == ["run"]:
        from vitadrake.hardware.run import main as run_main

        return run_main(argv[1:])
    if argv[:1] == ["replay"]:
        from vitadrake.replay.run import main as replay_main

        return replay_main(argv[1:])
    if argv[:1] == ["virtual-ur"]:
        from vitadrake.hardware.virtual.ur import main as virtual_ur_main

        return virtual_ur_main(argv[1:])
    args = parser.parse_args(argv)
    if args.command == "bench":
        from vitadrake.eval.bench import run_bench

        return run_bench(output=args.output, n_cases=args.cases, seed=args.seed, starts=args.starts,
                         as_json=args.json)
    if args.command == "simulate":
        from vitadrake.user_errors import run_reporting_errors, terminating_as_interrupt

        # A termination request (a scheduler's or `timeout`'s SIGTERM) ends the simulation as Ctrl-C does:
        # what was simulated is kept and written, and the reason names the signal.
        with terminating_as_interrupt():
            return run_reporting_errors("vitadrake simulate", lambda: _simulate(args))
    return 2


if __name__ == "__main__":
    sys.exit(main())

"""``vitadrake replay`` on a session recorded by the hardware station against the virtual devices (arms on
127.0.0.31-.32): deterministic (two replays, identical outputs), the outputs ``vitadrake simulate`` writes
(metrics.json without accuracy -- no ground truth --, trajectory.npz, recording.html), the command line,
a log cut short (its complete frames replay to the same poses as the whole log's), and clear errors.
The replay speed is printed by the command, not asserted."""

import io
import json
import shutil
import warnings

import numpy as np
import pytest

from vitadrake.cli import main as cli_main
from vitadrake.hardware.run import run_session
from vitadrake.hardware.virtual.devices import VirtualDevices
from vitadrake.paths import diagrams_dir
from vitadrake.replay.run import replay_session
from vitadrake.scenario import load_scenario

NPZ_KEYS = ("time", "X_true", "X_visual", "X_refined", "feasible", "contact_ok", "penetration_ok", "kinematic_ok",
            "refined", "pose_valid", "active_taxels", "backbone_state", "pose_source", "constrained_directions",
            "touch_sigma_min", "visual_carried")


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    scenario = load_scenario(diagrams_dir() / "hardware_virtual.yaml", None,
                             "{hardware: {arms: [{robot: right, host: 127.0.0.31}, {robot: left, host: 127.0.0.32}]}}")
    out = tmp_path_factory.mktemp("session")
    with VirtualDevices(scenario) as devices:
        run_session(scenario, out, duration_s=2.0, devices=devices, stream=io.StringIO(), html=False)
    return out / "session.mcap"


def load_npz(path):
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def test_two_replays_give_identical_outputs(session, tmp_path):
    a = replay_session(session, tmp_path / "a")
    b = replay_session(session, tmp_path / "b", html=False)
    ta, tb = load_npz(tmp_path / "a" / "trajectory.npz"), load_npz(tmp_path / "b" / "trajectory.npz")
    assert set(ta) == set(NPZ_KEYS) | {"pose_source_names"}
    assert list(ta["pose_source_names"]) == list(tb["pose_source_names"])
    for key in NPZ_KEYS:
        assert np.array_equal(ta[key], tb[key], equal_nan=True), key
    assert len(ta["time"]) >= 50 and np.isfinite(ta["X_refined"][:, 0, 0]).any()
    assert np.all(np.isnan(ta["X_true"][:, :3, :]))              # no ground truth on hardware
    varying = ("wall_time_s", "real_time_factor", "timing_ms")
    assert {k: v for k, v in a.items() if k not in varying} == {k: v for k, v in b.items() if k not in varying}
    written = json.loads((tmp_path / "a" / "metrics.json").read_text())
    assert written["visual"] is None and written["refined"] is None and written["frames"] == len(ta["time"])
    assert written["real_time_factor"] > 0 and written["front_end"] == "replay"
    assert (tmp_path / "a" / "recording.html").stat().st_size > 1000


def test_command_line(session, tmp_path, capsys):
    assert cli_main(["replay", str(session), "--output", str(tmp_path)]) == 0
    printed = capsys.readouterr().out
    assert "real time)" in printed and "no ground truth" in printed
    for name in ("metrics.json", "trajectory.npz", "recording.html"):
        assert (tmp_path / name).is_file(), name


def test_a_log_cut_short_replays_its_complete_frames(session, tmp_path):
    full = replay_session(session, tmp_path / "full", html=False)
    cut = tmp_path / "cut.mcap"
    data = session.read_bytes()
    cut.write_bytes(data[: int(0.6 * len(data))])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        part = replay_session(cut, tmp_path / "part", html=False)
    assert part["log_truncated"] and 0 < part["frames"] < full["frames"]
    a, b = load_npz(tmp_path / "full" / "trajectory.npz"), load_npz(tmp_path / "part" / "trajectory.npz")
    n = len(b["time"])
    assert np.array_equal(a["time"][:n], b["time"])
    assert np.array_equal(a["X_refined"][:n], b["X_refined"], equal_nan=True)


def test_errors_name_the_file(tmp_path, capsys):
    not_a_log = tmp_path / "notes.mcap"
    not_a_log.write_text("hello")
    assert cli_main(["replay", str(not_a_log)]) == 2
    assert str(not_a_log) in capsys.readouterr().err
    assert cli_main(["replay", str(tmp_path / "missing.mcap")]) == 2
    assert "missing.mcap" in capsys.readouterr().err
    shutil.rmtree(tmp_path)


def test_a_bad_output_is_refused_before_the_replay(session, tmp_path, capsys, monkeypatch):
    """A file, a folder that cannot be made, and the live run's own folder (its metrics.json holds the
    devices' status, which no replay gives back) are one line, exit code 2, before anything is replayed."""
    import vitadrake.replay.run as replay_run

    monkeypatch.setattr(replay_run, "replay_session", lambda *a, **k: pytest.fail("replayed before checking --output"))
    a_file = tmp_path / "afile"
    a_file.write_text("kept")
    assert cli_main(["replay", str(session), "--output", str(a_file)]) == 2
    assert f"--output: {a_file} is a file" in capsys.readouterr().err and a_file.read_text() == "kept"
    assert cli_main(["replay", str(session), "--output", "/sys/vitadrake-replay"]) == 2
    err = capsys.readouterr().err
    assert "--output: cannot make the folder /sys/vitadrake-replay" in err and "Traceback" not in err
    live = session.parent
    before = (live / "metrics.json").read_bytes()
    assert cli_main(["replay", str(session), "--output", str(live)]) == 2
    assert "holds a recorded session" in capsys.readouterr().err
    assert (live / "metrics.json").read_bytes() == before
    other = tmp_path / "other"
    other.mkdir()
    (other / "metrics.json").write_text('{"front_end": "hardware"}')
    assert cli_main(["replay", str(session), "--output", str(other)]) == 2
    assert "another run's outputs" in capsys.readouterr().err


@pytest.mark.parametrize("how, code, said", [("SIGINT", 130, "interrupted"), ("SIGTERM", 143, "terminated (SIGTERM)")])
def test_an_interrupted_replay_is_one_line(session, tmp_path, capsys, monkeypatch, how, code, said):
    import os
    import signal

    import vitadrake.replay.run as replay_run

    def interrupted(*args, **kwargs):
        if how == "SIGINT":
            raise KeyboardInterrupt
        os.kill(os.getpid(), signal.SIGTERM)
        pytest.fail("SIGTERM did not interrupt")

    monkeypatch.setattr(replay_run, "replay_session", interrupted)
    out = tmp_path / "out"
    assert cli_main(["replay", str(session), "--output", str(out)]) == code
    err = capsys.readouterr().err
    assert f"vitadrake replay: {said}; nothing written to {out}/" in err and "Traceback" not in err
    assert not out.exists()   # the folder made for it is removed again


def test_the_replay_shows_its_progress_unless_quiet(session, tmp_path, capsys):
    assert cli_main(["replay", str(session), "--output", str(tmp_path / "a")]) == 0
    err = capsys.readouterr().err
    assert "replaying [" in err and "s of session" in err
    assert cli_main(["replay", str(session), "--output", str(tmp_path / "b"), "--quiet"]) == 0
    assert "replaying [" not in capsys.readouterr().err


def test_a_replay_warns_when_the_object_model_changed_since_the_recording(session, tmp_path, capsys, monkeypatch):
    import types

    from vitadrake.replay import SessionLog
    from vitadrake.replay import front_end
    from vitadrake.scenario import Scenario

    recorded = SessionLog(session).metadata["object_model"]
    assert recorded["mesh"].endswith(".obj") and len(recorded["sha256"]) == 64 and recorded["scale"] == 1.0
    replay_session(session, tmp_path / "same", html=False)
    assert "model changed" not in capsys.readouterr().err
    # A bare mesh of a scenario, changed after the recording: named, with the hashes.
    mesh = tmp_path / "thing.obj"
    mesh.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    scenario = Scenario()
    scenario.objects[0].description, scenario.objects[0].mesh = "", str(mesh)
    log = types.SimpleNamespace(metadata={"object_model": front_end.object_model_fingerprint(scenario)})
    assert front_end.object_model_change(log, scenario) == ""
    mesh.write_text("v 0 0 0\nv 2 0 0\nv 0 1 0\nf 1 2 3\n")
    assert f"the mesh {mesh} is not the one recorded" in front_end.object_model_change(log, scenario)
    monkeypatch.setattr(front_end, "object_model_fingerprint", lambda s: dict(recorded, sha256="0" * 64))
    metrics = replay_session(session, tmp_path / "changed", html=False)
    err = capsys.readouterr().err
    assert "vitadrake replay: the tracked object's model changed since the recording" in err
    assert metrics["object_model_changed"] is True

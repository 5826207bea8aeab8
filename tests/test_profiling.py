"""vitadrake.profiling: exclusive wall time per section, and nothing recorded without an active profile."""

import time

from vitadrake.profiling import Profile, section


def _busy(seconds):
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        pass


def test_sections_are_exclusive_and_add_up_to_no_more_than_the_wall_time():
    profile = Profile()
    start = time.perf_counter()
    with profile.active():
        with section("outer"):
            _busy(0.01)
            with section("inner"):
                _busy(0.02)
            with section("inner"):
                _busy(0.01)
    wall = time.perf_counter() - start
    report = profile.report(wall, remainder_name="rest")
    assert set(report) == {"outer", "inner", "rest"}
    assert report["inner"]["calls"] == 2 and report["outer"]["calls"] == 1 and report["rest"]["calls"] is None
    assert report["inner"]["s"] >= 0.03 and 0.01 <= report["outer"]["s"] < 0.03   # outer without inner
    assert all(b["s"] >= 0 for b in report.values())
    assert abs(sum(b["s"] for b in report.values()) - wall) < 1e-6
    assert abs(sum(b["share"] for b in report.values()) - 1.0) < 1e-6


def test_nothing_is_recorded_without_an_active_profile():
    profile = Profile()
    with section("anything"):
        pass
    with profile.active():
        pass
    with section("after"):
        pass
    assert dict(profile.totals) == {}

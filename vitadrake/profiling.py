"""Wall-time accumulators for a simulated run, cheap enough to collect on every run.

Systems mark their work with ``with section("name"):``. While a :class:`Profile` is active
(``with profile.active():``, as ``run_episode`` does around the simulation loop) each section's
*exclusive* wall time (its own time minus that of the sections it encloses, e.g. the render a
DepthNoise triggers by evaluating its input) is added to ``profile.totals[name]``; with no active
profile ``section`` costs one function call and a global read.

These are Python-level timers (``time.perf_counter``) around Python calls: a bucket holds the
Python code of a System plus whatever Drake computes on its behalf inside it (e.g. ``render`` is the
evaluation of the RgbdSensor's image port, which renders). What no section encloses -- the
MultibodyPlant's discrete step (SAP, contact geometry, contact results), the C++ systems
(trajectory sources, gains, VectorLogSink, MeshcatVisualizer) and the Simulator's own event
handling -- is the remainder, reported by difference.

The accumulators are the one piece of Python state that changes during a run outside the Context.
They only ever record times and are never read by any System, so they cannot affect results.
"""

from __future__ import annotations

import contextlib
import time
from collections import defaultdict

_ACTIVE = None
_perf = time.perf_counter


class _Section:
    __slots__ = ("_profile", "_name", "_start", "_children")

    def __init__(self, profile: "Profile", name: str):
        self._profile, self._name = profile, name

    def __enter__(self):
        self._children = 0.0
        self._profile._stack.append(self)
        self._start = _perf()
        return self

    def __exit__(self, *exc):
        elapsed = _perf() - self._start
        profile = self._profile
        profile._stack.pop()
        profile.totals[self._name] += elapsed - self._children
        profile.counts[self._name] += 1
        if profile._stack:
            profile._stack[-1]._children += elapsed
        return False


_NULL = contextlib.nullcontext()


def section(name: str):
    """A context manager timing ``name`` in the active profile (a no-op without one).

    A section opened directly inside one of the same name is part of it, not another call: the
    depth tracker's "render" (evaluating its depth input) encloses DepthNoise's "render" (evaluating
    the camera), and the frame renders once, so ``counts["render"]`` is one per rendered image."""
    profile = _ACTIVE
    if profile is None or (profile._stack and profile._stack[-1]._name == name):
        return _NULL
    return _Section(profile, name)


class Profile:
    """Exclusive wall time (s) and call count per section name, over the time it was active."""

    def __init__(self):
        self.totals = defaultdict(float)
        self.counts = defaultdict(int)
        self._stack = []

    def start(self) -> None:
        """Makes this the active profile (until :meth:`stop`)."""
        global _ACTIVE
        self._previous, _ACTIVE = _ACTIVE, self

    def stop(self) -> None:
        global _ACTIVE
        if _ACTIVE is self:
            _ACTIVE = getattr(self, "_previous", None)

    @contextlib.contextmanager
    def active(self):
        self.start()
        try:
            yield self
        finally:
            self.stop()

    def report(self, wall_s: float, remainder_name: str = "remainder") -> dict:
        """``{name: {"s", "share", "calls"}}`` with ``remainder_name`` = ``wall_s`` minus every section
        (never negative), shares of ``wall_s``, largest first."""
        rows = {name: (float(s), self.counts[name]) for name, s in self.totals.items()}
        rows[remainder_name] = (max(0.0, float(wall_s) - sum(s for s, _ in rows.values())), None)
        order = sorted(rows, key=lambda n: -rows[n][0])
        return {n: {"s": rows[n][0], "share": rows[n][0] / wall_s if wall_s > 0 else 0.0, "calls": rows[n][1]}
                for n in order}

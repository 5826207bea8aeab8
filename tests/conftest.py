"""Shared fixtures: a cache folder for the session and two object models (a box and a mug).

Baking an object's signed-distance grid costs seconds per mesh (Drake's exact point query in a Python
loop), so the object models are session-scoped and every test reuses them. The meshes are made here
with trimesh, written as OBJ with normals (what Drake loads), and built with ``progress=False``.

``VITADRAKE_CACHE`` points at a temporary folder for the session unless it is already set: CI sets it
to a persistent folder so that baked grids are kept between runs (the cache is keyed by the mesh
bytes, and these generators are deterministic).
"""

import os

import numpy as np
import pytest
import trimesh

from vitadrake.geometry.mesh_io import write_obj_with_normals
from vitadrake.geometry.object_model import ObjectModel

# The box: 6 x 4 x 10 cm, centred on its frame's origin, long axis z.
BOX_EXTENTS = (0.06, 0.04, 0.10)
BOX_VOXEL_SIZE = 0.005
BOX_SDF_SPACING = 0.002

# The mug: an open cup of revolution about z, bottom at z = 0, plus a ring handle on +x.
MUG_OUTER_RADIUS = 0.04
MUG_WALL = 0.004           # side wall and bottom thickness
MUG_HEIGHT = 0.09
MUG_HANDLE_MAJOR = 0.025   # the handle is a torus in the xz-plane ...
MUG_HANDLE_MINOR = 0.005
MUG_HANDLE_CENTER = (MUG_OUTER_RADIUS + 0.005, 0.0, MUG_HEIGHT / 2)  # ... crossing the wall twice


@pytest.fixture(scope="session", autouse=True)
def vitadrake_cache(tmp_path_factory):
    """The cache folder of the session: $VITADRAKE_CACHE if set, else a fresh temporary folder."""
    if os.environ.get("VITADRAKE_CACHE"):
        yield os.environ["VITADRAKE_CACHE"]
        return
    mp = pytest.MonkeyPatch()
    path = tmp_path_factory.mktemp("vitadrake_cache")
    mp.setenv("VITADRAKE_CACHE", str(path))
    yield str(path)
    mp.undo()


def make_box_mesh(extents=BOX_EXTENTS) -> trimesh.Trimesh:
    return trimesh.creation.box(extents=extents)


def make_l_bracket_mesh() -> trimesh.Trimesh:
    """An L-shaped bracket, 8 x 4 x 6 cm (a base 1 cm thick, an upright at one end), its foot at z = 0: a
    shape a new user brought, whose bounding box's centre, where the pinches aim, is in the L's empty
    corner."""
    base = trimesh.creation.box([0.08, 0.04, 0.01])
    base.apply_translation([0, 0, 0.005])
    upright = trimesh.creation.box([0.01, 0.04, 0.06])
    upright.apply_translation([-0.035, 0, 0.03])
    bracket = trimesh.boolean.union([base, upright], engine="manifold")
    bracket.merge_vertices()
    return bracket


def make_mug_mesh() -> trimesh.Trimesh:
    """A watertight mug (frame: cup axis z, bottom centre at the origin), checked by ``check_mug_shape``.

    1. The cup: a closed profile (outer wall, rim, inner wall, 4 mm bottom) revolved about z in 64
       sections; the walls are split into 15 mm rings so the boolean cuts below stay local.
    2. The handle: a torus (major radius 25 mm, tube radius 5 mm) in the xz-plane, centred 5 mm outside
       the wall at mid-height, unioned with the cup (manifold3d through trimesh).
    3. The part of the torus that went through the wall into the cavity is removed by subtracting the
       cavity cylinder (radius 36 mm, from the bottom's top face up past the rim).
    4. Clean-up: trimesh hands manifold3d float32 vertices, and its output has a few near-coincident
       vertices whose triangles have zero area; Drake's exact point query rejects those ("FeatureNormalSet:
       ... very sharp edge"). Vertices closer than 0.1 um are welded and collapsed triangles dropped.
    """
    r, w, h = MUG_OUTER_RADIUS, MUG_WALL, MUG_HEIGHT
    rings = 7
    profile = ([[0.0, 0.0]] + [[r, z] for z in np.linspace(0.0, h, rings)]
               + [[r - w, z] for z in np.linspace(h, w, rings)] + [[0.0, w]])
    cup = trimesh.creation.revolve(np.array(profile), sections=64)
    handle = trimesh.creation.torus(major_radius=MUG_HANDLE_MAJOR, minor_radius=MUG_HANDLE_MINOR,
                                    major_sections=48, minor_sections=16)
    handle.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))  # axis z -> y
    handle.apply_translation(MUG_HANDLE_CENTER)
    mug = trimesh.boolean.union([cup, handle], engine="manifold")
    cavity = trimesh.creation.cylinder(radius=r - w, height=h, sections=64)
    cavity.apply_translation([0.0, 0.0, w + h / 2])  # z from w to h + w: open top, bottom kept
    mug = trimesh.boolean.difference([mug, cavity], engine="manifold")
    mug.merge_vertices(digits_vertex=7)
    mug.update_faces(mug.nondegenerate_faces(height=1e-9))
    mug.remove_unreferenced_vertices()
    check_mug_shape(mug)
    return mug


def mug_cup_volume() -> float:
    """The volume of the mug's cup alone (walls and bottom, no handle), from its 64-gon profile."""
    r, w, h = MUG_OUTER_RADIUS, MUG_WALL, MUG_HEIGHT
    polygon = 32 / np.pi * np.sin(2 * np.pi / 64)  # area of a unit-circumradius 64-gon / pi
    return np.pi * polygon * (r ** 2 * h - (r - w) ** 2 * (h - w))


def check_mug_shape(mug: trimesh.Trimesh) -> None:
    """What the tests rely on in the mug, whatever the boolean engine's version makes of it (its triangle
    count is that engine's choice: manifold3d 4 merges the coplanar rings that 3.x kept): one closed,
    outward-wound solid; the documented bounds; a volume between the cup's and the cup plus a whole torus;
    a 4 mm wall on the side away from the handle; an open top over a 4 mm bottom."""
    assert mug.is_watertight and mug.is_winding_consistent, "mug generator broke: not a closed, consistent surface"
    assert len(mug.split(only_watertight=False)) == 1, "mug generator broke: more than one piece"
    np.testing.assert_allclose(mug.bounds, [[-0.04, -0.04, 0.0], [0.075, 0.04, 0.09]], atol=1e-4)
    torus = 2 * np.pi ** 2 * MUG_HANDLE_MAJOR * MUG_HANDLE_MINOR ** 2
    assert mug_cup_volume() < mug.volume < mug_cup_volume() + torus, mug.volume
    origins = np.array([[0.0, 0.0, h] for h in (0.02, 0.045, 0.07)])
    for direction in ([-1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0]):
        locs, idx, _ = mug.ray.intersects_location(origins, np.tile(direction, (len(origins), 1)),
                                                   multiple_hits=True)
        for k in range(len(origins)):
            radii = np.sort(np.linalg.norm(locs[idx == k][:, :2], axis=1))
            assert len(radii) == 2 and abs(radii[1] - radii[0] - MUG_WALL) < 2e-4, radii
    locs, _, _ = mug.ray.intersects_location([[0, 0, 0.2]], [[0, 0, -1.0]], multiple_hits=True)
    assert abs(locs[:, 2].max() - MUG_WALL) < 1e-4, locs


@pytest.fixture(scope="session")
def box_obj(vitadrake_cache, tmp_path_factory):
    return write_obj_with_normals(make_box_mesh(), tmp_path_factory.mktemp("objects") / "box.obj")


@pytest.fixture(scope="session")
def box_model(box_obj):
    """ObjectModel of the 6 x 4 x 10 cm box: 5 mm voxels (1920 of them), 2 mm signed-distance grid."""
    return ObjectModel.from_mesh(box_obj, voxel_size=BOX_VOXEL_SIZE, sdf_spacing=BOX_SDF_SPACING, progress=False)


@pytest.fixture(scope="session")
def mug_obj(vitadrake_cache, tmp_path_factory):
    return write_obj_with_normals(make_mug_mesh(), tmp_path_factory.mktemp("objects") / "mug.obj")


@pytest.fixture(scope="session")
def mug_model(mug_obj):
    """ObjectModel of the mug, default parameters (2 mm grid with a 3 cm margin)."""
    return ObjectModel.from_mesh(mug_obj, progress=False)


def screenshot_of(html_path, tmp_path, size=(640, 480)):
    """The picture headless Chromium (Debian's ``chromium``, flags from ../shared/DESIGN.md) renders of
    an HTML file, as an H x W x 3 float array; skips the test, saying why, where no browser can be had."""
    import shutil
    import subprocess

    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        pytest.skip("no chromium on this machine (Debian's chromium package; .ci/run installs it)")
    from PIL import Image

    png = tmp_path / "screenshot.png"
    command = [chromium, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
               "--disable-background-networking", "--disable-component-update", "--disable-sync",
               f"--user-data-dir={tmp_path / 'profile'}", f"--window-size={size[0]},{size[1]}",
               "--virtual-time-budget=8000", "--run-all-compositor-stages-before-draw",
               f"--screenshot={png}", f"file://{html_path}"]
    # Without --run-all-compositor-stages-before-draw the virtual-time budget of a Meshcat recording
    # sometimes never runs out (measured on a 3 MB recording: 3 of 7 runs hung past 40 s, with or
    # without a server on any port); with it, 12 of 12 finished in 6-31 s with identical pictures.
    subprocess.run(command, check=True, timeout=120, capture_output=True)
    return np.asarray(Image.open(png).convert("RGB"), dtype=float)


def assert_not_blank(pixels):
    """A blank page is one colour; a Meshcat scene has a background gradient, a grid and objects."""
    assert pixels.std() > 5.0
    assert len(np.unique(pixels.reshape(-1, 3), axis=0)) > 50


def coloured_share(pixels, min_saturation=0.55):
    """The share of an image's pixels that are strongly coloured: the object and the estimate's red and
    green copies of it, the pose-source marker and the arm's blue links, not the grey background, the
    grey robot or the light-brown table (saturation about 0.45)."""
    top = pixels.max(axis=2)
    saturation = (top - pixels.min(axis=2)) / np.maximum(top, 1.0)
    return float(np.mean((saturation > min_saturation) & (top > 25.0)))


def run_shipped_scenario(name, tmp_path_factory, text="{}", record=False):
    """Runs the shipped ``diagrams/sim_<name>.yaml`` (with ``text`` overrides) into a fresh folder:
    (metrics, trajectory.npz, folder)."""
    from vitadrake.eval.episode import run_episode
    from vitadrake.paths import diagrams_dir
    from vitadrake.scenario import load_scenario

    out = tmp_path_factory.mktemp(name)
    scenario = load_scenario(diagrams_dir() / f"sim_{name}.yaml", scenario_text=text)
    metrics = run_episode(scenario, str(out), progress=False, record=record)
    return metrics, np.load(out / "trajectory.npz"), out


def sigint_default():
    """``preexec_fn`` of a subprocess a test stops with Ctrl-C (SIGINT): the signal's default action in it,
    so Python raises KeyboardInterrupt there even when the suite itself runs with SIGINT ignored (started
    as a background job, as ``cmd &`` in a script does)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_DFL)


def stderr_until(proc, marker: bytes, timeout_s: float) -> bytes:
    """What the running subprocess ``proc`` (stderr a pipe) writes to stderr until ``marker`` shows, it
    exits, or ``timeout_s`` passes: the moment a test sends it a signal."""
    import os
    import select
    import time

    err = b""
    deadline = time.monotonic() + timeout_s
    while marker not in err and time.monotonic() < deadline and proc.poll() is None:
        ready, _, _ = select.select([proc.stderr], [], [], 1.0)
        if ready:
            err += os.read(proc.stderr.fileno(), 4096)
    return err

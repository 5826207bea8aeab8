"""Object model, signed distance (baked grid vs Drake's exact query) and pose maths.

The box and mug models come from conftest.py (session-scoped: each bake costs seconds).
"""


import numpy as np
import pytest
import trimesh
from pydrake.common.eigen_geometry import AngleAxis
from pydrake.geometry import CalcVolume, Mesh
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix

from conftest import BOX_EXTENTS, BOX_SDF_SPACING, BOX_VOXEL_SIZE, check_mug_shape
from vitadrake.geometry import pose
from vitadrake.geometry.mesh_io import write_obj_with_normals
from vitadrake.geometry.object_model import ObjectModel, load_object_model
from vitadrake.geometry.signed_distance import ExactSignedDistance, SignedDistanceGrid

HALF = np.asarray(BOX_EXTENTS) / 2
BOX_NUM_VOXELS = 1920  # 60 x 40 x 100 mm in 5 mm voxels: 12 x 8 x 20


def _near_surface_points(model, n, lo, hi, seed):
    """Surface samples of the model pushed along their outward normals by offsets in [lo, hi]."""
    rng = np.random.default_rng(seed)
    pick = rng.integers(len(model.points_O), size=n)
    offsets = rng.uniform(lo, hi, size=n)
    return model.points_O[pick] + offsets[:, None] * model.normals_O[pick]


# ------------------------------------------------------------------ signed distance: grid vs exact

def test_mug_fixture_is_the_documented_mug(mug_model):
    check_mug_shape(mug_model.mesh)  # as loaded back from the OBJ the model was built from
    # Drake's volume of the file agrees with trimesh's: both read one closed surface
    assert CalcVolume(Mesh(str(mug_model.obj_path))) == pytest.approx(mug_model.mesh.volume, rel=1e-6)
    # open top: the cup axis above the 4 mm bottom is outside the object (in the cavity), the bottom is solid
    phi, _ = mug_model.exact_signed_distance([[0, 0, 0.05], [0, 0, 0.002]])
    assert phi[0] > 0.03 and phi[1] < 0


def test_grid_matches_exact_query_within_3cm_of_the_mug(mug_model):
    # 3000 points within 3 cm, plus 1000 within 5 mm: inside the 4 mm wall and across the rim, where
    # the distance field has its ridges and trilinear interpolation is at its worst.
    p = np.vstack([_near_surface_points(mug_model, 3000, -0.03, 0.03, seed=1),
                   _near_surface_points(mug_model, 1000, -0.005, 0.005, seed=5)])
    exact, _ = ExactSignedDistance(mug_model.obj_path)(p)
    assert np.all(np.abs(exact) <= 0.03 + 1e-9)
    grid, _ = mug_model.signed_distance(p)
    error = np.abs(grid - exact)
    assert error.max() < 1e-3, f"max {error.max() * 1e3:.3f} mm"
    assert np.median(error) < 1e-4
    # Both signs are represented (inside, the 4 mm wall and 10 mm handle tube are at most 5 mm deep).
    assert (exact < 0).sum() > 500 and (exact > 0.001).sum() > 1000


def test_grid_gradient_points_like_the_exact_gradient_outside_the_mug(mug_model):
    p = _near_surface_points(mug_model, 3000, 0.002, 0.03, seed=2)
    exact, grad_exact = mug_model.exact_signed_distance(p)
    keep = (exact >= 0.002) & (exact <= 0.03)  # a push along a normal can end near another wall
    assert keep.sum() >= 2000
    _, grad = mug_model.signed_distance(p[keep])
    cos = np.einsum("ij,ij->i", grad, grad_exact[keep]) / np.linalg.norm(grad, axis=1)
    assert np.mean(cos > 0.95) >= 0.95, np.percentile(cos, [1, 5, 50])


def test_grid_extension_outside_the_baked_box_grows_with_distance(mug_model):
    grid = mug_model.sdf
    centre = grid.bounds.mean(axis=0)
    edge = np.array([grid.upper[0], centre[1], centre[2]])
    d = np.array([0.0, 0.001, 0.01, 0.05, 0.2])
    phi, grad = grid(edge + d[:, None] * [1.0, 0.0, 0.0])
    assert np.all(np.diff(phi) > 0)
    np.testing.assert_allclose(phi - phi[0], d, atol=1e-12)
    np.testing.assert_allclose(grad[1:], np.tile([1.0, 0.0, 0.0], (4, 1)), atol=1e-12)
    # Off a corner of the box the way out is diagonal.
    phi_c, grad_c = grid(grid.origin - [[0.0, 0.0, 0.0], [0.03, 0.03, 0.03]])
    np.testing.assert_allclose(phi_c[1] - phi_c[0], 0.03 * np.sqrt(3), atol=1e-12)
    np.testing.assert_allclose(grad_c[1], -np.ones(3) / np.sqrt(3), atol=1e-12)
    # The extension never claims a point is nearer than it is (triangle inequality), within grid error.
    far = np.array([[0.3, 0.0, 0.05], [0.0, -0.25, 0.0], [-0.1, 0.1, 0.4], [0.0, 0.0, -0.2]])
    exact, _ = mug_model.exact_signed_distance(far)
    assert np.all(grid(far)[0] >= exact - 1e-3)


def test_bake_cache_is_reused(box_model, monkeypatch):
    def no_bake(*args, **kwargs):
        raise AssertionError("cache miss: the grid was baked again")

    monkeypatch.setattr(SignedDistanceGrid, "bake", no_bake)
    grid = SignedDistanceGrid.cached(box_model.obj_path, box_model.mesh.bounds, spacing=BOX_SDF_SPACING,
                                     margin=0.03, progress=False)
    np.testing.assert_array_equal(grid.values, box_model.sdf.values)
    np.testing.assert_array_equal(grid.origin, box_model.sdf.origin)
    assert grid.spacing == box_model.sdf.spacing
    # Other parameters are another cache entry (it would be baked, which is refused here).
    with pytest.raises(AssertionError, match="cache miss"):
        SignedDistanceGrid.cached(box_model.obj_path, box_model.mesh.bounds, spacing=0.004, margin=0.03,
                                  progress=False)


def _damage_garbage(path):
    path.write_bytes(b"this is not an npz file")


def _damage_truncated(path):
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _damage_missing_key(path):
    np.savez_compressed(path.with_name("x.npz"), origin=np.zeros(3), spacing=0.005)
    path.with_name("x.npz").replace(path)


@pytest.mark.parametrize("damage", [_damage_garbage, _damage_truncated, _damage_missing_key])
def test_damaged_cache_file_is_rebuilt(tmp_path, monkeypatch, damage):
    monkeypatch.setenv("VITADRAKE_CACHE", str(tmp_path / "cache"))
    obj = write_obj_with_normals(trimesh.creation.box(extents=[0.02, 0.02, 0.02]), tmp_path / "cube.obj")
    bounds = np.array([[-0.01] * 3, [0.01] * 3])
    bakes = []
    original = SignedDistanceGrid.bake.__func__

    def counting_bake(cls, *args, **kwargs):
        bakes.append(1)
        return original(cls, *args, **kwargs)

    monkeypatch.setattr(SignedDistanceGrid, "bake", classmethod(counting_bake))
    first = SignedDistanceGrid.cached(obj, bounds, spacing=0.005, margin=0.01, progress=False)
    files = list((tmp_path / "cache" / "sdf").iterdir())
    assert len(bakes) == 1 and len(files) == 1 and files[0].suffix == ".npz"
    damage(files[0])
    again = SignedDistanceGrid.cached(obj, bounds, spacing=0.005, margin=0.01, progress=False)
    assert len(bakes) == 2
    np.testing.assert_array_equal(again.values, first.values)
    with np.load(files[0]) as data:  # the entry was rewritten and is whole again
        np.testing.assert_array_equal(data["values"], first.values)
    SignedDistanceGrid.cached(obj, bounds, spacing=0.005, margin=0.01, progress=False)
    assert len(bakes) == 2
    assert sorted(p.name for p in (tmp_path / "cache" / "sdf").iterdir()) == [files[0].name]  # no temp files left


# ------------------------------------------------------------------ object model construction

def test_non_watertight_mesh_is_refused_naming_the_file(tmp_path):
    box = trimesh.creation.box(extents=BOX_EXTENTS)
    box.update_faces(np.arange(1, len(box.faces)))  # drop one triangle: a hole
    path = write_obj_with_normals(box, tmp_path / "holey_box.obj")
    with pytest.raises(ValueError, match="watertight") as info:
        ObjectModel.from_mesh(path, progress=False)
    assert str(path) in str(info.value)


@pytest.mark.parametrize("flaw,match", [
    ("one face turned", r"mesh '.*one_face_turned\.obj' has inconsistent face winding"),
    # Every face turned is a consistent winding round a negative volume: said so, with the remedy.
    ("every face turned", r"mesh '.*every_face_turned\.obj' has its triangles facing inwards \(signed volume "
                          r"-0\.00024 m\^3\); expected outward-facing triangles: flip them"),
])
def test_a_mesh_wound_the_wrong_way_is_refused_saying_how(tmp_path, flaw, match):
    box = trimesh.creation.box(extents=BOX_EXTENTS)
    faces = box.faces[:, ::-1] if flaw == "every face turned" else np.vstack([box.faces[:1, ::-1], box.faces[1:]])
    path = tmp_path / f"{flaw.replace(' ', '_')}.obj"
    trimesh.Trimesh(box.vertices, faces, process=False).export(path)
    with pytest.raises(ValueError, match=match):
        ObjectModel.from_mesh(path, progress=False)


def test_missing_mesh_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="no_such_mesh.obj"):
        ObjectModel.from_mesh(tmp_path / "no_such_mesh.obj", progress=False)
    with pytest.raises(FileNotFoundError, match="no_such_mesh.obj"):
        load_object_model(tmp_path / "no_such_mesh.obj", progress=False)


def test_load_object_model_from_a_descriptor(box_model, box_obj, tmp_path, monkeypatch):
    (tmp_path / "crate.yaml").write_text(f"name: crate\nmesh: {box_obj}\nmass: 0.3\n")
    monkeypatch.setattr(SignedDistanceGrid, "bake", None)  # must come from the cache
    model = load_object_model(tmp_path / "crate.yaml", voxel_size=BOX_VOXEL_SIZE, sdf_spacing=BOX_SDF_SPACING,
                              progress=False)
    assert model.name == "crate" and box_model.name == "box"
    assert model.num_voxels == box_model.num_voxels
    np.testing.assert_array_equal(model.sdf.values, box_model.sdf.values)


def test_box_model_surface_and_voxels(box_model):
    np.testing.assert_allclose(box_model.mesh.bounds, [-HALF, HALF], atol=1e-12)
    assert len(box_model.points_O) >= 1024
    # Surface samples lie on the box, with unit normals along the face axes.
    on_face = np.isclose(np.abs(box_model.points_O), HALF, atol=1e-9)
    assert np.all(on_face.sum(axis=1) >= 1)
    np.testing.assert_allclose(np.linalg.norm(box_model.normals_O, axis=1), 1.0)
    assert box_model.num_voxels == BOX_NUM_VOXELS
    centers = box_model.voxel_centers_O()
    assert np.all(np.abs(centers) < HALF)
    np.testing.assert_allclose(centers.min(axis=0), -HALF + BOX_VOXEL_SIZE / 2, atol=1e-12)
    np.testing.assert_allclose(centers.max(axis=0), HALF - BOX_VOXEL_SIZE / 2, atol=1e-12)


# ------------------------------------------------------------------ penetration ratio by hand

@pytest.mark.parametrize("k", [1, 7, 15, 16, 480])
def test_penetration_ratio_counts_voxels_filled(box_model, k):
    centers = box_model.voxel_centers_O()
    chosen = centers[np.random.default_rng(k).choice(len(centers), size=k, replace=False)]
    assert box_model.penetration_ratio(chosen) == k / BOX_NUM_VOXELS


def test_penetration_ratio_outside_points_and_repeats(box_model):
    rng = np.random.default_rng(3)
    # Outside the box, including just outside a face (inside the voxel grid's index range) and far away.
    outside = np.concatenate([
        np.column_stack([HALF[0] + rng.uniform(1e-4, 0.005, 200), rng.uniform(-1, 1, (200, 2)) * HALF[1:]]),
        rng.uniform(-1, 1, (200, 3)) + [2.0, 0, 0],
        [[0, 0, -HALF[2] - 0.001]],
    ])
    assert box_model.penetration_ratio(outside) == 0.0
    assert box_model.penetration_ratio(np.zeros((0, 3))) == 0.0
    # Many points in one voxel count once.
    centre = box_model.voxel_centers_O()[100]
    crowd = centre + rng.uniform(-0.45, 0.45, (500, 3)) * BOX_VOXEL_SIZE
    assert box_model.penetration_ratio(crowd) == 1 / BOX_NUM_VOXELS
    assert box_model.penetration_ratio(np.concatenate([crowd, outside])) == 1 / BOX_NUM_VOXELS
    # A whole slab one voxel thick under the +z face: 12 x 8 voxels.
    xs = np.arange(-HALF[0] + 0.001, HALF[0], 0.001)
    ys = np.arange(-HALF[1] + 0.001, HALF[1], 0.001)
    slab = np.stack(np.meshgrid(xs, ys, [HALF[2] - 0.002], indexing="ij"), axis=-1).reshape(-1, 3)
    assert box_model.penetration_ratio(slab) == 96 / BOX_NUM_VOXELS


# ------------------------------------------------------------------ closest surface points

@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("side", [1.0, -1.0])
def test_closest_surface_points_on_box_faces(box_model, axis, side):
    rng = np.random.default_rng(10 * axis + int(side > 0))
    n = 200
    tangential = rng.uniform(-0.6, 0.6, (n, 3)) * HALF  # away from the edges
    offset = rng.uniform(-0.005, 0.02, n)                  # 5 mm inside to 2 cm outside
    expected = tangential.copy()
    expected[:, axis] = side * HALF[axis]
    p = expected.copy()
    p[:, axis] += side * offset
    closest = box_model.closest_surface_points(p)
    error = np.linalg.norm(closest - expected, axis=1)
    assert error.max() < 5e-4, error.max()


# ------------------------------------------------------------------ pose maths

def _random_poses(n, seed):
    rng = np.random.default_rng(seed)
    return [RigidTransform(RotationMatrix(RollPitchYaw(*rng.uniform(-np.pi, np.pi, 3))), rng.uniform(-1, 1, 3))
            for _ in range(n)]


def _random_deltas(n, seed, max_angle=3.0):
    rng = np.random.default_rng(seed)
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = rng.uniform(0, max_angle, n)
    return np.hstack([axes * angles[:, None], rng.uniform(-0.1, 0.1, (n, 3))])


def test_apply_delta_and_delta_between_round_trip():
    for X_WO, x in zip(_random_poses(20, 0), _random_deltas(20, 1)):
        X_new = pose.apply_delta(X_WO, x)
        assert pose.is_valid_pose(X_new)
        np.testing.assert_allclose(pose.delta_between(X_WO, X_new), x, atol=1e-9)
        # The parametrization: rotation about the object origin, then a shift by t.
        np.testing.assert_allclose(X_new.translation(), X_WO.translation() + x[3:], atol=1e-12)
        np.testing.assert_allclose(X_new.rotation().matrix(),
                                   pose.rotation_exp(x[:3]) @ X_WO.rotation().matrix(), atol=1e-12)
        np.testing.assert_allclose((pose.delta_transform(X_WO, x) @ X_WO).GetAsMatrix4(), X_new.GetAsMatrix4(),
                                   atol=1e-12)
    for X_a, X_b in zip(_random_poses(20, 2), _random_poses(20, 3)):
        x = pose.delta_between(X_a, X_b)
        np.testing.assert_allclose(pose.apply_delta(X_a, x).GetAsMatrix4(), X_b.GetAsMatrix4(), atol=1e-9)
        assert pose.pose_error(pose.apply_delta(X_a, x), X_b)[0] < 1e-9


def test_rotation_exp_matches_drake_angle_axis():
    x = _random_deltas(50, 4, max_angle=np.pi)
    w = np.vstack([x[:, :3], [[1e-10, 0, 0], [0, 0, 0], [0, np.pi, 0]]])
    R = pose.rotation_exp(w)
    assert R.shape == (len(w), 3, 3)
    for w_i, R_i in zip(w, R):
        angle = np.linalg.norm(w_i)
        axis = w_i / angle if angle > 0 else np.array([1.0, 0.0, 0.0])
        np.testing.assert_allclose(R_i, RotationMatrix(AngleAxis(angle, axis)).matrix(), atol=1e-12)
        np.testing.assert_allclose(pose.rotation_exp(w_i), R_i, atol=0)  # unbatched is the same


def test_check_pose_errors_name_the_input():
    M = np.eye(4)
    assert isinstance(pose.check_pose(M, "X_WO"), RigidTransform)
    X = RigidTransform([0.1, 0.2, 0.3])
    assert pose.check_pose(X, "X_WO") is X
    nan = np.eye(4)
    nan[1, 3] = np.nan
    with pytest.raises(ValueError, match=r"^X_WO_visual: .*(NaN|finite)"):
        pose.check_pose(nan, "X_WO_visual")
    skewed = np.eye(4)
    skewed[0, 1] = 0.1
    with pytest.raises(ValueError, match=r"^X_WC: .*orthonormal"):
        pose.check_pose(skewed, "X_WC")
    mirror = np.diag([1.0, 1.0, -1.0, 1.0])
    with pytest.raises(ValueError, match=r"^X_WC: .*determinant"):
        pose.check_pose(mirror, "X_WC")
    with pytest.raises(ValueError, match=r"^initial_pose: .*shape \(3, 3\)"):
        pose.check_pose(np.eye(3), "initial_pose")
    assert not pose.is_valid_pose(nan) and not pose.is_valid_pose(skewed) and not pose.is_valid_pose(np.eye(3))


def _report_worker_signals(args):
    # In a bake worker: 1 where Ctrl-C is left to the parent and SIGTERM ends it quietly, else 0.
    import signal

    _, points = args
    quiet = signal.getsignal(signal.SIGINT) is signal.SIG_IGN and signal.getsignal(signal.SIGTERM) is signal.SIG_DFL
    return np.full(len(points), 1.0 if quiet else 0.0)


def test_bake_workers_leave_ctrl_c_and_sigterm_to_the_parent(tmp_path, monkeypatch):
    # `vitadrake simulate` maps SIGTERM to KeyboardInterrupt. Forked, the pool's workers inherited that,
    # and when the pool ended them with SIGTERM after a bake, one in about three printed a
    # "Process ForkPoolWorker-1: Traceback ... KeyboardInterrupt" on a run that went on fine.
    import signal

    from vitadrake.geometry import signed_distance

    obj = write_obj_with_normals(trimesh.creation.box(extents=[0.02, 0.02, 0.02]), tmp_path / "cube.obj")
    monkeypatch.setattr(signed_distance, "_bake_chunk", _report_worker_signals)
    previous = signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        grid = SignedDistanceGrid.bake(obj, np.array([[-0.01] * 3, [0.01] * 3]), spacing=0.005, margin=0.0,
                                       workers=2, progress=False)
    finally:
        signal.signal(signal.SIGTERM, previous)
    assert grid.values.size > 0 and np.all(grid.values == 1.0)
    # The parent's own handlers are untouched.
    assert signal.getsignal(signal.SIGTERM) is previous


def _fail_on_a_chunk(args):
    raise RuntimeError("a chunk failed")


def test_a_bake_ends_its_workers_by_closing_the_pool_not_by_terminating_it(tmp_path, monkeypatch):
    # With `with Pool()`, every bake ended in Pool.terminate(): the workers get SIGTERM after the
    # parent has locked them out of the task queue, and once (a clean-clone run) one was never ended
    # and the bake waited on it forever. Closed, the pool sends each worker its end.
    import multiprocessing
    import multiprocessing.pool

    from vitadrake.geometry import signed_distance

    obj = write_obj_with_normals(trimesh.creation.box(extents=[0.02, 0.02, 0.02]), tmp_path / "cube.obj")
    terminated, exit_codes = [], []
    terminate, join = multiprocessing.pool.Pool.terminate, multiprocessing.pool.Pool.join

    def recording_terminate(self):
        terminated.append(self)
        terminate(self)

    def recording_join(self):
        join(self)
        exit_codes.extend(p.exitcode for p in self._pool)

    monkeypatch.setattr(multiprocessing.pool.Pool, "terminate", recording_terminate)
    monkeypatch.setattr(multiprocessing.pool.Pool, "join", recording_join)
    bounds = np.array([[-0.01] * 3, [0.01] * 3])
    grid = SignedDistanceGrid.bake(obj, bounds, spacing=0.005, margin=0.0, workers=2, progress=False)
    assert grid.values.shape == (5, 5, 5) and grid.values[2, 2, 2] == pytest.approx(-0.01, abs=1e-6)
    assert terminated == [] and exit_codes == [0, 0], (terminated, exit_codes)
    assert multiprocessing.active_children() == []
    # A chunk that fails still stops the workers at once, and the error reaches the caller.
    monkeypatch.setattr(signed_distance, "_bake_chunk", _fail_on_a_chunk)
    with pytest.raises(RuntimeError, match="a chunk failed"):
        SignedDistanceGrid.bake(obj, bounds, spacing=0.005, margin=0.0, workers=2, progress=False)
    assert len(terminated) == 1
    assert multiprocessing.active_children() == []


def test_a_body_stands_when_its_centre_of_mass_is_over_its_footprint():
    from vitadrake.geometry.resting import overhang_m

    # A unit square footprint under a point above it; the apex does not rest on the plane.
    square = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0.5, 0.5, 1]], float)
    assert overhang_m(square, [0.5, 0.5, 0.3]) == 0.0
    assert overhang_m(square, [1.5, 0.5, 0.3]) == pytest.approx(0.5)
    assert overhang_m(square, [2.0, 2.0, 0.3]) == pytest.approx(np.sqrt(2.0))
    # A line (a cylinder on its side) and a point (a cone on its tip) have no inside.
    line = np.array([[0, 0, 0], [1, 0, 0], [0.5, 0, 0.0005], [0.5, 0.5, 1]], float)
    assert overhang_m(line, [0.5, 0.0, 0.3]) == 0.0
    assert overhang_m(line, [0.5, 0.2, 0.3]) == pytest.approx(0.2)
    assert overhang_m(line, [1.3, 0.0, 0.3]) == pytest.approx(0.3)
    assert overhang_m(np.array([[0, 0, 0], [1, 1, 1]], float), [0.3, 0.4, 1.0]) == pytest.approx(0.5)
    # A box leaning on one edge.
    box = trimesh.creation.box(extents=(0.05, 0.05, 0.08))
    box.apply_transform(trimesh.transformations.rotation_matrix(np.radians(60), [1, 0, 0]))
    assert overhang_m(box.vertices, box.center_mass) > 0.01
    upright = trimesh.creation.box(extents=(0.05, 0.05, 0.08))
    assert overhang_m(upright.vertices, upright.center_mass) == 0.0


def test_two_writers_of_one_obj_at_once_both_finish(tmp_path, monkeypatch):
    # Two `vitadrake simulate` runs converting one new mesh into the cache at once: both wrote
    # "NAME.obj.tmp", the first moved it into place, and the second failed with "No such file or
    # directory: '...obj.tmp' -> '...obj'". Here two threads both write their temporary file before
    # either moves it.
    import pathlib
    import threading

    barrier = threading.Barrier(2, timeout=10)
    original = pathlib.Path.write_text

    def write_then_wait(self, *args, **kwargs):
        result = original(self, *args, **kwargs)
        if self.name.endswith(".tmp"):
            barrier.wait()
        return result

    monkeypatch.setattr(pathlib.Path, "write_text", write_then_wait)
    mesh = trimesh.creation.box(extents=(0.02, 0.03, 0.04))
    errors = []

    def write():
        try:
            write_obj_with_normals(mesh, tmp_path / "cache" / "box.obj")
        except Exception as error:  # noqa: BLE001 - recorded for the assertion
            errors.append(error)

    threads = [threading.Thread(target=write) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(20)
    assert errors == []
    assert trimesh.load(tmp_path / "cache" / "box.obj").extents == pytest.approx([0.02, 0.03, 0.04])
    assert [p.name for p in (tmp_path / "cache").iterdir()] == ["box.obj"]      # no temporary file left

"""OnnxPoseBackbone: FoundationPose's refine and score networks (ONNX, onnxruntime) as a backbone.

A visual backbone (ports per :mod:`vitadrake.backbones.contract`, plus an ``object_mask`` input like
:class:`~vitadrake.backbones.depth_tracker.DepthTracker`'s) that runs the two networks of
FoundationPose in the form NVIDIA distributes them for Isaac ROS (``refine_model.onnx``,
``score_model.onnx``) with onnxruntime: the CUDA provider when ``onnxruntime.get_available_providers()``
lists it, else the CPU provider (the ``providers`` parameter overrides). Nothing is downloaded: the
scenario names the model files.

Using real FoundationPose models
--------------------------------
Get ``refine_model.onnx`` and ``score_model.onnx`` (NGC, "nvidia/isaac/foundationpose", ``*_onnx``
versions) and point the scenario's backbone at them::

    backbone:
      name: onnx
      parameters:
        refine_model: /path/to/refine_model.onnx
        score_model: /path/to/score_model.onnx
        refine_iterations: 5          # optional, see OnnxPoseParams
        track_refine_iterations: 2

Relative paths resolve like every scenario path (beside the scenario file first) when the station
passes the scenario to :func:`params_from_backbone_config`. The networks see the scenario's object
mesh as rendered by Drake: with its own OBJ/MTL materials and textures when it has them (Isaac ROS
asks for a textured mesh too), else in a uniform grey (``render_gray``).

The network contract (checked at construction; a model that differs is refused before any simulation)
------------------------------------------------------------------------------------------------------
- Inputs ``input1`` = the **rendered** crop, ``input2`` = the **observed** (real) crop, each
  ``[N, 160, 160, 6]`` float32, NHWC, channels ``R, G, B, X, Y, Z`` (N hypotheses; the batch
  dimension may be symbolic or a fixed number, which is then the chunk size).
- Refine outputs ``output1`` = translation delta ``[N, 3]``, ``output2`` = rotation delta ``[N, 3]``.
  Score output ``output1``, ``[1, N]`` or ``[N]`` (one logit per hypothesis; the best is the argmax).
  (The Isaac ROS node binds ``output1``/``output2`` to its translation/rotation tensors and feeds
  ``{rendered, observed}`` as ``{input1, input2}``, the order of FoundationPose's ``model(A, B)``.)
- RGB in [0, 1] (uint8 / 255), as FoundationPose's ``transform_batch`` and Isaac ROS's ``ConvertTo``.
- XYZ: camera-frame points of each pixel (observed: back-projected depth; rendered: back-projected
  rendered depth), minus the hypothesis' translation ``p_CB`` (B: the mesh's bounding-box centre, the
  frame FoundationPose's poses are in), divided by the mesh radius ``diameter / 2``; a channel is
  set to 0 where the pixel's depth is below ``xyz_min_depth_m`` (no data) or where the normalized
  value reaches ``xyz_bound`` (2: farther than a diameter from the hypothesis). ``diameter`` is the
  largest distance between two mesh vertices (FoundationPose's ``compute_mesh_diameter``).
- Crops (FoundationPose ``compute_crop_window_tf_batch``, method ``box_3d``): with
  ``r = diameter * crop_ratio / 2`` (crop_ratio 1.2 for refine, 1.1 for score), the points ``p_CB``
  and ``p_CB +- r`` along the camera's x and y axes are projected; the window is the square of
  half-size ``max |uv - uv_centre|`` around the projected centre, its edges rounded to pixels, mapped
  to 160 x 160 by ``u' = s_x (u - left)``, ``v' = s_y (v - top)``, ``s = 160 / (right - left)``
  (OpenCV/CV-CUDA warp convention, pixel centres at integers). The observed crop samples the image
  at ``u = left + u' / s_x`` (RGB bilinear, XYZ nearest, zero outside the image); the rendered crop
  is rendered directly with the crop's intrinsics ``K' = [[s_x f_x, 0, s_x (c_x - left)], [0, s_y f_y,
  s_y (c_y - top)], [0, 0, 1]]`` by Drake's VTK engine (a private SceneGraph holding only the object
  mesh; black background, like nvdiffrast's).
- Decoder (FoundationPose ``predict_pose_refine`` / Isaac ROS ``apply_deltas_kernel``): with
  ``w = tanh(output2) * rot_normalizer`` (0.349 rad = 20 degrees) and ``dt = output1 * diameter / 2``,
  ``R_CB' = exp(w)^T R_CB`` (the transpose of the Rodrigues matrix, multiplied on the **left**: a
  rotation about the camera frame's axes through the object centre B) and ``p_CB' = p_CB + dt``
  (camera frame). Poses leave the backbone as ``X_WO = X_WC X_CB X_BO``.

Each frame (``period_s``), in the camera frame C (``X_WC`` from its input, identity when unconnected)
-------------------------------------------------------------------------------------------------
**Tracking** (status "tracking"; from ``reseed_pose.X_WO`` when valid, else from the last pose):
``track_refine_iterations`` refine steps from that pose (FoundationPose's ``track_one``: no
scoring), then the lost test below.

**Registration** (before the first pose, and every frame while lost): hypotheses are
``registration_views`` viewpoints (Fibonacci sphere) x ``registration_inplane`` in-plane rotations,
each turned so its viewpoint faces the camera, all placed at one translation: the 3-D centroid of the
valid depth pixels of the ``object_mask`` input (non-zero pixels, at least ``min_mask_pixels``) or
else the translation of the ``initial_pose`` input. The ``initial_pose`` itself and, while lost, the
frozen last pose are added as hypotheses. All are refined ``refine_iterations`` times, scored together
by the score model (FoundationPose's score network compares the hypotheses of one batch with each
other, so they are scored in one run), and the argmax is tested. FoundationPose guesses the
translation from the mask's 2-D box centre and median depth; the mask centroid used here is on the
visible surface too, and the refiner closes the gap in depth either way.

**Lost test** (honest, model-agnostic; FoundationPose has none): the pose is "lost" when the object
centre is not in front of the camera, when its refine crop holds fewer than ``min_crop_depth_pixels``
valid depth pixels (all NaN or zero depth, object out of view), or when the depth *agreement* at the
result is below ``lost_agreement``. Agreement: the object is rendered at the result in its refine
crop; of its silhouette pixels, those whose observed depth is within ``depth_tolerance_m`` of the
rendered depth are matched, those observed nearer by more than that are occluded (a hand in front),
and ``agreement = matched / max(silhouette - occluded, min_evidence_share * silhouette)``: the
floor keeps a fully covered object from being vouched for by the few pixels left. After a
registration the best score must also reach ``min_score`` (default -inf: FoundationPose's logits
have no calibrated scale). Lost: the output pose stays frozen at the last pose (never a made-up one),
confidence 0; before any pose the output is NaN with "not_initialized" (or the ``initial_pose`` with
"lost" when one was given: a pose the depth does not confirm). A reseed whose result fails the test
still moves the output to the reseed pose (status "lost"), as the DepthTracker does. Confidence while
tracking is the agreement.

State (in the Context): the latched pose and status, plus the last agreement, best score and where
the pose came from (``source``). The ONNX sessions and the private SceneGraph are read-only after
construction; everything is a deterministic function of the inputs and the state.

Cost (this machine, CPU provider, the tests' tiny graphs, 320 x 240 images, shared CPU): each
hypothesis and refine step renders a 160 x 160 colour and depth crop with VTK and samples the
observed crop, ~5 ms; a tracking frame (2 refine steps + the agreement render) takes ~20 ms plus the
networks' own time; a registration of the default 252 hypotheses x (5 refine steps + 1 scoring) takes
~13 s plus the networks' time, so it runs only on the first frame and while lost (fewer
``registration_views`` / ``registration_inplane`` / ``refine_iterations`` make it cheaper).
FoundationPose's real networks are far slower on a CPU than on a GPU: use the CUDA provider.
"""

from __future__ import annotations

import copy
import dataclasses
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import (
    ClippingRange,
    ColorRenderCamera,
    DepthRange,
    DepthRenderCamera,
    GeometryInstance,
    MakeRenderEngineVtk,
    Mesh,
    PerceptionProperties,
    RenderCameraCore,
    RenderEngineVtkParams,
    RenderLabel,
    SceneGraph,
)
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.sensors import CameraInfo, ImageLabel16I
from scipy.spatial import ConvexHull, QhullError
from scipy.spatial.distance import pdist

from vitadrake.backbones.contract import BackboneBase, BackboneState, BackboneStatus, nan_pose
from vitadrake.backbones.depth_tracker import rotation_hypotheses
from vitadrake.geometry.mesh_io import drake_obj_path
from vitadrake.geometry.pinhole import rendered_from_centred
from vitadrake.geometry.pose import rotation_exp

LABEL = "onnx"
CROP_SIZE = 160          # the networks' input resolution (fixed by the published models)
CHANNELS = 6             # R, G, B, X, Y, Z
INPUT_NAMES = ("input1", "input2")
REFINE_OUTPUTS = ("output1", "output2")
SCORE_OUTPUTS = ("output1",)
_RENDERER = "onnx_pose_vtk"
MAX_CANVAS = 4096        # pixels: crops needing a larger render canvas are left empty (see CropRenderer)


@dataclasses.dataclass
class OnnxPoseParams:
    """Settings of :class:`OnnxPoseBackbone` (see the module docstring). Units: m, pixels, rad."""

    refine_model: str = ""                 # path of the refine ONNX file (required)
    score_model: str = ""                  # path of the score ONNX file (required)
    providers: str = ""                    # comma-separated onnxruntime providers; "" = CUDA if available, else CPU
    refine_iterations: int = 5             # refine steps of a registration (FoundationPose est_refine_iter)
    track_refine_iterations: int = 2       # refine steps per tracking frame (FoundationPose track_refine_iter)
    registration_views: int = 42           # viewpoints of the registration hypotheses ...
    registration_inplane: int = 6          # ... times in-plane rotations (42 x 6 = 252, FoundationPose's grid)
    refine_crop_ratio: float = 1.2
    score_crop_ratio: float = 1.1
    rot_normalizer: float = 0.349065850398865  # 20 degrees: |rotation delta| per axis <= this
    xyz_min_depth_m: float = 0.1           # XYZ channels: depth below this is no data (Isaac ROS min_depth)
    xyz_bound: float = 2.0                 # XYZ channels: normalized values reaching this are zeroed
    min_depth_m: float = 0.01              # depth image outside [min, max] is no measurement
    max_depth_m: float = 10.0
    min_mask_pixels: int = 30              # a mask with fewer valid depth pixels does not register
    min_crop_depth_pixels: int = 30        # fewer valid depth pixels in the crop: lost
    depth_tolerance_m: float = 0.01        # lost test: rendered vs observed depth match
    min_evidence_share: float = 0.25       # lost test: agreement denominator floor (share of silhouette)
    lost_agreement: float = 0.4            # agreement below this: lost
    min_score: float = float("-inf")       # registration: best score below this: lost
    batch_size: int = 64                   # hypotheses per refine-model run (memory bound)
    render_gray: float = 0.7               # diffuse grey of an untextured mesh in the rendered crops

    def validate(self, where: str = "OnnxPoseParams.") -> None:
        """Raise ValueError naming the field (``where`` + name) of a value out of range."""
        for name in ("refine_iterations", "track_refine_iterations", "registration_views", "registration_inplane",
                     "min_mask_pixels", "min_crop_depth_pixels", "batch_size"):
            v = getattr(self, name)
            if not (isinstance(v, (int, np.integer)) and v >= 1):
                raise ValueError(f"{where}{name} must be a positive integer, got {v!r}")
        for name in ("refine_crop_ratio", "score_crop_ratio", "rot_normalizer", "xyz_min_depth_m", "xyz_bound",
                     "min_depth_m", "max_depth_m", "depth_tolerance_m"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{where}{name} must be positive and finite, got {v}")
        for name in ("min_evidence_share", "lost_agreement", "render_gray"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{where}{name} must be within [0, 1], got {v}")
        if self.max_depth_m <= self.min_depth_m:
            raise ValueError(f"{where}max_depth_m ({self.max_depth_m}) must exceed min_depth_m "
                             f"({self.min_depth_m})")
        if np.isnan(self.min_score):
            raise ValueError(f"{where}min_score must be a number (-inf disables it), got nan")
        for name in ("refine_model", "score_model"):
            if not str(getattr(self, name)).strip():
                raise ValueError(f"{where}{name}: the onnx backbone needs the path of the model file")


@dataclasses.dataclass
class OnnxPoseState(BackboneState):
    """What the ONNX backbone remembers (in the Context)."""

    agreement: float = float("nan")   # depth agreement of the last result (see the lost test)
    score: float = float("nan")       # best score of the last registration
    source: str = ""                  # "track", "reseed", "mask", "initial_pose", "last_pose", or ""


# --- the model files ----------------------------------------------------------------------------------
def default_providers(available: Optional[Sequence[str]] = None) -> list:
    """CUDA first when onnxruntime has it, then CPU (always)."""
    import onnxruntime as ort  # imported on use: importing this module (as the station does) stays cheap

    available = list(ort.get_available_providers() if available is None else available)
    return (["CUDAExecutionProvider"] if "CUDAExecutionProvider" in available else []) + ["CPUExecutionProvider"]


def _describe(args) -> str:
    return ", ".join(f"{a.name} {list(a.shape)} {a.type}" for a in args) or "nothing"


class OnnxModel:
    """One ONNX file in an onnxruntime session, its signature checked against FoundationPose's.

    ``kind`` is "refine" or "score". Raises FileNotFoundError for a missing file and ValueError naming
    the expected signature for a model whose input or output names, shapes or types differ."""

    def __init__(self, path, kind: str, providers: Optional[Sequence[str]] = None):
        import onnxruntime as ort

        if kind not in ("refine", "score"):
            raise ValueError(f"OnnxModel kind must be 'refine' or 'score', got {kind!r}")
        self.path = Path(path).expanduser()
        self.kind = kind
        if not self.path.is_file():
            raise FileNotFoundError(f"{kind} model file {str(self.path)!r} does not exist (nothing is downloaded: "
                                    f"set backbone.parameters.{kind}_model to the ONNX file)")
        outputs = REFINE_OUTPUTS if kind == "refine" else SCORE_OUTPUTS
        out_shape = "[N,3] float32" if kind == "refine" else "[1,N] or [N] float32"
        self.expected = (f"{kind} model {self.path.name}: expected inputs {', '.join(INPUT_NAMES)} of shape "
                         f"[N,{CROP_SIZE},{CROP_SIZE},{CHANNELS}] float32 and outputs {', '.join(outputs)} "
                         f"of shape {out_shape}")
        try:
            self.session = ort.InferenceSession(str(self.path), providers=list(providers or default_providers()))
        except Exception as e:  # onnxruntime raises its own types for unreadable files
            raise ValueError(f"{self.expected}; the file could not be loaded: {e}") from e
        ins, outs = self.session.get_inputs(), self.session.get_outputs()
        got = f"got inputs {_describe(ins)}; outputs {_describe(outs)}"
        if sorted(a.name for a in ins) != sorted(INPUT_NAMES):
            raise ValueError(f"{self.expected}; {got}")
        batch = set()
        for a in ins:
            shape = list(a.shape)
            if a.type != "tensor(float)" or len(shape) != 4 or shape[1:] != [CROP_SIZE, CROP_SIZE, CHANNELS]:
                raise ValueError(f"{self.expected}; {got}")
            if isinstance(shape[0], int) and shape[0] > 0:
                batch.add(shape[0])
        names = {a.name: a for a in outs}
        if any(n not in names for n in outputs):
            raise ValueError(f"{self.expected}; {got}")
        for n in outputs:
            shape = list(names[n].shape)
            if kind == "refine":  # [N, 3]; a symbolic second dimension is accepted (checked when run)
                ok = len(shape) == 2 and (shape[1] == 3 or not isinstance(shape[1], int))
            else:
                ok = len(shape) in (1, 2)
            if names[n].type != "tensor(float)" or not ok:
                raise ValueError(f"{self.expected}; {got}")
        if len(batch) > 1:
            raise ValueError(f"{self.expected} (one batch size N for both inputs); {got}")
        # A fixed batch dimension (e.g. an export at N=1) is the chunk size the model must be run with.
        self.fixed_batch = batch.pop() if batch else None
        self.outputs = outputs
        self.providers = self.session.get_providers()

    def run(self, rendered: np.ndarray, observed: np.ndarray, chunk: int) -> list:
        """Outputs (in ``self.outputs`` order) for N hypotheses, run in chunks of ``chunk`` (or the fixed
        batch size, padding the last chunk by repeating its last hypothesis). A score model with a
        fixed batch size then compares the hypotheses chunk by chunk only (FoundationPose's scorer
        compares a whole batch): export score models with a symbolic N."""
        n = len(rendered)
        size = self.fixed_batch or chunk
        parts = [[] for _ in self.outputs]
        for start in range(0, n, size):
            a, b = rendered[start:start + size], observed[start:start + size]
            m = len(a)
            if self.fixed_batch and m < size:
                pad = size - m
                a = np.concatenate([a, np.repeat(a[-1:], pad, axis=0)])
                b = np.concatenate([b, np.repeat(b[-1:], pad, axis=0)])
            res = self.session.run(list(self.outputs), {"input1": np.ascontiguousarray(a, np.float32),
                                                        "input2": np.ascontiguousarray(b, np.float32)})
            for i, r in enumerate(res):
                r = np.asarray(r, dtype=np.float64)
                r = r.reshape(-1, 3) if self.kind == "refine" else r.reshape(-1)
                if len(r) != len(a):
                    raise ValueError(f"{self.kind} model {self.path.name}: output {self.outputs[i]} has "
                                     f"{len(r)} rows for a batch of {len(a)} hypotheses")
                parts[i].append(r[:m])
        return [np.concatenate(p) for p in parts]


# --- the maths of FoundationPose's pre/post-processing (numpy, vectorized over hypotheses) ----------------
def mesh_diameter(vertices: np.ndarray) -> float:
    """Largest distance between two vertices (on the convex hull's vertices: the same maximum)."""
    v = np.asarray(vertices, dtype=float)
    try:
        v = v[ConvexHull(v).vertices]
    except (QhullError, ValueError):  # flat or tiny meshes: all vertices
        pass
    return float(pdist(v).max()) if len(v) > 1 else 0.0


def crop_windows(p_CB: np.ndarray, K: np.ndarray, diameter: float, crop_ratio: float,
                 out_size: int = CROP_SIZE) -> np.ndarray:
    """Crop windows (N, 4) = (left, top, s_x, s_y) of hypotheses with object centres ``p_CB`` (N, 3):
    FoundationPose's ``box_3d`` window (see the module docstring). Centres must be in front (z > 0)."""
    p = np.asarray(p_CB, dtype=float).reshape(-1, 3)
    r = diameter * crop_ratio / 2.0
    offsets = np.array([[0, 0, 0], [r, 0, 0], [-r, 0, 0], [0, r, 0], [0, -r, 0]], dtype=float)
    pts = p[:, None, :] + offsets[None]                                   # (N, 5, 3)
    uv = np.einsum("ij,nkj->nki", K, pts)
    uv = uv[..., :2] / uv[..., 2:3]
    center = uv[:, 0]
    radius = np.abs(uv - center[:, None]).reshape(len(p), -1).max(axis=1)
    left, right = np.round(center[:, 0] - radius), np.round(center[:, 0] + radius)
    top, bottom = np.round(center[:, 1] - radius), np.round(center[:, 1] + radius)
    sx = out_size / np.maximum(right - left, 1e-9)
    sy = out_size / np.maximum(bottom - top, 1e-9)
    return np.stack([left, top, sx, sy], axis=1)


def crop_intrinsics(K: np.ndarray, window: np.ndarray) -> np.ndarray:
    """Intrinsics (N, 3, 3) of the crops: the camera K seen through ``u' = s_x (u - left)``."""
    left, top, sx, sy = np.asarray(window, dtype=float).T
    Kc = np.zeros((len(left), 3, 3))
    Kc[:, 0, 0], Kc[:, 0, 2] = sx * K[0, 0], sx * (K[0, 2] - left)
    Kc[:, 1, 1], Kc[:, 1, 2] = sy * K[1, 1], sy * (K[1, 2] - top)
    Kc[:, 0, 1] = sx * K[0, 1]
    Kc[:, 2, 2] = 1.0
    return Kc


def _axis_samples(start: float, scale: float, n_src: int, out_size: int):
    """Source coordinates ``start + i / scale`` of the crop's pixels i along one axis: the nearest
    index, the bilinear pair (i0, i0 + 1) with the weight of i0 + 1, and which of them are inside."""
    x = start + np.arange(out_size, dtype=float) / scale
    near = np.rint(x).astype(np.intp)
    i0 = np.floor(x).astype(np.intp)
    return near, (near >= 0) & (near < n_src), i0, x - i0


def sample_crop(rgb01: np.ndarray, xyz: np.ndarray, window, out_size: int = CROP_SIZE):
    """One observed crop: RGB (S, S, 3) float32 (bilinear) and XYZ (S, S, 3) (nearest), sampled at
    ``u = left + u' / s_x``, ``v = top + v' / s_y`` (the crop is an axis-aligned scaling, so both
    samplings are separable: rows first, then columns); zero outside the image. ``rgb01``: the image
    as float32 in [0, 1]."""
    H, W = xyz.shape[:2]
    left, top, sx, sy = (float(x) for x in window)
    un, uin, u0, fu = _axis_samples(left, sx, W, out_size)
    vn, vin, v0, fv = _axis_samples(top, sy, H, out_size)
    obs_xyz = np.take(np.take(xyz, np.clip(vn, 0, H - 1), axis=0), np.clip(un, 0, W - 1), axis=1)
    obs_xyz *= (vin[:, None] & uin[None, :])[..., None]
    rows = np.zeros((out_size, W, 3), dtype=np.float32)
    for dv, wv in ((0, 1.0 - fv), (1, fv)):
        vv = v0 + dv
        weight = (wv * ((vv >= 0) & (vv < H))).astype(np.float32)       # outside: the warp's zero border
        rows += weight[:, None, None] * np.take(rgb01, np.clip(vv, 0, H - 1), axis=0)
    out = np.zeros((out_size, out_size, 3), dtype=np.float32)
    for du, wu in ((0, 1.0 - fu), (1, fu)):
        uu = u0 + du
        weight = (wu * ((uu >= 0) & (uu < W))).astype(np.float32)
        out += weight[None, :, None] * np.take(rows, np.clip(uu, 0, W - 1), axis=1)
    return out, obs_xyz


def sample_crops(rgb: np.ndarray, xyz: np.ndarray, window: np.ndarray, out_size: int = CROP_SIZE):
    """Observed crops of N windows: RGB (N, S, S, 3) in [0, 1] from a uint8 image, XYZ (N, S, S, 3)."""
    rgb01 = np.asarray(rgb, dtype=np.float32) / np.float32(255.0)
    crops = [sample_crop(rgb01, xyz, w, out_size) for w in np.asarray(window, dtype=float)]
    return np.stack([c[0] for c in crops]), np.stack([c[1] for c in crops])


def normalize_xyz(xyz: np.ndarray, p_CB: np.ndarray, radius: float, min_depth: float, bound: float) -> np.ndarray:
    """FoundationPose's XYZ normalization: ``(xyz - p_CB) / radius``, channels zeroed where the depth
    is below ``min_depth`` (no data) or the normalized value reaches ``bound``."""
    xyz = np.asarray(xyz, dtype=np.float32)
    out = (xyz - np.asarray(p_CB, dtype=np.float32).reshape(-1, 1, 1, 3)) * np.float32(1.0 / radius)
    with np.errstate(invalid="ignore"):
        bad = (xyz[..., 2:3] < min_depth) | ~(np.abs(out) < bound)   # the negation also catches NaN
    return np.where(bad, np.float32(0.0), out)


def apply_refine_deltas(R_CB: np.ndarray, p_CB: np.ndarray, trans: np.ndarray, rot: np.ndarray,
                        diameter: float, rot_normalizer: float):
    """Decode refine outputs (N, 3) into new poses: ``R' = exp(tanh(rot) * rot_normalizer)^T R``,
    ``p' = p + trans * diameter / 2`` (camera frame; see the module docstring)."""
    w = np.tanh(np.asarray(rot, dtype=float)) * rot_normalizer
    dR = np.swapaxes(rotation_exp(w), 1, 2)
    return dR @ R_CB, p_CB + np.asarray(trans, dtype=float) * (diameter / 2.0)


def _orthonormalize(R: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(R)
    D = np.ones(R.shape[:-1])
    D[..., 2] = np.linalg.det(U @ Vt)
    return (U * D[..., None, :]) @ Vt


# --- the renderer of the hypothesis crops -------------------------------------------------------------
class CropRenderer:
    """The object mesh alone in a private SceneGraph with Drake's VTK engine; renders colour and depth
    crops of pose hypotheses with the crops' intrinsics. Moving the camera (``X_OC``) instead of the
    object keeps the scene constant: the SceneGraph's context never changes after construction."""

    def __init__(self, obj_path, gray: float):
        params = RenderEngineVtkParams()
        params.default_clear_color = [0.0, 0.0, 0.0]   # black background, as nvdiffrast's
        # A default, not a property: an explicit ("phong", "diffuse") would override the mesh's own
        # materials and textures (OBJ + MTL), which the networks should see when the mesh has them.
        params.default_diffuse = [gray, gray, gray, 1.0]
        self._scene_graph = SceneGraph()
        self._scene_graph.AddRenderer(_RENDERER, MakeRenderEngineVtk(params))
        source = self._scene_graph.RegisterSource("onnx_pose_object")
        instance = GeometryInstance(RigidTransform(), Mesh(str(obj_path)), "object")
        props = PerceptionProperties()
        props.AddProperty("label", "id", RenderLabel(1))
        instance.set_perception_properties(props)
        self._scene_graph.RegisterAnchoredGeometry(source, instance)
        self._context = self._scene_graph.CreateDefaultContext()
        self._query = self._scene_graph.get_query_output_port().Eval(self._context)
        self._world = self._scene_graph.world_frame_id()

    def render(self, X_CO: RigidTransform, Kc: np.ndarray, depth_only: bool, near: float, far: float,
               size: int = CROP_SIZE):
        """(rgb (S, S, 3) uint8 or None, depth (S, S) float64 with NaN off the object) of the crop with
        intrinsics Kc.

        A crop's principal point is where the optical axis lands, outside the crop for an object away
        from the image centre, and Drake's CameraInfo wants it inside the image: the crop is then cut
        from a wider canvas that contains it (moving the principal point only shifts the image)."""
        if not (np.isfinite(Kc).all() and abs(Kc[0, 2]) < MAX_CANVAS and abs(Kc[1, 2]) < MAX_CANVAS):
            # A centre so far off-axis (or an object so small in the image) that the canvas would be
            # huge: the crop shows nothing, and the lost test will say so.
            return (None if depth_only else np.zeros((size, size, 3), np.uint8)), np.full((size, size), np.nan)
        (ox, wc), (oy, hc) = (_canvas(Kc[0, 2], size), _canvas(Kc[1, 2], size))
        # Kc has its pixel centres at integers (the warp's convention); Drake renders half a pixel on.
        info = rendered_from_centred(CameraInfo(wc, hc, Kc[0, 0], Kc[1, 1], Kc[0, 2] + ox, Kc[1, 2] + oy))
        core = RenderCameraCore(_RENDERER, info, ClippingRange(near, far), RigidTransform())
        X_OC = X_CO.inverse()
        depth = self._query.RenderDepthImage(DepthRenderCamera(core, DepthRange(near * 1.0001, far * 0.9999)),
                                             self._world, X_OC)
        z = np.array(depth.data[oy:oy + size, ox:ox + size, 0], dtype=np.float64)
        z[~np.isfinite(z) | (z <= 0)] = np.nan
        if depth_only:
            return None, z
        color = self._query.RenderColorImage(ColorRenderCamera(core, False), self._world, X_OC)
        rgb = np.array(color.data[oy:oy + size, ox:ox + size, :3], dtype=np.uint8)
        rgb[np.isnan(z)] = 0
        return rgb, z


def _canvas(c: float, size: int):
    """(offset, extent) of a canvas axis holding the crop [0, size) and, strictly inside, the principal
    point c (crop coordinates): the crop starts at ``offset`` in the canvas."""
    if c <= 0.0:
        offset = int(np.ceil(-c)) + 1
        return offset, size + offset
    if c >= size:
        return 0, int(np.floor(c)) + 2
    return 0, size


def _backproject_grid(z: np.ndarray, Kc: np.ndarray) -> np.ndarray:
    """Camera-frame points (S, S, 3) of a crop's depth (NaN: no data -> 0)."""
    S = z.shape[0]
    g = np.arange(S, dtype=float)
    zz = np.nan_to_num(z, nan=0.0)
    x = (g[None, :] - Kc[0, 2]) * zz / Kc[0, 0]
    y = (g[:, None] - Kc[1, 2]) * zz / Kc[1, 1]
    return np.stack([x, y, zz], axis=-1)


# --- the System ---------------------------------------------------------------------------------------
class OnnxPoseBackbone(BackboneBase):
    """FoundationPose-compatible ONNX backbone (see the module docstring).

    ``object_model``: an :class:`~vitadrake.geometry.object_model.ObjectModel` (or any object with a
    ``mesh`` (trimesh, metres, frame O) and an ``obj_path``). ``camera_info``: the camera's intrinsics
    and image size. ``params``: :class:`OnnxPoseParams` (model paths required). Ports: the contract's
    (``color_image``, ``depth_image``, ``X_WC``, ``initial_pose``, ``reseed_pose`` -> ``X_WO``,
    ``status``) plus ``object_mask`` (``ImageLabel16I``, non-zero = object) for registration.
    Status label ``onnx:<refine model file name>``; ``synthetic`` False."""

    def __init__(self, object_model, camera_info: CameraInfo, period_s: float, params: OnnxPoseParams,
                 *, offset_s: float = 0.0):
        params = copy.deepcopy(params)
        params.validate()
        self.params = params
        providers = [p.strip() for p in params.providers.split(",") if p.strip()] or default_providers()
        # Load and check both models before anything else: a wrong file fails here, not mid-simulation.
        self.refine_model = OnnxModel(params.refine_model, "refine", providers)
        self.score_model = OnnxModel(params.score_model, "score", providers)
        mesh = object_model.mesh
        self.diameter = mesh_diameter(mesh.vertices)
        if not self.diameter > 0:
            raise ValueError("OnnxPoseBackbone: the object mesh has no extent (diameter 0)")
        center_O = np.asarray(mesh.bounds, dtype=float).mean(axis=0)
        self.X_OB = RigidTransform(center_O)    # B: the bounding-box centre, FoundationPose's pose frame
        self.X_BO = self.X_OB.inverse()
        self._renderer = CropRenderer(drake_obj_path(object_model.obj_path), params.render_gray)
        self._K = np.array(camera_info.intrinsic_matrix(), dtype=float)
        self._size = (int(camera_info.width()), int(camera_info.height()))
        u, v = np.meshgrid(np.arange(self._size[0], dtype=float), np.arange(self._size[1], dtype=float))
        self._ray_x = (u - self._K[0, 2]) / self._K[0, 0]     # back-projection per pixel, computed once
        self._ray_y = (v - self._K[1, 2]) / self._K[1, 1]
        self.label = f"{LABEL}:{self.refine_model.path.name}"
        super().__init__(period_s, OnnxPoseState(status=BackboneStatus(label=self.label)), offset_s=offset_s)
        self._mask_port = self.DeclareAbstractInputPort("object_mask", AbstractValue.Make(ImageLabel16I()))
        self.set_name("onnx_pose_backbone")

    # --- inputs ---------------------------------------------------------------------------------
    def _check_size(self, name: str, image) -> None:
        if (image.width(), image.height()) != self._size:
            raise ValueError(f"OnnxPoseBackbone: {name} is {image.width()}x{image.height()} (width x height), but "
                             f"the camera_info given at construction expects {self._size[0]}x{self._size[1]}")

    def read_depth(self, context) -> np.ndarray:
        """Depth (H, W) in metres, NaN where there is no measurement."""
        port = self.inputs["depth_image"]
        if not port.HasValue(context):
            raise RuntimeError("OnnxPoseBackbone: input 'depth_image' is not connected; the backbone needs depth")
        image = port.Eval(context)
        self._check_size("depth_image", image)
        z = np.array(image.data[:, :, 0], dtype=np.float64)
        p = self.params
        with np.errstate(invalid="ignore"):
            z[~((z > p.min_depth_m) & (z < p.max_depth_m))] = np.nan
        return z

    def read_color(self, context) -> np.ndarray:
        """RGB (H, W, 3) uint8; black when ``color_image`` is unconnected (the networks then see no colour)."""
        port = self.inputs["color_image"]
        if not port.HasValue(context):
            return np.zeros((self._size[1], self._size[0], 3), dtype=np.uint8)
        image = port.Eval(context)
        self._check_size("color_image", image)
        return np.array(image.data[:, :, :3], dtype=np.uint8)

    def read_mask(self, context) -> Optional[np.ndarray]:
        if not self._mask_port.HasValue(context):
            return None
        image = self._mask_port.Eval(context)
        self._check_size("object_mask", image)
        return image.data[:, :, 0] != 0

    def xyz_map(self, z: np.ndarray) -> np.ndarray:
        """Camera-frame points (H, W, 3) of the depth image (0 where there is no depth)."""
        zz = np.nan_to_num(z, nan=0.0)
        return np.stack([self._ray_x * zz, self._ray_y * zz, zz], axis=-1)

    # --- the pipeline (camera frame, poses X_CB as (R (N, 3, 3), p (N, 3))) ------------------------------
    def _clip(self, z_center: float):
        near = max(0.005, z_center - self.diameter)
        return near, max(z_center + 2.0 * self.diameter, near * 2.0)

    def make_crops(self, rgb: np.ndarray, xyz: np.ndarray, R: np.ndarray, p: np.ndarray, crop_ratio: float):
        """Network inputs for hypotheses (R, p): (rendered (N, S, S, 6), observed (N, S, S, 6)) float32."""
        pr = self.params
        window = crop_windows(p, self._K, self.diameter, crop_ratio)
        Kc = crop_intrinsics(self._K, window)
        rgb01 = np.asarray(rgb, dtype=np.float32) / np.float32(255.0)
        radius = self.diameter / 2.0
        n = len(p)
        rendered = np.empty((n, CROP_SIZE, CROP_SIZE, CHANNELS), dtype=np.float32)
        observed = np.empty((n, CROP_SIZE, CROP_SIZE, CHANNELS), dtype=np.float32)
        for i in range(n):  # one hypothesis at a time: the render is per camera anyway, and it stays in cache
            X_CO = RigidTransform(RotationMatrix(R[i]), p[i]) @ self.X_BO
            color, zr = self._renderer.render(X_CO, Kc[i], False, *self._clip(p[i, 2]))
            rendered[i, ..., :3] = color * np.float32(1.0 / 255.0)
            rendered[i, ..., 3:] = normalize_xyz(_backproject_grid(zr, Kc[i]), p[i], radius, pr.xyz_min_depth_m,
                                                 pr.xyz_bound)[0]
            observed[i, ..., :3], obs_xyz = sample_crop(rgb01, xyz, window[i])
            observed[i, ..., 3:] = normalize_xyz(obs_xyz, p[i], radius, pr.xyz_min_depth_m, pr.xyz_bound)[0]
        return rendered, observed

    def refine(self, rgb: np.ndarray, xyz: np.ndarray, R: np.ndarray, p: np.ndarray, iterations: int):
        """``iterations`` refine-network steps of all hypotheses."""
        R, p = np.array(R, dtype=float), np.array(p, dtype=float)
        for _ in range(iterations):
            front = p[:, 2] > self.params.min_depth_m   # a centre behind the camera has no crop: left as is
            if not front.any():
                break
            rendered, observed = self.make_crops(rgb, xyz, R[front], p[front], self.params.refine_crop_ratio)
            trans, rot = self.refine_model.run(rendered, observed, self.params.batch_size)
            # A non-finite output leaves its hypothesis where it was (the lost test judges it).
            bad = ~(np.isfinite(trans).all(axis=1) & np.isfinite(rot).all(axis=1))
            trans[bad], rot[bad] = 0.0, 0.0
            R[front], p[front] = apply_refine_deltas(R[front], p[front], trans, rot, self.diameter,
                                                      self.params.rot_normalizer)
        return _orthonormalize(R), p

    def score(self, rgb: np.ndarray, xyz: np.ndarray, R: np.ndarray, p: np.ndarray) -> np.ndarray:
        """Score-network logits (N,) of the hypotheses, all in one batch (-inf for centres behind the camera)."""
        scores = np.full(len(p), -np.inf)
        front = p[:, 2] > self.params.min_depth_m
        if front.any():
            rendered, observed = self.make_crops(rgb, xyz, R[front], p[front], self.params.score_crop_ratio)
            (s,) = self.score_model.run(rendered, observed, max(len(rendered), 1))
            scores[front] = np.where(np.isfinite(s), s, -np.inf)
        return scores

    def crop_depth_pixels(self, z: np.ndarray, p: np.ndarray) -> int:
        """Valid depth pixels inside the refine crop window of a centre p (3,) (0 if behind the camera)."""
        if not p[2] > self.params.min_depth_m:
            return 0
        left, top, sx, _ = crop_windows(p[None], self._K, self.diameter, self.params.refine_crop_ratio)[0]
        size = CROP_SIZE / sx
        H, W = z.shape
        u0, u1 = int(max(left, 0)), int(min(np.ceil(left + size), W))
        v0, v1 = int(max(top, 0)), int(min(np.ceil(top + size), H))
        if u1 <= u0 or v1 <= v0:
            return 0
        return int(np.isfinite(z[v0:v1, u0:u1]).sum())

    def agreement(self, z: np.ndarray, xyz: np.ndarray, R: np.ndarray, p: np.ndarray) -> float:
        """Depth agreement of one pose (R (3, 3), p (3,)) with the depth image (see the lost test)."""
        pr = self.params
        if not p[2] > pr.min_depth_m:
            return 0.0
        window = crop_windows(p[None], self._K, self.diameter, pr.refine_crop_ratio)
        Kc = crop_intrinsics(self._K, window)[0]
        X_CO = RigidTransform(RotationMatrix(R), p) @ self.X_BO
        _, zr = self._renderer.render(X_CO, Kc, True, *self._clip(p[2]))
        un, uin = _axis_samples(window[0, 0], window[0, 2], xyz.shape[1], CROP_SIZE)[:2]
        vn, vin = _axis_samples(window[0, 1], window[0, 3], xyz.shape[0], CROP_SIZE)[:2]
        zo = xyz[np.clip(vn, 0, xyz.shape[0] - 1)][:, np.clip(un, 0, xyz.shape[1] - 1), 2]
        zo = zo * (vin[:, None] & uin[None, :])    # observed depth in the crop (nearest), 0: none
        sil = np.isfinite(zr)
        n_sil = int(sil.sum())
        if n_sil == 0:
            return 0.0
        has = sil & (zo > 0)
        diff = np.where(has, zo - np.nan_to_num(zr), np.nan)
        with np.errstate(invalid="ignore"):
            matched = int((np.abs(diff) <= pr.depth_tolerance_m).sum())
            occluded = int((diff < -pr.depth_tolerance_m).sum())
        return float(matched / max(n_sil - occluded, pr.min_evidence_share * n_sil, 1))

    def registration_hypotheses(self, z: np.ndarray, mask: Optional[np.ndarray], seeds: list):
        """Hypotheses (R, p, sources) of a registration: the rotation grid at the mask centroid (or the
        first seed's translation), plus the seeds [(X_CB, source)] themselves."""
        pr = self.params
        centre, grid_source = None, ""
        if mask is not None:
            ok = mask & np.isfinite(z)
            if ok.sum() >= pr.min_mask_pixels:
                centre, grid_source = self.xyz_map(z)[ok].mean(axis=0), "mask"
        if centre is None and seeds and seeds[0][1] == "initial_pose":
            centre, grid_source = seeds[0][0].translation(), "initial_pose"
        Rs, ps, sources = [], [], []
        if centre is not None and centre[2] > pr.min_depth_m:
            R = rotation_hypotheses(centre, pr.registration_views, pr.registration_inplane)
            Rs.append(R)
            ps.append(np.broadcast_to(centre, (len(R), 3)))
            sources += [grid_source] * len(R)
        for X, source in seeds:
            Rs.append(X.rotation().matrix()[None])
            ps.append(X.translation()[None])
            sources.append(source)
        if not Rs:
            return np.zeros((0, 3, 3)), np.zeros((0, 3)), []
        return np.concatenate(Rs), np.array(np.concatenate(ps)), sources

    # --- the frame update ---------------------------------------------------------------------------
    def _state(self, mode: str, X_WO: RigidTransform, frame: int, agreement=float("nan"), score=float("nan"),
               source: str = "") -> OnnxPoseState:
        confidence = float(np.clip(agreement, 0.0, 1.0)) if mode == "tracking" else 0.0
        return OnnxPoseState(X_WO=X_WO, status=BackboneStatus(mode, confidence, self.label, False, frame),
                             agreement=float(agreement), score=float(score), source=source)

    def _track(self, z, rgb, xyz, X_CB: RigidTransform):
        """(R, p, agreement) of a tracking step from X_CB; agreement 0 without depth in the crop."""
        R0, p0 = X_CB.rotation().matrix()[None], X_CB.translation()[None]
        if self.crop_depth_pixels(z, p0[0]) < self.params.min_crop_depth_pixels:
            return R0[0], p0[0], 0.0
        R, p = self.refine(rgb, xyz, R0, p0, self.params.track_refine_iterations)
        if self.crop_depth_pixels(z, p[0]) < self.params.min_crop_depth_pixels:
            return R[0], p[0], 0.0
        return R[0], p[0], self.agreement(z, xyz, R[0], p[0])

    def frame_update(self, context, state: OnnxPoseState) -> OnnxPoseState:
        pr = self.params
        z = self.read_depth(context)
        rgb = self.read_color(context)
        xyz = self.xyz_map(z)
        X_WC = self.read_camera_pose(context)
        X_CW = X_WC.inverse()
        frame = state.status.frame + 1
        mode = state.status.state

        def world(R, p) -> RigidTransform:
            return X_WC @ RigidTransform(RotationMatrix(R), p) @ self.X_BO

        def camera_B(X_WO: RigidTransform) -> RigidTransform:
            return X_CW @ X_WO @ self.X_OB

        reseed = self.read_reseed(context)
        if reseed is not None or mode == "tracking":
            start, source = (reseed, "reseed") if reseed is not None else (state.X_WO, "track")
            R, p, agree = self._track(z, rgb, xyz, camera_B(start))
            if agree >= pr.lost_agreement:
                return self._state("tracking", world(R, p), frame, agree, source=source)
            return self._state("lost", copy.deepcopy(start), frame, agree, source=source)

        # Not initialized or lost: (re-)registration.
        initial = self.read_initial_pose(context)
        seeds = []
        if initial is not None:
            seeds.append((camera_B(initial), "initial_pose"))
        if mode == "lost":
            seeds.append((camera_B(state.X_WO), "last_pose"))
        R, p, sources = self.registration_hypotheses(z, self.read_mask(context), seeds)
        # Only hypotheses whose crop holds depth can be registered (and networks never see empty crops).
        keep = [i for i in range(len(p)) if self.crop_depth_pixels(z, p[i]) >= pr.min_crop_depth_pixels]
        best_agree, best_score, best_source = 0.0, float("nan"), ""
        if keep:
            R, p, sources = R[keep], p[keep], [sources[i] for i in keep]
            R, p = self.refine(rgb, xyz, R, p, pr.refine_iterations)
            scores = self.score(rgb, xyz, R, p)
            b = int(np.argmax(scores))
            best_score, best_source = float(scores[b]), sources[b]
            if self.crop_depth_pixels(z, p[b]) >= pr.min_crop_depth_pixels:
                best_agree = self.agreement(z, xyz, R[b], p[b])
            if best_agree >= pr.lost_agreement and best_score >= pr.min_score:
                return self._state("tracking", world(R[b], p[b]), frame, best_agree, best_score, best_source)
        if mode == "lost":
            return self._state("lost", copy.deepcopy(state.X_WO), frame, best_agree, best_score, best_source)
        if initial is not None:
            return self._state("lost", copy.deepcopy(initial), frame, best_agree, best_score, best_source)
        return self._state("not_initialized", nan_pose(), frame, best_agree, best_score, best_source)


def params_from_backbone_config(config, scenario=None) -> OnnxPoseParams:
    """OnnxPoseParams from a scenario's ``BackboneConfig`` (``backbone.parameters``): the names are the
    fields of :class:`OnnxPoseParams`; ``refine_model`` and ``score_model`` (paths) are required.
    Unknown names are an error naming the field, never ignored. With the ``scenario`` (a loaded
    :class:`~vitadrake.scenario.Scenario`), relative model paths resolve as every scenario path does
    (beside the scenario file first, see :func:`vitadrake.scenario.resolve_path`; a missing file is a
    FileNotFoundError naming the field); without it they stay relative to the working directory."""
    fields = {f.name: f for f in dataclasses.fields(OnnxPoseParams)}
    values = {}
    for key in config.parameters:
        where = f"scenario field 'backbone.parameters.{key}'"
        if key not in fields:
            raise ValueError(f"{where}: unknown to the onnx backbone; known: {', '.join(fields)}")
        kind = fields[key].type
        if kind in (str, "str"):
            values[key] = config.text(key)
            continue
        number = config.number(key)
        if kind in (int, "int"):
            if not np.isfinite(number) or number != int(number):
                raise ValueError(f"{where}: expected an integer, got {config.parameters[key]!r}")
            number = int(number)
        values[key] = number
    for key in ("refine_model", "score_model"):
        if key not in values:
            config.text(key)  # raises the scenario's "the onnx backbone needs it" error naming the field
        if scenario is not None:
            from vitadrake.scenario import resolve_path

            values[key] = str(resolve_path(scenario, values[key], f"backbone.parameters.{key}"))
    params = OnnxPoseParams(**values)
    params.validate(where="scenario field backbone.parameters.")
    return params

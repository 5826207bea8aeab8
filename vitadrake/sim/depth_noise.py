"""DepthNoise: a RealSense-like noise model for Drake's ideal rendered depth images.

Drake's renderer gives exact depth. A structured-light / active-stereo camera (Intel RealSense D4xx)
or a ToF camera does not; this System applies, in order, to each frame:

1. **Invalid input stays invalid.** Pixels that are 0 (Drake's "too close", RealSense's "no data"),
   +inf (Drake's "too far") or NaN pass through unchanged and are never given noise.
2. **Edges have no data.** A valid pixel whose 3x3 neighbourhood spans more than ``edge_jump_m``
   (default 3 cm) becomes 0: stereo matching fails at depth discontinuities (occlusion shadows,
   flying pixels). A "too far" (+inf) neighbour counts as an unbounded jump, so an object's outline
   against empty space is lost too; "no data" (0, NaN) neighbours are ignored. Both sides of a step
   lose their border pixel (the real shadow falls on one side; which one depends on the baseline).
3. **Depth noise.** Gaussian, with a standard deviation that grows with the square of the depth as
   the stereo error does (error in disparity is constant, depth is inverse disparity):
   ``sigma(z) = base_sigma_m + quadratic_sigma_per_m * z**2`` (defaults 1 mm and 2 mm/m^2: 1.5 mm at
   0.5 m, 3 mm at 1 m, 5.5 mm at 1.5 m, about a D435 at its default settings). A noisy depth at or
   below 0 becomes 0.
4. **Dropout.** A random ``dropout_fraction`` (default 0.5 %) of the remaining valid pixels becomes 0
   (specular or dark spots, texture-less patches).
5. **Quantization.** Depths are rounded to multiples of ``quantum_m`` (default 1 mm, the D4xx's
   default depth unit; 0 disables it). Real stereo quantizes disparity; depth is used here for
   simplicity.

Determinism: frame ``k = round(t / period_s)`` draws its noise from
``np.random.default_rng([seed, k])``, so the output is a pure function of the Context's time and
input (cloned or replayed Contexts give the same images) and every frame gets fresh noise. With
``enabled = False`` the output is the input, unchanged.

Everything is vectorized numpy over the whole frame (float32): about 2.5 ms a 320x240 frame on this
machine under load (drawing the Gaussian noise is a third of it).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem
from pydrake.systems.sensors import ImageDepth32F

from vitadrake.profiling import section


@dataclasses.dataclass
class DepthNoiseParams:
    base_sigma_m: float = 0.001            # noise standard deviation at zero depth, metres
    quadratic_sigma_per_m: float = 0.002   # growth of the standard deviation with depth squared, 1/m
    edge_jump_m: float = 0.03              # a 3x3 neighbourhood spanning more than this is an edge -> 0
    dropout_fraction: float = 0.005        # share of valid pixels randomly lost -> 0
    quantum_m: float = 0.001               # depth resolution, metres (0: no quantization)
    seed: int = 0                          # noise seed (non-negative)
    period_s: float = 1.0 / 30.0           # frame period: the noise changes once per frame
    enabled: bool = True                   # False: pass the image through unchanged

    def validate(self) -> None:
        for name in ("base_sigma_m", "quadratic_sigma_per_m", "quantum_m"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"DepthNoiseParams.{name} must be finite and >= 0, got {v}")
        if not (self.edge_jump_m > 0):   # inf allowed: no edge invalidation
            raise ValueError(f"DepthNoiseParams.edge_jump_m must be positive (inf: keep edges), got {self.edge_jump_m}")
        if not (0.0 <= self.dropout_fraction <= 1.0):
            raise ValueError(f"DepthNoiseParams.dropout_fraction must be within [0, 1], got {self.dropout_fraction}")
        if not (isinstance(self.seed, (int, np.integer)) and self.seed >= 0):
            raise ValueError(f"DepthNoiseParams.seed must be a non-negative integer, got {self.seed!r}")
        if not (np.isfinite(self.period_s) and self.period_s > 0):
            raise ValueError(f"DepthNoiseParams.period_s must be positive, got {self.period_s}")


def edge_pixels(z: np.ndarray, edge_jump_m: float, valid: np.ndarray | None = None) -> np.ndarray:
    """Valid pixels of depth image ``z`` (H, W) whose 3x3 neighbourhood spans more than ``edge_jump_m``.
    +inf neighbours count as an unbounded jump; 0 and NaN neighbours are ignored. ``valid``: the
    mask of finite positive pixels, when the caller has it."""
    z = np.asarray(z, dtype=np.float32)
    if valid is None:
        valid = valid_pixels(z)
    # For the neighbourhood maximum, no-data pixels are -inf (ignored) and too-far ones +inf; for the
    # minimum, every invalid pixel is +inf (ignored).
    zmax = _filter3x3(np.where(valid | np.isposinf(z), z, np.float32(-np.inf)), np.maximum)
    zmin = _filter3x3(np.where(valid, z, np.float32(np.inf)), np.minimum)
    with np.errstate(invalid="ignore"):
        return valid & (zmax - zmin > np.float32(edge_jump_m))


def valid_pixels(z: np.ndarray) -> np.ndarray:
    """Pixels holding a measurement: finite and positive."""
    with np.errstate(invalid="ignore"):
        return np.isfinite(z) & (z > 0)


def _filter3x3(a: np.ndarray, op) -> np.ndarray:
    """3x3 maximum or minimum filter (``op`` = np.maximum / np.minimum), borders replicated; separable."""
    p = np.pad(a, 1, mode="edge")
    cols = op(p[:-2], p[1:-1])
    op(cols, p[2:], out=cols)        # in place: fewer large temporaries is most of the speed here
    out = op(cols[:, :-2], cols[:, 1:-1])
    op(out, cols[:, 2:], out=out)
    return out


def frame_index(t: float, period_s: float) -> int:
    """The frame a time belongs to: ``round(t / period_s)``."""
    return int(round(t / period_s))


def add_depth_noise(z: np.ndarray, params: DepthNoiseParams, t: float = 0.0) -> np.ndarray:
    """The noisy version of depth image ``z`` (H, W), metres, at time ``t`` (see the module docstring)."""
    z = np.asarray(z, dtype=np.float32)
    if not params.enabled:
        return z.copy()
    rng = np.random.default_rng([int(params.seed), frame_index(t, params.period_s)])
    valid = valid_pixels(z)
    zv = np.where(valid, z, np.float32(0.0))
    sigma = np.float32(params.quadratic_sigma_per_m) * zv
    sigma *= zv                      # in place: each full-frame temporary costs as much as its arithmetic
    sigma += np.float32(params.base_sigma_m)
    noisy = rng.standard_normal(z.shape, dtype=np.float32)
    noisy *= sigma
    noisy += zv
    if params.quantum_m > 0:
        q = np.float32(params.quantum_m)
        noisy /= q
        np.rint(noisy, out=noisy)
        noisy *= q
    keep = valid & (noisy > 0)
    keep &= ~edge_pixels(z, params.edge_jump_m, valid)
    if params.dropout_fraction > 0:
        keep &= rng.random(z.shape, dtype=np.float32) >= np.float32(params.dropout_fraction)
    # Kept pixels get their noisy depth, newly lost ones 0, invalid input stays as it was (keep is
    # within valid, so zeroing every pixel not kept and then restoring the invalid ones does both).
    np.copyto(noisy, np.float32(0.0), where=~keep)
    np.copyto(noisy, z, where=~valid)
    return noisy


class DepthNoise(LeafSystem):
    """Input ``depth_image`` (ImageDepth32F, ``width`` x ``height``), output ``depth_image`` (the same
    size) with the noise model of the module docstring. Stateless: the output is a function of the
    Context's time and input."""

    def __init__(self, width: int, height: int, params: DepthNoiseParams | None = None):
        super().__init__()
        if not (int(width) == width and int(height) == height and width > 0 and height > 0):
            raise ValueError(f"DepthNoise: width and height must be positive integers, got {width} x {height}")
        params = dataclasses.replace(params) if params is not None else DepthNoiseParams()
        params.validate()
        self._width, self._height = int(width), int(height)
        self._params = params
        self.DeclareAbstractInputPort("depth_image", AbstractValue.Make(ImageDepth32F(self._width, self._height)))
        self.DeclareAbstractOutputPort("depth_image",
                                       lambda: AbstractValue.Make(ImageDepth32F(self._width, self._height)),
                                       self._calc)

    @property
    def params(self) -> DepthNoiseParams:
        return dataclasses.replace(self._params)

    def _calc(self, context, output):
        with section("render"):          # evaluating the camera's port renders the frame
            image = self.get_input_port(0).Eval(context)
        with section("depth_noise"):
            self._apply(context, image, output)

    def _apply(self, context, image, output):
        if image.width() != self._width or image.height() != self._height:
            raise ValueError(f"DepthNoise input depth_image: expected a {self._width}x{self._height} "
                             f"(width x height) ImageDepth32F, got {image.width()}x{image.height()}")
        out = output.get_mutable_value()
        if out.width() != self._width or out.height() != self._height:
            out.resize(self._width, self._height)
        out.mutable_data[:, :, 0] = add_depth_noise(image.data[:, :, 0], self._params, context.get_time())

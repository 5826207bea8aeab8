"""DepthNoise on synthetic depth images: flat walls, a step, invalid pixels; as a function and as a System."""

import dataclasses

import numpy as np
import pytest
from pydrake.common.value import AbstractValue
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantValueSource
from pydrake.systems.sensors import ImageDepth32F

from vitadrake.sim.depth_noise import DepthNoise, DepthNoiseParams, add_depth_noise, edge_pixels

W, H = 320, 240


def flat(z, w=W, h=H):
    return np.full((h, w), z, dtype=np.float32)


def step(near=0.6, far=1.0, column=W // 2):
    z = flat(near)
    z[:, column:] = far
    return z


def image(z):
    img = ImageDepth32F(z.shape[1], z.shape[0])
    img.mutable_data[:, :, 0] = z
    return img


def run(system, img, t=0.0):
    context = system.CreateDefaultContext()
    context.SetTime(t)
    system.get_input_port(0).FixValue(context, img)
    return system.get_output_port(0).Eval(context).data[:, :, 0].copy()


def test_sigma_grows_with_depth():
    p = DepthNoiseParams(dropout_fraction=0.0)
    for z0 in (0.5, 1.5):
        out = add_depth_noise(flat(z0), p, t=0.0)
        assert np.all(out > 0)
        expected = p.base_sigma_m + p.quadratic_sigma_per_m * z0**2   # 1.5 mm at 0.5 m, 5.5 mm at 1.5 m
        # Quantization (1 mm) adds about q^2 / 12 to the variance.
        measured = out.std()
        assert measured == pytest.approx(np.sqrt(expected**2 + p.quantum_m**2 / 12), rel=0.05), z0
        assert abs(out.mean() - z0) < 1e-4
    near = add_depth_noise(flat(0.5), p).std()
    far = add_depth_noise(flat(1.5), p).std()
    assert far > 3 * near
    # Without quantization the spread is sigma itself.
    raw = add_depth_noise(flat(1.0), dataclasses.replace(p, quantum_m=0.0))
    assert raw.std() == pytest.approx(0.003, rel=0.03)


def test_step_edges_become_invalid():
    p = DepthNoiseParams(dropout_fraction=0.0)
    z = step()
    out = add_depth_noise(z, p)
    # The two columns either side of the step have no data; everything else does.
    np.testing.assert_array_equal(out[:, W // 2 - 1:W // 2 + 1], 0.0)
    rest = np.delete(out, [W // 2 - 1, W // 2], axis=1)
    assert np.all(rest > 0)
    # A smaller jump than edge_jump_m is no edge (a 2 cm step against the 3 cm default).
    assert not edge_pixels(step(0.60, 0.62), p.edge_jump_m).any()
    assert edge_pixels(step(0.60, 0.64), p.edge_jump_m).sum() == 2 * H
    # A slanted wall steeper than the threshold per pixel is all edge; a gentle one none.
    ramp = np.tile(np.linspace(0.5, 0.5 + 0.01 * (W - 1), W, dtype=np.float32), (H, 1))   # 1 cm a pixel
    assert not edge_pixels(ramp, 0.03).any()
    assert edge_pixels(ramp * 2.0, 0.03)[:, 1:-1].all()   # 4 cm across a 3x3 neighbourhood


def test_invalid_pixels_stay_invalid_and_far_neighbours_are_edges():
    z = flat(0.8)
    z[50:60, 50:60] = 0.0          # no data
    z[100:110, 100:110] = np.inf   # too far
    z[150:160, 150:160] = np.nan
    out = add_depth_noise(z, DepthNoiseParams(dropout_fraction=0.0))
    np.testing.assert_array_equal(out[50:60, 50:60], 0.0)
    assert np.all(np.isposinf(out[100:110, 100:110]))
    assert np.all(np.isnan(out[150:160, 150:160]))
    # No-data holes do not spread; an outline against "too far" is lost.
    assert np.all(out[49, 50:60] > 0) and np.all(out[60, 50:60] > 0)
    assert np.all(out[99, 100:110] == 0) and np.all(out[110, 100:110] == 0)
    assert np.all(out[149, 150:160] > 0)
    # Nothing else changed validity.
    untouched = np.ones_like(z, dtype=bool)
    untouched[48:62, 48:62] = untouched[98:112, 98:112] = untouched[148:162, 148:162] = False
    assert np.all(out[untouched] > 0)


def test_dropout_rate():
    for fraction in (0.005, 0.05):
        out = add_depth_noise(flat(1.0), DepthNoiseParams(dropout_fraction=fraction), t=0.4)
        rate = np.mean(out == 0)
        n = W * H
        assert abs(rate - fraction) < 5 * np.sqrt(fraction * (1 - fraction) / n), (fraction, rate)
    assert not np.any(add_depth_noise(flat(1.0), DepthNoiseParams(dropout_fraction=0.0)) == 0)


def test_quantization():
    out = add_depth_noise(flat(0.9), DepthNoiseParams())
    k = out / 0.001
    np.testing.assert_allclose(k, np.round(k), atol=1e-3)
    assert len(np.unique(out)) > 5
    out = add_depth_noise(flat(0.9), DepthNoiseParams(quantum_m=0.005, dropout_fraction=0.0))
    k = out / 0.005
    np.testing.assert_allclose(k, np.round(k), atol=1e-3)
    # No quantization: values are not on any grid.
    out = add_depth_noise(flat(0.9), DepthNoiseParams(quantum_m=0.0, dropout_fraction=0.0))
    assert len(np.unique(out)) > 1000


def test_determinism_and_frame_to_frame_change():
    p = DepthNoiseParams(seed=3)
    z = step()
    a = add_depth_noise(z, p, t=1.0)
    np.testing.assert_array_equal(a, add_depth_noise(z, p, t=1.0))
    np.testing.assert_array_equal(a, add_depth_noise(z, p, t=1.0 + 0.01))   # same frame
    b = add_depth_noise(z, p, t=1.0 + 1 / 30)
    assert np.mean(a != b) > 0.5
    assert np.mean(a != add_depth_noise(z, dataclasses.replace(p, seed=4), t=1.0)) > 0.5
    # The System: same time same image, a cloned Context the same, the next frame different.
    system = DepthNoise(W, H, p)
    img = image(z)
    np.testing.assert_array_equal(run(system, img, t=1.0), a)
    context = system.CreateDefaultContext()
    context.SetTime(2.0)
    system.get_input_port(0).FixValue(context, img)
    first = system.get_output_port(0).Eval(context).data.copy()
    np.testing.assert_array_equal(system.get_output_port(0).Eval(context.Clone()).data, first)
    assert np.mean(run(system, img, t=2.0 + 1 / 30) != run(system, img, t=2.0)) > 0.5


def test_disabled_is_identity():
    z = step()
    z[0:5, 0:5] = np.inf
    z[10:15, 10:15] = 0.0
    z[20, 20] = np.nan
    z += np.float32(0.000123)   # off the quantization grid
    out = run(DepthNoise(W, H, DepthNoiseParams(enabled=False)), image(z))
    np.testing.assert_array_equal(out, z)


def test_wrong_image_size_is_a_clear_error():
    system = DepthNoise(W, H)
    with pytest.raises(ValueError, match=r"expected a 320x240 \(width x height\) ImageDepth32F, got 640x480"):
        run(system, ImageDepth32F(640, 480))


def test_bad_params():
    with pytest.raises(ValueError, match="dropout_fraction"):
        DepthNoise(W, H, DepthNoiseParams(dropout_fraction=1.5))
    with pytest.raises(ValueError, match="base_sigma_m"):
        DepthNoise(W, H, DepthNoiseParams(base_sigma_m=-0.001))
    with pytest.raises(ValueError, match="period_s"):
        DepthNoise(W, H, DepthNoiseParams(period_s=0.0))
    with pytest.raises(ValueError, match="width and height"):
        DepthNoise(0, H)


def test_in_a_diagram():
    builder = DiagramBuilder()
    source = builder.AddSystem(ConstantValueSource(AbstractValue.Make(image(step()))))
    noise = builder.AddNamedSystem("depth_noise", DepthNoise(W, H))
    builder.Connect(source.get_output_port(), noise.GetInputPort("depth_image"))
    builder.ExportOutput(noise.GetOutputPort("depth_image"), "depth_image")
    diagram = builder.Build()
    simulator = Simulator(diagram)
    simulator.AdvanceTo(0.1)
    out = diagram.GetOutputPort("depth_image").Eval(simulator.get_context())
    assert isinstance(out, ImageDepth32F) and (out.width(), out.height()) == (W, H)
    np.testing.assert_array_equal(out.data[:, :, 0], add_depth_noise(step(), DepthNoiseParams(), t=0.1))

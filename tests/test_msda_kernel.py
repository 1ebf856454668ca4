"""The CPU multi-scale deformable attention kernel against the plain-PyTorch reference, and the
announced fallback to the reference when the kernel is disabled or cannot be built."""

from __future__ import annotations

import shutil

import pytest
import torch

from bevcar.network import msda_kernel
from bevcar.network.radar_encoder import conv3d_fast
from bevcar.network.deform_attn import MSDeformAttn, ms_deform_attn_core, ms_deform_attn_reference

SHAPES = [(5, 7), (3, 4), (1, 2)]


def _inputs(dtype: torch.dtype, N: int = 2, Lq: int = 9, M: int = 3, D: int = 4, P: int = 2, seed: int = 0):
    """Random value / locations / weights; locations span [-0.4, 1.4] so many points fall (partly) outside."""
    g = torch.Generator().manual_seed(seed)
    S = sum(h * w for h, w in SHAPES)
    L = len(SHAPES)
    value = torch.randn(N, S, M, D, generator=g, dtype=dtype)
    loc = torch.rand(N, Lq, M, L, P, 2, generator=g, dtype=dtype) * 1.8 - 0.4
    aw = torch.rand(N, Lq, M, L, P, generator=g, dtype=dtype)
    return value, loc, aw


@pytest.fixture
def kernel(monkeypatch: pytest.MonkeyPatch):
    """The compiled kernel (built on first use); skipped only where no C++ compiler exists."""
    if shutil.which("c++") is None and shutil.which("g++") is None:
        pytest.skip("no C++ compiler: the kernel cannot be built here")
    monkeypatch.setenv(msda_kernel.ENV_VAR, "kernel")
    return msda_kernel.get_kernel()


def test_forward_matches_reference_including_out_of_range_points(kernel) -> None:
    value, loc, aw = _inputs(torch.float32)
    assert ((loc < 0) | (loc > 1)).any()
    out = ms_deform_attn_core(value, SHAPES, loc, aw)
    ref = ms_deform_attn_reference(value, SHAPES, loc, aw)
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-5)
    # A point entirely outside every map reads zeros.
    far = torch.full_like(loc, -3.0)
    assert ms_deform_attn_core(value, SHAPES, far, aw).abs().max() == 0


@pytest.mark.parametrize("D", [8, 16, 128])
def test_forward_matches_reference_at_fixed_and_generic_head_widths(kernel, D: int) -> None:
    """The kernel has a compile-time path for D = 8 (tiny) and a generic one (the 448 x 896
    configs' 16, the adapter's 128): both must agree with the reference."""
    value, loc, aw = _inputs(torch.float32, N=1, Lq=5, M=2, D=D, P=3, seed=D)
    out = ms_deform_attn_core(value, SHAPES, loc, aw)
    torch.testing.assert_close(out, ms_deform_attn_reference(value, SHAPES, loc, aw), rtol=1e-5, atol=1e-5)


def test_gradients_match_reference(kernel) -> None:
    value, loc, aw = _inputs(torch.float64, seed=1)
    grad_out = torch.randn(value.shape[0], loc.shape[1], value.shape[2] * value.shape[3], dtype=torch.float64)
    grads = []
    for fn in (ms_deform_attn_core, ms_deform_attn_reference):
        inputs = [t.clone().requires_grad_(True) for t in (value, loc, aw)]
        (fn(inputs[0], SHAPES, inputs[1], inputs[2]) * grad_out).sum().backward()
        grads.append([t.grad for t in inputs])
    for got, want in zip(*grads):
        torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-10)


def test_gradcheck_float64(kernel) -> None:
    value, loc, aw = _inputs(torch.float64, N=1, Lq=3, M=2, D=2, P=2, seed=2)
    inputs = tuple(t.requires_grad_(True) for t in (value, loc, aw))
    assert torch.autograd.gradcheck(lambda v, l, a: ms_deform_attn_core(v, SHAPES, l, a), inputs)


def test_module_forward_backward_same_on_both_paths(kernel, monkeypatch: pytest.MonkeyPatch) -> None:
    torch.manual_seed(0)
    attn = MSDeformAttn(16, 2, 4, 3)
    with torch.no_grad():
        attn.sampling_offsets.weight.normal_(0, 0.5)  # spread the points, some off the maps
    shapes = [(6, 5), (3, 3)]
    q = torch.randn(2, 7, 16)
    x = torch.randn(2, 39, 16)
    ref_pts = torch.rand(2, 7, 2, 2)
    results = []
    for path in ("kernel", "reference"):
        monkeypatch.setenv(msda_kernel.ENV_VAR, path)
        attn.zero_grad()
        out = attn(q, ref_pts, x, shapes)
        out.square().sum().backward()
        results.append((out.detach(), [p.grad.clone() for p in attn.parameters()]))
    torch.testing.assert_close(results[0][0], results[1][0], rtol=1e-5, atol=1e-5)
    for got, want in zip(results[0][1], results[1][1]):
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-4)


def test_reference_mode_is_taken_and_announced_once(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(msda_kernel, "_announced", set())
    monkeypatch.setenv(msda_kernel.ENV_VAR, "reference")
    value, loc, aw = _inputs(torch.float32)
    with pytest.warns(msda_kernel.MSDAFallbackWarning, match="BEVCAR_MSDA=reference") as record:
        out = ms_deform_attn_core(value, SHAPES, loc, aw)
        ms_deform_attn_core(value, SHAPES, loc, aw)
    assert len([w for w in record if issubclass(w.category, msda_kernel.MSDAFallbackWarning)]) == 1
    torch.testing.assert_close(out, ms_deform_attn_reference(value, SHAPES, loc, aw), rtol=0, atol=0)


def test_failed_build_falls_back_with_one_warning_or_raises_when_forced(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(msda_kernel, "_announced", set())
    monkeypatch.setattr(msda_kernel, "_ext", {"ext": None})
    monkeypatch.setattr(msda_kernel, "_build_error", ["RuntimeError: no compiler"])
    monkeypatch.setenv(msda_kernel.ENV_VAR, "auto")
    value, loc, aw = _inputs(torch.float32)
    with pytest.warns(msda_kernel.MSDAFallbackWarning, match="kernel unavailable .*no compiler"):
        out = ms_deform_attn_core(value, SHAPES, loc, aw)
    torch.testing.assert_close(out, ms_deform_attn_reference(value, SHAPES, loc, aw), rtol=0, atol=0)
    monkeypatch.setenv(msda_kernel.ENV_VAR, "kernel")
    with pytest.raises(msda_kernel.MSDAKernelError, match="did not build"):
        ms_deform_attn_core(value, SHAPES, loc, aw)


def test_unknown_mode_is_an_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(msda_kernel.ENV_VAR, "fast")
    with pytest.raises(ValueError, match="not one of auto, kernel, reference"):
        msda_kernel.mode()


@pytest.mark.parametrize(
    ("batch", "depth", "stride", "padding"),
    [(1, 4, (2, 1, 1), (0, 1, 1)), (2, 8, (2, 1, 1), (1, 1, 1)), (1, 4, (1, 1, 1), (0, 1, 1)), (2, 2, (1, 1, 1), (1, 1, 1))],
)
def test_radar_conv3d_on_onednn_matches_the_module_forward_and_backward(
    batch: int, depth: int, stride: tuple[int, int, int], padding: tuple[int, int, int]
) -> None:
    """The radar 3-D convolutions are forced onto oneDNN on the CPU (PyTorch's size rule sends
    the thin tiny maps to slow_conv3d), their backward through the depth-stacked 2-D form:
    values and gradients must equal the module's own path, for the strides and paddings of the
    radar encoder's three convolutions (depth padding included)."""
    torch.manual_seed(0)
    conv = torch.nn.Conv3d(6, 5, 3, stride=stride, padding=padding)
    x = torch.randn(batch, 6, depth, 9, 7)
    grads = []
    for fn in (conv, lambda t: conv3d_fast(conv, t)):
        conv.zero_grad()
        xi = x.clone().requires_grad_(True)
        out = fn(xi)
        (out * torch.linspace(-1, 1, out.numel()).view(out.shape)).sum().backward()
        grads.append((out.detach().contiguous(), xi.grad.contiguous(), conv.weight.grad.clone(), conv.bias.grad.clone()))
    assert grads[0][0].shape == (batch, 5, (depth + 2 * padding[0] - 3) // stride[0] + 1, 9, 7)
    for got, want in zip(grads[1], grads[0]):
        # atol: the bias gradient sums ~1000 terms of either sign to near 0 (float rounding ~3e-5)
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-4)

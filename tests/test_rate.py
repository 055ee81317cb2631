"""The basis quantizer's encoder-only rate tools (codec.basis.RateTools): prediction-order
dead-zone quantization of the fields and per-component D + lambda R field steps."""

from __future__ import annotations

import numpy as np
import pytest

from codec.basis import RATE_TOOLS, STEP_GRID, fit_basis, quantize_basis, rd_fit
from codec.coder import decode, encode
from codec.lifting import Decomposition
from codec.metrics import kg_error
from codec.prediction import dpcm_quantize, to_residuals
from codec.sample import sample_animation
from codec.stencils import build_stencils


@pytest.fixture(scope="module")
def anim():
    return sample_animation(frames=32, rings=24, segments=16)


@pytest.fixture(scope="module")
def st(anim):
    return build_stencils(anim.faces, anim.vertices)


def test_dpcm_without_dead_zone_is_plain_rounding(anim, st):
    x = np.random.default_rng(1).normal(0, 20, (anim.vertices, 4))[st.order]
    got = dpcm_quantize(x, st, np.zeros(4, np.int64), 0.0)
    assert np.array_equal(got, np.round(x).astype(np.int64))


def test_dpcm_dead_zone_shrinks_residuals_within_its_error_bound(anim, st):
    base = np.linspace(0, 30, anim.vertices)[:, None] * np.ones((1, 3))
    x = (base + np.random.default_rng(2).normal(0, 0.6, base.shape))[st.order]
    plain = dpcm_quantize(x, st, np.zeros(3, np.int64), 0.0)
    dz = dpcm_quantize(x, st, np.zeros(3, np.int64), 0.3)
    assert np.abs(dz - x).max() <= 0.8 + 1e-9  # 1/2 + dead zone
    r_plain = to_residuals(plain, st)
    r_dz = to_residuals(dz, st)
    assert np.count_nonzero(r_dz) < 0.8 * np.count_nonzero(r_plain)


def _fit(anim):
    t = anim.frames
    like = Decomposition(np.zeros(0), [], t, "4,2", 3)
    return fit_basis(anim.positions.astype(np.float64), like, 20)


def test_rd_fit_keeps_the_basis_and_picks_grid_multipliers(anim, st):
    fit = _fit(anim)
    step = float(fit.scales[0]) / 200
    with RATE_TOOLS.using(rd_steps=True):
        scaled = rd_fit(fit, step, st)
    mult = fit.scales / scaled.scales
    assert np.all(np.isin(np.round(mult, 6), np.round(STEP_GRID, 6)))
    # the fields and their coefficients change by inverse factors: the same motion
    assert np.allclose(scaled.fields * mult[:, None], fit.fields)
    gains = [1.0] * 4
    q = quantize_basis(scaled, gains, step * 1e-3, stencils=st)
    rec = sum(b.sum() for b in q.bands())
    ref = sum(b.sum() for b in quantize_basis(fit, gains, step * 1e-3).bands())
    assert abs(rec - ref) <= 1e-5 * max(abs(ref), 1.0)
    assert rd_fit(fit, step, st) is fit  # off by default


def test_rate_tools_off_restores_and_names_unknown():
    with RATE_TOOLS.using(dpcm=True):
        assert RATE_TOOLS.dpcm
        with RATE_TOOLS.off("dpcm"):
            assert not RATE_TOOLS.dpcm
        assert RATE_TOOLS.dpcm
    assert not RATE_TOOLS.dpcm
    with pytest.raises(ValueError, match="unknown rate tool"), RATE_TOOLS.off("nope"):
        pass


def test_tools_meet_the_target_and_shrink_the_basis_stream(anim):
    sizes = {}
    for off in (None, "all"):
        if off is None:
            with RATE_TOOLS.using(dpcm=True, rd_steps=True):
                data = encode(anim, kg=0.1)
        else:
            data = encode(anim, kg=0.1)
        assert kg_error(anim.positions, decode(data).positions) <= 0.1
        sizes[off] = len(data)
    assert sizes[None] < sizes["all"]

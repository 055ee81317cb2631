"""Model-based bit allocation: the Lagrangian choice is optimal on the model's own curves."""

from __future__ import annotations

import numpy as np
import pytest

from codec.allocation import (
    BandPlan,
    RateDistortionModel,
    representations,
    temporal_residuals,
    temporal_unresiduals,
)
from codec.format import BandMode
from codec.lifting import lift, synthesis_gains
from codec.stencils import build_stencils
from tests.conftest import grid_animation, tube

LAMBDAS = [1e-9, 1e-7, 1e-5, 1e-3]


def _model(anim, levels: int = 3, allow_basis: bool = True) -> RateDistortionModel:
    pos = anim.positions.astype(np.float64)
    dec = lift(pos, "4,2", levels)
    lf_gain, detail_gains = synthesis_gains(anim.frames, "4,2", dec.levels)
    st = build_stencils(anim.faces, anim.vertices)
    return RateDistortionModel(
        [dec.lf, *dec.details], [lf_gain, *detail_gains], st, allow_basis=allow_basis
    )


@pytest.fixture(scope="module", params=["tube", "grid"])
def model(request) -> RateDistortionModel:
    if request.param == "tube":
        return _model(tube(20, rings=6, segments=10))
    return _model(grid_animation(8, 9, frames=13, isolated=2), levels=2)


def _indices(m: RateDistortionModel, b: int, plan: BandPlan) -> tuple[int, np.ndarray]:
    """(representation index, grid index per coordinate) of a plan."""
    ri = next(i for i, r in enumerate(m.reprs[b]) if r is plan.representation)
    g = np.array([int(np.argmin(np.abs(np.log(m.grid / s)))) for s in plan.steps])
    np.testing.assert_allclose(m.grid[g], plan.steps, rtol=1e-12)
    return ri, g


def _cost(m: RateDistortionModel, lam: float, choice: list[tuple[int, np.ndarray]]) -> float:
    total = 0.0
    for b, (ri, g) in enumerate(choice):
        c = np.arange(3)
        total += float((m.dist[b][ri, c, g] + lam * m.rate[b][ri, c, g]).sum())
    return total


@pytest.mark.parametrize("lam", LAMBDAS)
def test_solution_beats_every_single_step_perturbation(model, lam):
    plans, bits, dist = model.solve(lam)
    assert len(plans) == len(model.bands)
    choice = [_indices(model, b, p) for b, p in enumerate(plans)]
    best = _cost(model, lam, choice)
    # the returned totals are the model's own numbers for this choice
    rate = sum(float(model.rate[b][ri, np.arange(3), g].sum()) for b, (ri, g) in enumerate(choice))
    assert bits == pytest.approx(rate)
    assert best == pytest.approx(dist + lam * bits)
    n_grid = len(model.grid)
    for b, (ri, g) in enumerate(choice):
        for c in range(3):
            for delta in (-3, -2, -1, 1, 2, 3):
                gg = g.copy()
                gg[c] = g[c] + delta
                if not 0 <= gg[c] < n_grid:
                    continue
                other = list(choice)
                other[b] = (ri, gg)
                assert _cost(model, lam, other) >= best - 1e-9 * abs(best)
        for rj in range(len(model.reprs[b])):  # any other representation, at any steps
            own = np.argmin(model.dist[b][rj] + lam * model.rate[b][rj], axis=1)
            other = list(choice)
            other[b] = (rj, own)
            assert _cost(model, lam, other) >= best - 1e-9 * abs(best)


def test_solution_beats_random_perturbations(model):
    rng = np.random.default_rng(0)
    n_grid = len(model.grid)
    for lam in LAMBDAS:
        plans, _, _ = model.solve(lam)
        choice = [_indices(model, b, p) for b, p in enumerate(plans)]
        best = _cost(model, lam, choice)
        for _ in range(50):
            other = []
            for b, (ri, g) in enumerate(choice):
                rj = int(rng.integers(len(model.reprs[b]))) if rng.random() < 0.3 else ri
                gg = np.clip(g + rng.integers(-4, 5, size=3), 0, n_grid - 1)
                other.append((rj, gg))
            assert _cost(model, lam, other) >= best - 1e-9 * abs(best)


def test_lambda_trades_rate_for_distortion(model):
    results = [model.solve(lam)[1:] for lam in np.logspace(-12, 0, 13)]
    bits = [r[0] for r in results]
    dist = [r[1] for r in results]
    assert all(b1 <= b0 * (1 + 1e-12) for b0, b1 in zip(bits, bits[1:], strict=False))
    assert all(d1 >= d0 * (1 - 1e-12) for d0, d1 in zip(dist, dist[1:], strict=False))
    assert bits[0] > 10 * bits[-1]


def test_lambda_for_distortion_meets_the_target(model):
    _, _, d_mid = model.solve(1e-6)
    lam = model.lambda_for_distortion(d_mid)
    _, _, dist = model.solve(lam)
    assert dist <= d_mid * (1 + 1e-9)
    _, _, looser = model.solve(lam * 1.01)
    assert looser >= dist


def test_lambda_for_bits_lands_near_the_target(model):
    _, target, _ = model.solve(1e-6)
    lam = model.lambda_for_bits(target)
    _, bits, _ = model.solve(lam)
    assert bits == pytest.approx(target, rel=0.1)


def test_iid_model_has_no_basis_representation():
    m = _model(tube(12, rings=4, segments=6), allow_basis=False)
    assert all(r.mode != BandMode.BASIS for reps in m.reprs for r in reps)
    assert any(r.mode == BandMode.BASIS for reps in _model(tube(12, 4, 6)).reprs for r in reps)


def test_representations_describe_the_band():
    rng = np.random.default_rng(1)
    band = rng.normal(size=(6, 15, 3))
    reps = representations(band, is_lf=True)
    assert [(r.mode, r.temporal) for r in reps] == [
        (BandMode.FRAMES, 0),
        (BandMode.FRAMES, 1),
        (BandMode.FRAMES, 2),
        (BandMode.BASIS, 0),
    ]
    basis_rep = reps[-1]
    basis = basis_rep.basis.astype(np.float64)
    assert basis.shape == (6, 6)
    recon = (basis @ basis_rep.fields.reshape(6, -1)).reshape(band.shape)
    np.testing.assert_allclose(recon, band, atol=1e-5)
    # fields come in decreasing energy order (a KLT)
    energy = (basis_rep.fields**2).sum(axis=(1, 2))
    assert np.all(np.diff(energy) <= 1e-9)
    assert [r.mode for r in representations(band[:2], is_lf=False)] == [BandMode.FRAMES]


@pytest.mark.parametrize("order", [0, 1, 2])
@pytest.mark.parametrize("length", [1, 2, 3, 9])
def test_temporal_prediction_round_trip(order, length):
    x = np.random.default_rng(order * 10 + length).integers(-(2**38), 2**38, size=(length, 4, 3))
    r = temporal_residuals(x, order)
    np.testing.assert_array_equal(temporal_unresiduals(r, order), x)


def test_temporal_prediction_removes_linear_motion():
    t = np.arange(8)[:, None, None]
    x = (5 + 3 * t) * np.ones((1, 4, 3), dtype=np.int64)
    r2 = temporal_residuals(x, 2)
    assert np.all(r2[2:] == 0) and np.all(r2[1] == 3)
    r1 = temporal_residuals(x, 1)
    assert np.all(r1[1:] == 3)

"""Spatial prediction of quantized coefficients: stencil structure and exact integer inversion."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import sparse

from codec.animation import Faces
from codec.prediction import float_residuals, from_residuals, to_residuals
from codec.stencils import Stencils, build_stencils
from tests.conftest import (
    disconnected_animation,
    grid_animation,
    polygon_animation,
    regular_grid,
    run_isolated,
    tube,
)


def _meshes() -> dict[str, tuple[Faces, int, bool]]:
    g = grid_animation(7, 9, frames=1, isolated=2)
    p = polygon_animation(frames=1)
    d = disconnected_animation(frames=1)
    t = tube(1, rings=5, segments=7)
    return {
        "grid": (regular_grid(8, 6), 48, True),
        "grid-polygons-isolated": (g.faces, g.vertices, True),
        "polygons": (p.faces, p.vertices, True),
        "two-components": (d.faces, d.vertices, True),
        "tube": (t.faces, t.vertices, True),
        "single-triangle+isolated": (Faces.from_lists([[2, 0, 1]]), 6, True),
        "no-faces": (Faces.from_lists([]), 5, True),
        "degenerate-nonmanifold": (
            Faces.from_lists([[0, 1, 1, 2], [0, 1, 2], [1, 0, 3], [0, 1, 4], [2, 2, 2], [4, 5, 6]]),
            8,
            True,
        ),
        "tube-iid": (t.faces, t.vertices, False),
    }


MESHES = _meshes()


@pytest.fixture(scope="module", params=sorted(MESHES))
def stencils(request) -> tuple[str, Faces, int, Stencils]:
    faces, n, spatial = MESHES[request.param]
    return request.param, faces, n, build_stencils(faces, n, spatial=spatial)


def _spatial(name: str) -> bool:
    return MESHES[name][2]


def _layer_of_rows(s: Stencils) -> np.ndarray:
    return np.repeat(np.arange(s.layers), np.diff(s.layer_start))


def _components(faces: Faces, n: int) -> int:
    if faces.count == 0:
        return n
    tri = faces.triangulate()
    e = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    adj = sparse.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    return int(sparse.csgraph.connected_components(adj, directed=False)[0])


# ------------------------------------------------------------------------------ structure


def test_stencil_arrays_are_consistent(stencils):
    name, _, n, s = stencils
    assert s.vertices == n
    np.testing.assert_array_equal(np.sort(s.order), np.arange(n))
    np.testing.assert_array_equal(s.rank[s.order], np.arange(n))
    assert s.layer_start[0] == 0 and s.layer_start[-1] == n
    assert np.all(np.diff(s.layer_start) >= 0)
    assert s.term_ptr[0] == 0 and s.term_ptr[-1] == len(s.term_row) == len(s.term_weight)
    assert np.all(np.diff(s.term_ptr) >= 0)
    assert set(np.unique(s.term_weight).tolist()) <= {-1, 1}
    # each prediction contributes weights summing to 1 (a + b - c, or one neighbour)
    csum = np.concatenate([[0], np.cumsum(s.term_weight)])
    per_row = csum[s.term_ptr[1:]] - csum[s.term_ptr[:-1]]
    np.testing.assert_array_equal(per_row, s.divisor)
    assert np.all((s.divisor == 0) == (np.diff(s.term_ptr) == 0)), name


def test_every_term_points_to_an_earlier_layer(stencils):
    name, _, _, s = stencils
    layer = _layer_of_rows(s)
    row_of_term = np.repeat(np.arange(s.vertices), np.diff(s.term_ptr))
    assert np.all(layer[s.term_row] < layer[row_of_term]), name


def test_one_unpredicted_seed_per_component(stencils):
    name, faces, n, s = stencils
    if not _spatial(name):
        assert not s.divisor.any() and len(s.term_row) == 0  # no prediction at all
        return
    assert int((s.divisor == 0).sum()) == _components(faces, n), name


def test_stencils_are_deterministic(stencils):
    name, faces, n, s = stencils
    again = build_stencils(
        Faces(faces.indices.copy(), faces.sizes.copy()), n, spatial=_spatial(name)
    )
    for field in ("order", "rank", "layer_start", "term_ptr", "term_row", "term_weight", "divisor"):
        np.testing.assert_array_equal(getattr(again, field), getattr(s, field), err_msg=field)


# ------------------------------------------------------------------------------ residuals


@pytest.mark.parametrize("magnitude", [3, 1000, 1 << 40])
@pytest.mark.parametrize("columns", [3, 12])
def test_residual_round_trip_random_integers(stencils, magnitude, columns):
    _, _, n, s = stencils
    rng = np.random.default_rng(magnitude + columns)
    rows = rng.integers(-magnitude, magnitude + 1, size=(n, columns), dtype=np.int64)
    res = to_residuals(rows, s)
    assert res.dtype == np.int64 and res.shape == rows.shape
    np.testing.assert_array_equal(from_residuals(res, s), rows)


def test_zero_columns_round_trip(stencils):
    _, _, n, s = stencils
    rows = np.zeros((n, 0), dtype=np.int64)
    assert from_residuals(to_residuals(rows, s), s).shape == (n, 0)


def test_iid_residuals_are_the_values():
    t = tube(1, rings=4, segments=5)
    s = build_stencils(t.faces, t.vertices, spatial=False)
    rows = np.arange(t.vertices * 3, dtype=np.int64).reshape(-1, 3) - 40
    np.testing.assert_array_equal(to_residuals(rows, s), rows)


def test_constant_field_leaves_only_the_seeds(stencils):
    name, _, n, s = stencils
    rows = np.full((n, 3), 37, dtype=np.int64)
    res = to_residuals(rows, s)
    unpredicted = s.divisor == 0
    assert np.all(res[~unpredicted] == 0), name
    assert np.all(res[unpredicted] == 37)


def test_parallelogram_rule_is_exact_on_an_affine_grid_field():
    nx, ny = 8, 6
    s = build_stencils(regular_grid(nx, ny), nx * ny)
    i, j = np.divmod(np.arange(nx * ny), ny)
    field = np.stack([3 * i - 2 * j + 5, 7 * j, -i], axis=1).astype(np.int64)[s.order]
    res = to_residuals(field, s)
    has_parallelogram = np.array(
        [np.any(s.term_weight[s.term_ptr[r] : s.term_ptr[r + 1]] < 0) for r in range(nx * ny)]
    )
    assert has_parallelogram.mean() > 0.5  # most vertices of a grid get a parallelogram
    assert np.all(res[has_parallelogram] == 0)
    # the neighbour-mean fallback is still far better than no prediction
    assert np.abs(res).sum() < 0.2 * np.abs(field).sum()


def test_float_residuals_match_integer_ones_up_to_rounding(stencils):
    _, _, n, s = stencils
    rows = np.random.default_rng(2).integers(-500, 500, size=(n, 6), dtype=np.int64)
    diff = float_residuals(rows, s) - to_residuals(rows, s)
    assert np.all(np.abs(diff) <= 0.5 + 1e-9)


@st.composite
def _random_mesh(draw):
    n = draw(st.integers(1, 30))
    n_faces = draw(st.integers(0, 25))
    faces = [
        draw(st.lists(st.integers(0, n - 1), min_size=3, max_size=6)) for _ in range(n_faces)
    ]
    return Faces.from_lists(faces), n


@settings(max_examples=80, deadline=None)
@given(mesh=_random_mesh(), seed=st.integers(0, 2**32 - 1), spatial=st.booleans())
def test_round_trip_on_random_meshes(mesh, seed, spatial):
    faces, n = mesh
    s = build_stencils(faces, n, spatial=spatial)
    layer = _layer_of_rows(s)
    row_of_term = np.repeat(np.arange(n), np.diff(s.term_ptr))
    assert np.all(layer[s.term_row] < layer[row_of_term])
    rows = np.random.default_rng(seed).integers(-(2**40), 2**40, size=(n, 3), dtype=np.int64)
    np.testing.assert_array_equal(from_residuals(to_residuals(rows, s), s), rows)


def test_many_components_build_in_linear_time():
    tris = np.arange(12_000).reshape(-1, 3)
    faces = Faces.from_triangles(tris)
    res = run_isolated(lambda: build_stencils(faces, 12_000).layers, timeout=2.0)
    assert res.kind == "returned", res.message

"""Context-adaptive range coding of prediction residuals: exact round trips, escapes, and the
decoder's behaviour on garbage (FormatError or an array, never a crash)."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from codec.animation import Faces
from codec.entropy import (
    ACTIVITY_CLASSES,
    MAX_ESCAPE,
    MAX_SYMBOL,
    coded_bits,
    decode_chunks,
    decode_residuals,
    encode_chunks,
    encode_residuals,
    initial_counts,
    parent_activity,
    probability_tables,
)
from codec.errors import FormatError
from codec.stencils import build_stencils
from tests.conftest import grid_animation, polygon_animation, tube

_T = tube(1, rings=10, segments=12)
_G = grid_animation(7, 8, frames=1, isolated=2)
_P = polygon_animation(frames=1)
STENCILS = {
    "tube": build_stencils(_T.faces, _T.vertices),
    "tube-iid": build_stencils(_T.faces, _T.vertices, spatial=False),
    "grid-isolated": build_stencils(_G.faces, _G.vertices),
    "polygons": build_stencils(_P.faces, _P.vertices),
    "no-faces": build_stencils(Faces.from_lists([]), 7),
    "one-vertex": build_stencils(Faces.from_lists([]), 1),
}


@pytest.fixture(params=sorted(STENCILS))
def stencil(request):
    return request.param, STENCILS[request.param]


def _round_trip(res: np.ndarray, s, activity=None) -> bytes:
    payload = encode_residuals(res, s, activity)
    out = decode_residuals(payload, s, res.shape[1], activity)
    assert out.dtype == np.int64
    np.testing.assert_array_equal(out, res)
    return payload


@pytest.mark.parametrize("scale", [0.3, 2.0, 15.0, 300.0])
@pytest.mark.parametrize("columns", [3, 9])
def test_round_trip_laplacian(stencil, scale, columns):
    _, s = stencil
    rng = np.random.default_rng(int(scale * 10) + columns)
    res = np.rint(rng.laplace(scale=scale, size=(s.vertices, columns))).astype(np.int64)
    _round_trip(res, s)


def test_round_trip_huge_escapes(stencil):
    _, s = stencil
    rng = np.random.default_rng(1)
    res = rng.integers(-3, 4, size=(s.vertices, 6)).astype(np.int64)
    specials = [
        2**39,
        -(2**39),
        MAX_ESCAPE,
        -MAX_ESCAPE,
        MAX_SYMBOL,
        -MAX_SYMBOL,
        MAX_SYMBOL + 1,
        -MAX_SYMBOL - 1,
        2**32,
        -(2**32) - 1,
    ]
    flat = res.reshape(-1)
    at = rng.choice(flat.size, size=min(flat.size, len(specials)), replace=False)
    flat[at] = specials[: len(at)]
    _round_trip(res, s)


def test_round_trip_all_escapes(stencil):
    _, s = stencil
    res = np.full((s.vertices, 3), -(2**39), dtype=np.int64)
    res[::2] = 2**39 - 1
    _round_trip(res, s)


def test_all_zero_block_is_tiny(stencil):
    name, s = stencil
    res = np.zeros((s.vertices, 6), dtype=np.int64)
    payload = _round_trip(res, s)
    if s.layers > 1:  # single-layer stencils: see test_iid_layer_adapts below
        assert len(payload) * 8 <= 0.25 * res.size + 96, (name, len(payload))


def test_zero_columns(stencil):
    _, s = stencil
    _round_trip(np.zeros((s.vertices, 0), dtype=np.int64), s)


def test_round_trip_with_parent_activity(stencil):
    _, s = stencil
    rng = np.random.default_rng(5)
    previous = np.rint(rng.laplace(scale=4, size=(s.vertices, 6))).astype(np.int64)
    act = parent_activity(previous, s.vertices)
    assert act.shape == (s.vertices, 3)
    assert act.min() >= 0 and act.max() < ACTIVITY_CLASSES
    res = np.rint(rng.laplace(scale=3, size=(s.vertices, 6))).astype(np.int64)
    payload = encode_residuals(res, s, act)
    np.testing.assert_array_equal(decode_residuals(payload, s, 6, act), res)


def test_parent_activity_without_parent_is_zero():
    np.testing.assert_array_equal(parent_activity(None, 4), np.zeros((4, 3), np.int64))


def test_smaller_residuals_code_smaller():
    s = STENCILS["tube"]
    rng = np.random.default_rng(3)
    base = rng.laplace(size=(s.vertices, 6))
    sizes = [len(encode_residuals(np.rint(base * k).astype(np.int64), s)) for k in (1, 4, 16)]
    assert sizes[0] < sizes[1] < sizes[2]


def test_coded_size_near_empirical_entropy():
    """With many layers the adaptive models get within ~30 % of the order-0 entropy."""
    s = STENCILS["tube"]
    res = np.rint(np.random.default_rng(8).laplace(scale=3, size=(s.vertices, 9))).astype(np.int64)
    _, counts = np.unique(res, return_counts=True)
    p = counts / counts.sum()
    entropy_bits = -(counts * np.log2(p)).sum()
    assert len(encode_residuals(res, s)) * 8 < 1.3 * entropy_bits + 64


def test_iid_layer_adapts():
    s = STENCILS["tube-iid"]
    res = np.zeros((s.vertices, 6), dtype=np.int64)
    assert len(encode_residuals(res, s)) * 8 <= 0.5 * res.size + 96


def test_encoder_refuses_what_the_decoder_rejects():
    s = STENCILS["tube"]
    res = np.zeros((s.vertices, 3), dtype=np.int64)
    res[5, 1] = MAX_ESCAPE + 1
    try:
        payload = encode_residuals(res, s)
    except ValueError:
        return
    np.testing.assert_array_equal(decode_residuals(payload, s, 3), res)


@pytest.mark.parametrize("scale", [0.2, 3.0, 60.0])
def test_coded_bits_predicts_the_coded_size(scale):
    """The size estimate the encoder's searches use is within a few words of the real size."""
    s = STENCILS["tube"]
    rng = np.random.default_rng(int(scale * 7))
    chunks = [
        np.rint(rng.laplace(scale=scale * f, size=(s.vertices, 3 * k))).astype(np.int64)
        for f, k in ((1.0, 4), (0.3, 2), (2.0, 1))
    ]
    real = np.array([8 * len(p) for p in encode_chunks(chunks, s)])
    est = coded_bits(chunks, s)
    assert np.all(np.abs(est - real) <= 0.01 * real + 96), (est, real)


def test_multi_chunk_round_trip_with_parent_activity():
    s = STENCILS["grid-isolated"]
    rng = np.random.default_rng(5)
    chunks = [
        np.rint(rng.laplace(scale=f, size=(s.vertices, 3 * k))).astype(np.int64)
        for f, k in ((4.0, 2), (1.0, 0), (30.0, 3), (0.5, 1))
    ]
    payloads = encode_chunks(chunks, s)
    out = decode_chunks(payloads, s, [c.shape[1] for c in chunks])
    for a, b in zip(out, chunks, strict=True):
        np.testing.assert_array_equal(a, b)


def _reference_tables(counts: np.ndarray) -> np.ndarray:
    """docs/format.md 6.5's integer probabilities, written out with numpy: q - 1."""
    width = counts.shape[1]
    free = (1 << 24) - width
    q = 1 + (counts * free) // counts.sum(axis=1, keepdims=True)
    top = np.argmax(counts, axis=1)
    q[np.arange(len(q)), top] += (1 << 24) - q.sum(axis=1)
    return q - 1


def test_kernel_tables_match_probability_tables():
    """The compiled coder's tables are exactly the documented arithmetic, for the priors and
    for adapted counts."""
    rng = np.random.default_rng(2)
    counts = np.concatenate([initial_counts(1), rng.integers(1, 1 << 30, size=(20, 42))])
    np.testing.assert_array_equal(probability_tables(counts), _reference_tables(counts))


def test_probability_tables_are_exact():
    counts = np.array([[1, 1, 1, 5], [100, 0, 3, 1], [7, 7, 7, 7]], dtype=np.int64)
    q = probability_tables(counts) + 1
    assert np.all(q >= 1)
    np.testing.assert_array_equal(q.sum(axis=1), [1 << 24] * 3)
    assert q[0, 3] > q[0, 0] and q[1, 0] > q[1, 2] > q[1, 1]


# ------------------------------------------------------------------------------ bad payloads


def test_malformed_framing_rejected():
    s = STENCILS["tube"]
    res = np.rint(np.random.default_rng(0).laplace(scale=40, size=(s.vertices, 3))).astype(np.int64)
    good = encode_residuals(res, s)
    (n_words,) = struct.unpack_from("<I", good)
    assert len(good) > 8 + 4 * n_words  # there are escapes
    cases = {
        "empty": b"",
        "3 bytes": good[:3],
        "word count too big": struct.pack("<I", n_words + 1000) + good[4:],
        "escape length short": good[: 4 + 4 * n_words]
        + struct.pack("<I", 0)
        + good[8 + 4 * n_words :],
        "escape bytes missing": good[:-1],
        "extra escape byte": good[: 4 + 4 * n_words]
        + struct.pack("<I", len(good) - 8 - 4 * n_words + 1)
        + good[8 + 4 * n_words :]
        + b"\x00",
    }
    for name, payload in cases.items():
        with pytest.raises(FormatError):
            decode_residuals(payload, s, 3, where=name)


@settings(max_examples=150, deadline=None)
@given(
    which=st.sampled_from(sorted(STENCILS)),
    columns=st.integers(0, 9),
    words=st.lists(st.integers(0, 2**32 - 1), max_size=40),
    escapes=st.binary(max_size=40),
    raw=st.booleans(),
    junk=st.binary(max_size=200),
)
def test_garbage_gives_format_error_or_an_array(which, columns, words, escapes, raw, junk):
    s = STENCILS[which]
    if raw:
        payload = junk
    else:  # well framed: the range decoder and the escape reader see the garbage
        payload = (
            struct.pack("<I", len(words))
            + np.array(words, dtype="<u4").tobytes()
            + struct.pack("<I", len(escapes))
            + escapes
        )
    try:
        out = decode_residuals(payload, s, columns)
    except FormatError:
        return
    assert out.shape == (s.vertices, columns) and out.dtype == np.int64
    assert np.all(np.abs(out) <= MAX_ESCAPE)

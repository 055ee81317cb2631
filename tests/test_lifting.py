"""Tests of the temporal lifting wavelet (codec/lifting.py)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from codec.format import SCHEME_NAMES, Scheme
from codec.lifting import (
    Decomposition,
    effective_levels,
    lift,
    parse_scheme,
    subband_lengths,
    synthesis_gains,
    unlift,
)
from tests.conftest import DATA_DIR

SCHEMES = list(Scheme)
LENGTHS = [1, 2, 3, 15, 16, 17, 100]
DATA = DATA_DIR  # the real sequences (tests.conftest.real_data_dir)

# Filters exactly as the brief / paper states them, written independently of the module.
REF_PREDICT = {
    Scheme.S20: [1 / 2],
    Scheme.S22: [1 / 2],
    Scheme.S42: [9 / 16, -1 / 16],
    Scheme.S62: [150 / 256, -25 / 256, 3 / 256],
}
REF_UPDATE = {Scheme.S20: 0.0, Scheme.S22: 1 / 4, Scheme.S42: 1 / 4, Scheme.S62: 1 / 4}


def _signal(frames: int, shape: tuple[int, ...] = (5, 3), seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return 10.0 + rng.normal(size=(frames, *shape))


def _ref_level(x: np.ndarray, scheme: Scheme) -> tuple[np.ndarray, np.ndarray]:
    """One lifting level on the whole-sample symmetric extension of x, by direct formulas."""
    n = len(x)
    w = REF_PREDICT[scheme]
    pad = 2 * len(w) + 2
    xp = np.pad(x, [(pad, pad)] + [(0, 0)] * (x.ndim - 1), mode="reflect")
    q = np.arange(1, len(xp) - 1)  # positions in xp where every tap below exists
    q = q[(q >= 2 * len(w)) & (q < len(xp) - 2 * len(w))]
    pred = sum(wk * (xp[q - (2 * k - 1)] + xp[q + (2 * k - 1)]) for k, wk in enumerate(w, 1))
    dfull = np.full(xp.shape, np.nan)
    dfull[q] = xp[q] - pred  # detail of every (extended) sample, read only at odd positions
    odd = pad + np.arange(1, n, 2)
    even = pad + np.arange(0, n, 2)
    s = xp[even] + REF_UPDATE[scheme] * (dfull[even - 1] + dfull[even + 1])
    return s, dfull[odd]


# --- parse_scheme -------------------------------------------------------------------------


@pytest.mark.parametrize("scheme", SCHEMES)
def test_parse_scheme_accepts_every_spelling(scheme: Scheme) -> None:
    name = SCHEME_NAMES[scheme]
    n, m = (int(v) for v in name.split(","))
    for spelling in (scheme, name, f"[{name}]", f"({n}, {m})", f" {n} ,{m} ", (n, m), [n, m]):
        assert parse_scheme(spelling) is scheme


@pytest.mark.parametrize("bad", ["3,2", "4-2", "", "4,2,1", "S42", (4,), (4, 2, 1), (True, 0), 3])
def test_parse_scheme_rejects_with_clear_message(bad: object) -> None:
    with pytest.raises(ValueError) as err:
        parse_scheme(bad)  # type: ignore[arg-type]
    msg = str(err.value)
    assert repr(bad) in msg
    for name in SCHEME_NAMES.values():
        assert f"'{name}'" in msg


# --- level bookkeeping --------------------------------------------------------------------


@pytest.mark.parametrize("frames", range(1, 70))
def test_effective_levels_is_halvings_until_one_sample(frames: int) -> None:
    n, halvings = frames, 0
    while n > 1:
        n, halvings = (n + 1) // 2, halvings + 1
    assert effective_levels(frames, 100) == halvings
    assert effective_levels(frames, 1) == min(1, halvings)
    assert effective_levels(frames, 0) == 0
    lf_len, det = subband_lengths(frames, 100)
    assert lf_len == 1 and len(det) == halvings
    assert lf_len + sum(det) == frames
    if det:
        assert det[-1] == frames // 2


def test_effective_levels_rejects_bad_arguments() -> None:
    with pytest.raises(ValueError, match="frames"):
        effective_levels(0, 2)
    with pytest.raises(ValueError, match="levels"):
        effective_levels(10, -1)


# --- perfect reconstruction ---------------------------------------------------------------


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("frames", LENGTHS)
@pytest.mark.parametrize("scheme", SCHEMES)
def test_perfect_reconstruction_sweep(scheme: Scheme, frames: int, dtype: type) -> None:
    x: np.ndarray = _signal(frames, seed=frames).astype(dtype)
    for levels in range(7):
        dec = lift(x, scheme, levels)
        lev = effective_levels(frames, levels)
        assert dec.levels == lev and dec.frames == frames and dec.scheme is scheme
        lf_len, det_lens = subband_lengths(frames, levels)
        assert dec.lf.shape == (lf_len, 5, 3) and dec.lf.dtype == np.float64
        assert lf_len == -(-frames // 2**lev)
        assert [d.shape[0] for d in dec.details] == det_lens
        if lev:
            assert det_lens[-1] == frames // 2
        y = unlift(dec)
        assert y.shape == x.shape and y.dtype == np.float64
        err = np.abs(y - x.astype(np.float64)).max()
        assert err <= 1e-12 * np.abs(x).max(), (levels, err)


@settings(max_examples=60, deadline=None)
@given(
    frames=st.integers(1, 300),
    levels=st.integers(0, 10),
    scheme=st.sampled_from(SCHEMES),
    seed=st.integers(0, 2**16),
)
def test_perfect_reconstruction_random(frames: int, levels: int, scheme: Scheme, seed: int) -> None:
    x = _signal(frames, (2,), seed) * 1e3
    y = unlift(lift(x, scheme, levels))
    assert np.abs(y - x).max() <= 1e-12 * np.abs(x).max()


def test_lift_does_not_modify_input_and_lf_is_a_copy_at_zero_levels() -> None:
    x = _signal(9)
    before = x.copy()
    dec = lift(x, "4,2", 0)
    dec.lf[:] = 0.0
    unlift(lift(x, "6,2", 3))
    np.testing.assert_array_equal(x, before)


# --- the transform is the one specified ---------------------------------------------------


@pytest.mark.parametrize("scheme", SCHEMES)
def test_lift_matches_direct_formulas_on_the_symmetric_extension(scheme: Scheme) -> None:
    for frames in range(2, 41):
        x = _signal(frames, (3,), seed=frames)
        dec = lift(x, scheme, 10)
        s, expected = x, []
        for _ in range(dec.levels):
            s, d = _ref_level(s, scheme)
            expected.append(d)
        np.testing.assert_allclose(dec.lf, s, rtol=0, atol=1e-12)
        for got, want in zip(dec.details, expected[::-1], strict=True):
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)


def test_trailing_axes_are_independent() -> None:
    x = _signal(23, (4, 3), seed=1)
    dec = lift(x, "6,2", 3)
    for v, c in [(0, 0), (2, 1), (3, 2)]:
        col = lift(x[:, v, c], "6,2", 3)
        np.testing.assert_allclose(dec.lf[:, v, c], col.lf, rtol=0, atol=1e-13)
        for a, b in zip(dec.details, col.details, strict=True):
            np.testing.assert_allclose(a[:, v, c], b, rtol=0, atol=1e-13)


# --- polynomial exactness -----------------------------------------------------------------

ORDER = {Scheme.S20: 1, Scheme.S22: 1, Scheme.S42: 3, Scheme.S62: 5}


@pytest.mark.parametrize("scheme", SCHEMES)
def test_interior_details_vanish_up_to_the_scheme_order(scheme: Scheme) -> None:
    frames = 64
    t = (np.arange(frames) - frames / 2) / 4  # time in units of 4 frames, |t| <= 8
    taps = len(REF_PREDICT[scheme])
    inner = slice(taps, frames // 2 - taps)  # details whose predict taps stay inside
    for degree in range(7):
        x: np.ndarray = np.stack([t**degree, 2 - 3 * t**degree], axis=1)
        rel = np.abs(lift(x, scheme, 1).details[-1][inner]).max() / np.abs(x).max()
        if degree <= ORDER[scheme]:
            assert rel < 1e-13, degree
        else:  # higher degrees are not annihilated: the check above has teeth
            assert rel > 1e-8, degree


@pytest.mark.parametrize("frames", [1, 2, 3, 5, 8, 15, 16, 17, 33])
@pytest.mark.parametrize("scheme", SCHEMES)
def test_constant_signal_is_exact_at_the_boundaries(scheme: Scheme, frames: int) -> None:
    x = np.full((frames, 2, 3), 7.25)
    dec = lift(x, scheme, 8)
    for d in dec.details:
        np.testing.assert_allclose(d, 0.0, atol=1e-13)
    np.testing.assert_allclose(dec.lf, 7.25, rtol=1e-14)


# --- partial synthesis --------------------------------------------------------------------


@pytest.mark.parametrize("frames", [5, 16, 17, 37])
@pytest.mark.parametrize("scheme", SCHEMES)
def test_partial_synthesis_is_the_coarser_lf(scheme: Scheme, frames: int) -> None:
    x = _signal(frames, seed=3)
    dec = lift(x, scheme, 4)
    lev = dec.levels
    for k in range(lev + 1):
        y = unlift(dec, levels=k)
        assert y.shape == (-(-frames // 2 ** (lev - k)), 5, 3)
        np.testing.assert_allclose(y, lift(x, scheme, lev - k).lf, rtol=0, atol=1e-12)
    np.testing.assert_allclose(unlift(dec, levels=0), dec.lf, rtol=0, atol=0)


@pytest.mark.parametrize("scheme", SCHEMES)
def test_full_rate_fills_missing_details_with_zero(scheme: Scheme) -> None:
    frames = 29
    x = _signal(frames, seed=4)
    dec = lift(x, scheme, 3)
    for k in range(dec.levels + 1):
        y = unlift(dec, levels=k, full_rate=True)
        assert y.shape == x.shape
        zeroed = Decomposition(
            lf=dec.lf,
            details=dec.details[:k] + [np.zeros_like(d) for d in dec.details[k:]],
            frames=frames,
            scheme=dec.scheme,
            levels=dec.levels,
        )
        np.testing.assert_allclose(y, unlift(zeroed), rtol=0, atol=1e-12)
    np.testing.assert_allclose(unlift(dec, full_rate=True), x, rtol=0, atol=1e-11)
    # A constant LF interpolates to that constant everywhere.
    flat = lift(np.full((frames, 1), 3.0), scheme, 3)
    np.testing.assert_allclose(unlift(flat, levels=0, full_rate=True), 3.0, rtol=1e-14)


def test_unlift_rejects_inconsistent_decompositions() -> None:
    dec = lift(_signal(20), "4,2", 2)
    with pytest.raises(ValueError, match="levels"):
        unlift(dec, levels=3)
    with pytest.raises(ValueError, match="levels"):
        unlift(dec, levels=-1)
    short = Decomposition(dec.lf[:-1], dec.details, 20, dec.scheme, 2)
    with pytest.raises(ValueError, match="LF"):
        unlift(short)
    bad = Decomposition(dec.lf, [dec.details[0], dec.details[1][:, :2]], 20, dec.scheme, 2)
    with pytest.raises(ValueError, match=r"details\[1\]"):
        unlift(bad)
    with pytest.raises(ValueError, match="levels"):
        unlift(Decomposition(dec.lf, dec.details[:1], 20, dec.scheme, 2))
    with pytest.raises(ValueError, match="levels"):
        unlift(Decomposition(np.zeros((1, 5, 3)), [np.zeros((0, 5, 3))], 1, dec.scheme, 1))


# --- synthesis gains ----------------------------------------------------------------------


def _dense_gains(frames: int, scheme: Scheme, levels: int) -> list[float]:
    """Column norms of the synthesis operator, one explicit impulse per coefficient."""
    lev = effective_levels(frames, levels)
    lf_len, det = subband_lengths(frames, lev)
    lens = [lf_len, *det]
    out = []
    for b, m in enumerate(lens):
        bands = [np.zeros((n, m)) for n in lens]
        bands[b][np.arange(m), np.arange(m)] = 1.0
        y = unlift(Decomposition(bands[0], bands[1:], frames, scheme, lev))
        out.append(float((y**2).sum() / m))
    return out


@pytest.mark.parametrize("scheme", SCHEMES)
def test_synthesis_gains_equal_explicit_impulse_responses(scheme: Scheme) -> None:
    # Short lengths (direct path) and long ones (representative-length path) alike.
    for frames, levels in [(2, 1), (3, 2), (7, 3), (16, 4), (17, 4), (45, 6), (203, 3), (517, 4)]:
        lf_w, det_w = synthesis_gains(frames, scheme, levels)
        want = _dense_gains(frames, scheme, levels)
        np.testing.assert_allclose([lf_w, *det_w], want, rtol=1e-12)


@pytest.mark.parametrize("scheme", SCHEMES)
def test_synthesis_gains_predict_noise_mse(scheme: Scheme) -> None:
    frames, levels, cols = 37, 3, 20000
    rng = np.random.default_rng(7)
    x = rng.normal(size=(frames, cols))
    dec = lift(x, scheme, levels)
    lf_w, det_w = synthesis_gains(frames, scheme, levels)
    sigmas = [0.3, 0.5, 0.8, 1.1]  # LF, then details coarsest first
    noisy = Decomposition(
        lf=dec.lf + sigmas[0] * rng.normal(size=dec.lf.shape),
        details=[
            d + s * rng.normal(size=d.shape) for d, s in zip(dec.details, sigmas[1:], strict=True)
        ],
        frames=frames,
        scheme=dec.scheme,
        levels=dec.levels,
    )
    mse = float(np.mean((unlift(noisy) - x) ** 2))
    lens = [dec.lf.shape[0]] + [d.shape[0] for d in dec.details]
    predicted = sum(
        n / frames * w * s**2 for n, w, s in zip(lens, [lf_w, *det_w], sigmas, strict=True)
    )
    assert mse == pytest.approx(predicted, rel=0.03)


def test_synthesis_gains_structure() -> None:
    assert synthesis_gains(1, "4,2", 5) == (1.0, [])
    assert synthesis_gains(40, "4,2", 0) == (1.0, [])
    # Levels are capped exactly like lift caps them.
    assert synthesis_gains(40, "6,2", 99) == synthesis_gains(40, Scheme.S62, 6)
    assert len(synthesis_gains(40, "2,2", 99)[1]) == effective_levels(40, 99)
    # Without an update step a finest-level detail only touches its own odd frame.
    assert synthesis_gains(40, "2,0", 3)[1][-1] == pytest.approx(1.0, rel=1e-14)


def test_synthesis_gains_is_cheap_for_long_sequences() -> None:
    # Long sequence through the representative-length path; exactness shown above for T > 200.
    lf_w, det_w = synthesis_gains(100_000, "4,2", 4)
    short_lf, short_det = synthesis_gains(100_000 - 16 * 50, "4,2", 4)
    assert len(det_w) == 4 and all(w > 0 for w in det_w)
    # Boundary effects fade with length: per-coefficient means converge.
    np.testing.assert_allclose([lf_w, *det_w], [short_lf, *short_det], rtol=1e-3)


# --- real data ----------------------------------------------------------------------------


def _natural_key(name: str) -> list[object]:
    return [int(p) if p.isdigit() else p for p in re.split(r"(\d+)", name)]


def _read_vertices(path: Path) -> np.ndarray:
    rows = [line.split()[1:4] for line in path.read_text().splitlines() if line.startswith("v ")]
    return np.array(rows, dtype=np.float64)


@pytest.mark.skipif(
    not (DATA / "walking-cat").is_dir(), reason=f"real data {DATA / 'walking-cat'} is absent"
)
def test_real_sequence_round_trip_and_energy_compaction() -> None:
    files = sorted((DATA / "walking-cat").glob("*.obj"), key=lambda p: _natural_key(p.name))
    x = np.stack([_read_vertices(p) for p in files])  # (35, 1297, 3), centimetres
    for scheme in SCHEMES:
        dec = lift(x.astype(np.float32), scheme, 4)
        y = unlift(dec)
        assert np.abs(y - x.astype(np.float32)).max() <= 1e-12 * np.abs(x).max()
        # Smooth motion: the finest details are much smaller than frame-to-frame motion.
        motion = np.abs(np.diff(x, axis=0)).mean()
        assert np.abs(dec.details[-1]).mean() < 0.5 * motion

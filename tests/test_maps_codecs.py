"""RGB and depth codecs: resize conventions, the depth quantisation error bound, validity-aware resizing."""

import numpy as np
import pytest
from imloc.core.errors import InputError, MapFormatError
from imloc.core.geometry import Camera
from imloc.maps import codecs
from imloc.runtime.mapfile import codecs as decoding


def log_uniform_depths(n=200_000, seed=0):
    rng = np.random.default_rng(seed)
    d = np.exp(rng.uniform(np.log(decoding.DEPTH_MIN), np.log(decoding.DEPTH_MAX), n))
    return np.concatenate([d, [decoding.DEPTH_MIN, decoding.DEPTH_MAX]]).astype(np.float32)


@pytest.mark.parametrize("bits, bound", [(8, 0.014), (7, 0.026)])
def test_depth_quantisation_error_bound(bits, bound):
    d = log_uniform_depths()
    back = decoding.dequantize_depth(codecs.quantize_depth(d, bits), bits)
    rel = np.abs(back - d) / d
    assert rel.max() <= bound
    # The bound is tight: half a log step (about 1.24 % at 8 bits) is reached, not undercut by luck.
    step = np.log(decoding.DEPTH_MAX / decoding.DEPTH_MIN) / ((1 << bits) - 2)
    assert rel.max() > 0.9 * (np.exp(step / 2) - 1)


def test_depth_codes_invalid_and_clipped():
    d = np.array([[0.0, -1.0, np.nan, np.inf], [0.1, 0.25, 128.0, 500.0]], np.float32)
    codes = codecs.quantize_depth(d, 8)
    assert codes[0].tolist() == [0, 0, 0, 0]
    assert codes[1].tolist() == [1, 1, 255, 255]  # out-of-range valid depths are clipped into the range
    back = decoding.dequantize_depth(codes, 8)
    assert back[0].tolist() == [0.0] * 4
    assert back[1, 0] == pytest.approx(0.25) and back[1, 3] == pytest.approx(128.0)


@pytest.mark.parametrize("bits", [8, 7, 16])
@pytest.mark.parametrize("own_range", [False, True])
def test_depth_blob_round_trip_is_lossless_on_codes(bits, own_range):
    rng = np.random.default_rng(1)
    d = np.exp(rng.uniform(np.log(0.3), np.log(100), (37, 53))).astype(np.float32)
    d[rng.random(d.shape) < 0.2] = 0
    r = codecs.depth_range_of(d) if own_range else codecs.LEGACY_DEPTH_RANGE
    blob = codecs.encode_depth(d, bits, r)
    back = decoding.decode_depth(blob, 53, 37, bits, r)
    expected = decoding.dequantize_depth(codecs.quantize_depth(d, bits, r), bits, r)
    assert np.array_equal(back, expected)
    assert np.array_equal(back == 0, d == 0)
    with pytest.raises(MapFormatError):
        decoding.decode_depth(blob, 52, 37, bits)  # size from the TOC disagrees with the blob


@pytest.mark.parametrize("scale", [1e-3, 0.01, 1.0, 1e3, 1e5])
def test_own_depth_range_never_clips_and_bounds_the_error(scale):
    """Scenes nearer than 0.25 m, farther than 128 m or in arbitrary units: no clipping, and the error is half a
    log step over the image's own range (far below the fixed range's 1.24 % for a shallow scene)."""
    rng = np.random.default_rng(2)
    d = (scale * np.exp(rng.uniform(np.log(0.5), np.log(0.7), (40, 60)))).astype(np.float32)
    lo, hi = codecs.depth_range_of(d)
    assert lo == d.min() and hi == d.max()
    for bits in (8, 16):
        back = decoding.dequantize_depth(codecs.quantize_depth(d, bits, (lo, hi)), bits, (lo, hi))
        rel = np.abs(back - d) / d
        bound = np.exp(np.log(hi / lo) / ((1 << bits) - 2) / 2) - 1
        assert rel.max() <= bound * 1.001 + 1e-6 and bound < 0.001


def test_depth_range_validated():
    assert codecs.depth_range_of(np.zeros((3, 3))) == codecs.LEGACY_DEPTH_RANGE
    lo, hi = codecs.depth_range_of(np.full((3, 3), 2.0))  # flat depth still gets a positive step
    assert lo == 2.0 and hi > lo
    for bad in [(0.0, 1.0), (2.0, 1.0), (1.0, np.inf)]:
        with pytest.raises(InputError, match="depth range"):
            codecs.quantize_depth(np.ones((2, 2)), 8, bad)


def test_depth_bits_validated():
    with pytest.raises(InputError, match="bits"):
        codecs.quantize_depth(np.ones((2, 2)), 6)


def brute_force_resize(d, w, h, min_frac=0.5, spread=0.1):
    rows, cols = codecs.cell_index(d.shape[0], h), codecs.cell_index(d.shape[1], w)
    out = np.zeros((h, w), np.float32)
    for i in range(h):
        for j in range(w):
            cell = d[np.ix_(rows[i][rows[i] >= 0], cols[j][cols[j] >= 0])]
            v = cell[np.isfinite(cell) & (cell > 0)]
            if v.size and v.size >= min_frac * cell.size and (v.max() - v.min()) / np.median(v) <= spread:
                out[i, j] = np.median(v)
    return out


@pytest.mark.parametrize("size", [(70, 53), (56, 42), (13, 7), (3, 2)])
def test_resize_depth_matches_brute_force(size):
    rng = np.random.default_rng(2)
    d = rng.uniform(2.0, 2.3, (97, 131)).astype(np.float32)
    d[:, 60:] += 3.0  # discontinuity
    d[rng.random(d.shape) < 0.3] = 0.0
    d[5, 5] = np.nan
    got = codecs.resize_depth(d, *size)
    assert np.allclose(got, brute_force_resize(d, *size), rtol=1e-6, atol=0)


def test_resize_depth_invalidates_discontinuities_and_sparse_cells():
    d = np.full((40, 40), 2.0, np.float32)
    d[:, 20:] = 4.0  # edge exactly on a cell border at 10x10 (cells of 4 px): no straddling
    d[:, 22] = 3.0  # ...but this column straddles cells 5 (20..23)
    d[:8, :8] = 0.0  # two fully invalid cells
    d[8:12, 8:12][:, :3] = 0.0  # 12 of 16 invalid: below half
    out = codecs.resize_depth(d, 10, 10)
    assert np.all(out[:, 5] == 0)  # straddles 4.0 and 3.0
    assert np.all(out[:2, :2] == 0) and out[2, 2] == 0
    assert np.all(out[2:, :5][out[2:, :5] > 0] == 2.0) and np.all(out[:, 6:] == 4.0)


def test_resize_depth_refuses_upsampling():
    with pytest.raises(InputError):
        codecs.resize_depth(np.ones((10, 10), np.float32), 20, 20)


def test_rgb_longest_side_and_scaled_intrinsics():
    assert codecs.stored_size(640, 480, 560) == (560, 420)
    assert codecs.stored_size(480, 640, 280) == (210, 280)
    assert codecs.stored_size(200, 100, 560) == (200, 100)  # never upscaled
    img = np.random.default_rng(3).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    small = codecs.resize_rgb(img, 32)
    assert small.shape == (24, 32, 3)
    cam = Camera("PINHOLE", 64, 48, (50.0, 50.0, 31.5, 23.5)).scaled(32, 24)
    assert cam.params == (25.0, 25.0, 15.5, 11.5)  # centre of the image stays the centre


def test_rgb_round_trip_quality():
    import cv2

    rng = np.random.default_rng(4)
    img = cv2.GaussianBlur(rng.integers(0, 255, (60, 80, 3), dtype=np.uint8), (0, 0), 2)
    hi = decoding.decode_rgb(codecs.encode_rgb(img, 90), 80, 60)
    lo_blob = codecs.encode_rgb(img, 30)
    lo = decoding.decode_rgb(lo_blob, 80, 60)
    err_hi, err_lo = np.abs(hi.astype(int) - img).mean(), np.abs(lo.astype(int) - img).mean()
    assert err_hi < 3.0 and err_hi < err_lo
    assert len(lo_blob) < len(codecs.encode_rgb(img, 90))
    assert codecs.encode_rgb(img, 90) == codecs.encode_rgb(img, 90)  # deterministic
    with pytest.raises(MapFormatError):
        decoding.decode_rgb(lo_blob[: len(lo_blob) // 2], 80, 60)
    with pytest.raises(InputError):
        codecs.encode_rgb(img.astype(np.float32), 90)

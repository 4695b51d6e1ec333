"""MERL .binary: bit-exact round trips, bin geometry, the original lookup, careful refusals.

Full-size files are 35 MB: one synthetic table is written per session and every malformed
variant is made from its bytes.  The independent references are nbrdf.py (a second MERL
writer, in ../shared/realdata), a port of BRDFRead.cpp's lookup written out below, hand-
worked bin indices, and Gauss-Legendre quadrature of the bin measure.
"""
import struct
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from fitbrdf import geometry
from fitbrdf.errors import InputFileError
from fitbrdf.io import (
    MERL_DIMS,
    MERL_FILE_BYTES,
    MERL_SCALE,
    MerlTable,
    bin_indices,
    half_diff_grid,
    read_merl,
    read_samples,
)

REALDATA = Path(__file__).resolve().parents[1].parent / "shared" / "realdata"
sys.path.insert(0, str(REALDATA))
import nbrdf  # noqa: E402

N_BINS = 90 * 90 * 180
HEADER = struct.pack("<3i", 90, 90, 180)
SCALE = np.array(MERL_SCALE)


def analytic_brdf(wi, wo):
    """Coloured diffuse plus a Blinn-Phong-like lobe: smooth, positive, different per channel."""
    h = wi + wo
    cos_h = h[:, 2] / np.linalg.norm(h, axis=1)
    return np.array([0.2, 0.5, 0.8]) / np.pi + np.array([3.0, 2.0, 1.0]) * cos_h[:, None] ** 40


@pytest.fixture(scope="session")
def merl_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("merl") / "synthetic.binary"
    MerlTable.from_function(analytic_brdf).write(path)
    return path


@pytest.fixture(scope="session")
def merl_bytes(merl_path):
    return merl_path.read_bytes()


@pytest.fixture(scope="session")
def merl_table(merl_path):
    return read_merl(merl_path)


def body_of(data):
    return np.frombuffer(data, dtype="<f8", offset=12).copy()


def write_bytes(tmp_path, data, name="variant.binary"):
    path = tmp_path / name
    path.write_bytes(data)
    return path


# --------------------------------------------------------------------------- round trips

def test_read_then_write_gives_identical_bytes(merl_path, merl_bytes, merl_table, tmp_path):
    again = tmp_path / "again.binary"
    merl_table.write(again)
    assert again.read_bytes() == merl_bytes
    assert len(merl_bytes) == MERL_FILE_BYTES


def test_round_trip_keeps_negative_bins_bit_exact(merl_bytes, tmp_path):
    body = body_of(merl_bytes)
    # -1 (the usual mark), an odd negative, the smallest subnormal negative, and -0.0, which
    # compares equal to 0 and so is a valid zero reflectance, not a missing bin.
    body[[10, 20, 30, 40]] = [-1.0, -0.37, -5e-324, -0.0]
    # One channel missing (green, bin 50) invalidates the bin for all channels.
    body[N_BINS + 50] = -2.0
    original = HEADER + body.tobytes()
    table = read_merl(write_bytes(tmp_path, original))
    again = tmp_path / "again.binary"
    table.write(again)
    assert again.read_bytes() == original

    valid = table.valid.reshape(-1)
    assert not valid[[10, 20, 30, 50]].any()
    assert valid[40] and valid[60]
    samples = table.to_samples()
    # Raw physical values are kept where invalid, never zeroed.
    assert samples.value[20, 0] == -0.37 * MERL_SCALE[0]
    assert samples.value[50, 1] == -2.0 * MERL_SCALE[1]
    assert not samples.valid[[10, 20, 30, 50]].any()


def test_file_layout_is_planar_with_phi_d_fastest(merl_bytes, merl_table):
    assert merl_bytes[:12] == HEADER
    for channel, i_h, i_d, i_phi in [(0, 0, 0, 0), (0, 3, 7, 11), (1, 40, 2, 179), (2, 89, 89, 179)]:
        # REFERENCE.md: index = phi_d + 180 theta_d + 180 * 90 theta_h, plus N per channel.
        index = channel * N_BINS + i_phi + 180 * i_d + 180 * 90 * i_h
        (number,) = struct.unpack_from("<d", merl_bytes, 12 + 8 * index)
        assert number == merl_table.stored[channel, i_h, i_d, i_phi]


def test_from_function_matches_nbrdf_writer(tmp_path):
    """Tabulating a real network here and with nbrdf.write_merl gives the same table."""
    layers = nbrdf.load(REALDATA / "rgl-isotropic" / "cardboard_rgb.h5")
    theirs = tmp_path / "nbrdf.binary"
    nbrdf.write_merl(layers, theirs)
    their_table = read_merl(theirs)
    ours = MerlTable.from_function(lambda wi, wo: nbrdf.evaluate(layers, wi, wo))
    missing = ours.stored < 0
    np.testing.assert_array_equal(missing, their_table.stored < 0)
    assert np.all(ours.stored[missing] == -1.0)
    # Equal to the last bit on the development machine, but nbrdf evaluates in chunks and
    # BLAS may round a matrix product differently for other batch shapes.
    np.testing.assert_allclose(ours.stored, their_table.stored, rtol=1e-12, atol=0)


def test_from_function_grey_and_refusals():
    grey = MerlTable.from_function(lambda wi, wo: np.full(wi.shape[0], 0.25), n_channels=1)
    above = half_diff_grid()[3].reshape(MERL_DIMS)
    for channel in range(3):
        assert np.all(grey.stored[channel][above] == 0.25 / MERL_SCALE[channel])
        assert np.all(grey.stored[channel][~above] == -1.0)
    with pytest.raises(ValueError, match="shape"):
        MerlTable.from_function(lambda wi, wo: np.ones((wi.shape[0], 2)))
    with pytest.raises(ValueError, match="non-finite"):
        MerlTable.from_function(lambda wi, wo: np.full((wi.shape[0], 3), np.nan))
    with pytest.raises(ValueError, match="negative"):
        MerlTable.from_function(lambda wi, wo: -np.ones((wi.shape[0], 3)))
    with pytest.raises(ValueError, match="n_channels"):
        MerlTable.from_function(lambda wi, wo: np.ones((wi.shape[0], 2)), n_channels=2)


def test_table_refuses_wrong_shape_and_unwritable_data(merl_table, tmp_path):
    with pytest.raises(ValueError, match="float64"):
        MerlTable(np.zeros((3, 90, 90, 90)))
    with pytest.raises(ValueError, match="float64"):
        MerlTable(np.zeros((3,) + MERL_DIMS, dtype=np.float32))
    stored = merl_table.stored.copy()
    stored[0, 0, 0, 0] = np.nan
    target = tmp_path / "nan.binary"
    with pytest.raises(ValueError, match="NaN"):
        MerlTable(stored).write(target)
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------- bin geometry

def test_grid_centres_agree_with_nbrdf_and_geometry():
    wi, wo, _, above = half_diff_grid()
    their_wi, their_wo = nbrdf.merl_bin_centres()
    np.testing.assert_allclose(wi, their_wi, rtol=0, atol=1e-15)
    np.testing.assert_allclose(wo, their_wo, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(above, (their_wi[:, 2] > 0) & (their_wo[:, 2] > 0))

    # JAX on every 101st bin (a stride coprime to 180 and 90, so all angles are visited).
    every = slice(None, None, 101)
    wi, wo = wi[every], wo[every]
    theta_h, theta_d, phi_d = (a.ravel()[every] for a in np.meshgrid(
        (np.pi / 2) * ((np.arange(90) + 0.5) / 90) ** 2,
        (np.pi / 2) * (np.arange(90) + 0.5) / 90,
        np.pi * (np.arange(180) + 0.5) / 180, indexing="ij"))
    jax_wi, jax_wo = geometry.dirs_from_half_diff(theta_h, theta_d, phi_d)
    np.testing.assert_allclose(wi, np.asarray(jax_wi), rtol=0, atol=1e-15)
    np.testing.assert_allclose(wo, np.asarray(jax_wo), rtol=0, atol=1e-15)
    back = geometry.half_diff_angles(wi, wo)
    np.testing.assert_allclose(np.asarray(back[0]), theta_h, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(back[2]), theta_d, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(back[3]), phi_d, rtol=0, atol=1e-12)


@pytest.mark.parametrize("dims", [(90, 90, 180), (10, 10, 20), (7, 30, 3)])
def test_weights_sum_to_all_pairs_with_upper_half_vector(dims):
    _, _, weight, _ = half_diff_grid(*dims)
    # (4 pi)^2 pairs of directions, half of them with h in the upper hemisphere.
    assert weight.sum() == pytest.approx(8 * np.pi**2, rel=1e-13)
    assert weight.shape == (dims[0] * dims[1] * dims[2],) and np.all(weight > 0)


def test_weights_above_horizon_approach_both_directions_up():
    """Bins whose centre is above the horizon cover (2 pi)^2 up to the bins cut by it.

    Measured relative excess: 8.7e-3 (10, 10, 20), 8.8e-4 (45, 45, 90), 1.49e-4 (90, 90,
    180), 3.7e-5 (180, 180, 360); the tolerance 3e-4 is twice the MERL grid's value.
    """
    errors = []
    for dims in [(10, 10, 20), (45, 45, 90), (90, 90, 180)]:
        _, _, weight, above = half_diff_grid(*dims)
        errors.append(abs(weight[above].sum() / (4 * np.pi**2) - 1))
    assert errors[2] < 3e-4
    assert errors[0] > errors[1] > errors[2]


def test_weights_match_quadrature_of_the_measure():
    """dwi dwo = 4 cos th_d sin th_d sin th_h dth_h dth_d dph_h dph_d, by Gauss-Legendre."""
    nodes, gl_weights = np.polynomial.legendre.leggauss(12)

    def integrate(function, edges):
        a, b = edges[:-1, None], edges[1:, None]
        x = (a + b) / 2 + (b - a) / 2 * nodes
        return ((b - a) / 2 * gl_weights * function(x)).sum(axis=1)

    band_h = integrate(np.sin, (np.pi / 2) * (np.arange(91) / 90) ** 2)
    band_d = integrate(lambda t: 4 * np.cos(t) * np.sin(t), (np.pi / 2) * np.arange(91) / 90)
    # phi_h over 2 pi; phi_d bin pi / 180, counted twice for the phi_d + pi fold.
    expected = 2 * np.pi * 2 * (np.pi / 180) * band_h[:, None, None] * band_d[None, :, None]
    _, _, weight, _ = half_diff_grid()
    np.testing.assert_allclose(weight, np.broadcast_to(expected, MERL_DIMS).ravel(), rtol=1e-12)


# --------------------------------------------------------------------------- bin lookup

EDGE_10 = (np.pi / 2) * (10 / 90) ** 2


@pytest.mark.parametrize("theta_h, expected", [
    ((np.pi / 2) * (5.5 / 90) ** 2, 5),   # centre of bin 5: sqrt(th / (pi/2)) * 90 = 5.5
    (EDGE_10 * (1 + 1e-12), 10),          # just past the left edge of bin 10: 10 + 5e-12
    (EDGE_10 * (1 - 1e-12), 9),           # just before it: 10 - 5e-12
    (0.0, 0),                             # the pole
    (-0.1, 0),                            # theta_h <= 0 -> 0, before any sqrt
    (1e-300, 0),                          # sqrt(1e-300 / (pi/2)) * 90 = 7e-149
    (np.pi / 2 - 1e-12, 89),              # 90 sqrt(1 - 6.4e-13) = 90 - 2.9e-11
    (np.pi / 2, 89),                      # exactly 90, clamped
    (2.0, 89),                            # beyond the range, clamped
    (np.nan, 0),
])
def test_theta_h_index_by_hand(theta_h, expected):
    assert bin_indices(theta_h, 0.0, 0.0)[0] == expected


@pytest.mark.parametrize("theta_d, expected", [
    (np.pi / 4, 45),                      # 45 degrees: (pi/4)/(pi/2) = 0.5 exactly, * 90 = 45
    (np.radians(10.5), 10),               # 10.5 -> 10
    (np.radians(89.9), 89),
    (0.0, 0),
    (np.pi / 2, 89),                      # exactly 90, clamped
    (np.nan, 0),
])
def test_theta_d_index_by_hand(theta_d, expected):
    assert bin_indices(0.1, theta_d, 0.0)[1] == expected


@pytest.mark.parametrize("phi_d, expected", [
    (-np.pi / 2, 90),                     # + pi -> pi/2, / pi * 180 = 90 exactly
    (np.pi - 1e-9, 179),                  # 180 - 5.7e-8
    (np.pi, 179),                         # exactly 180, clamped
    (0.0, 0),
    (-np.pi, 0),                          # + pi -> 0
    (-1e-12, 179),                        # + pi -> pi - 1e-12
    (np.radians(90.5), 90),
    (np.radians(-0.5), 179),              # + 180 degrees -> 179.5
    (np.radians(1.5), 1),
    (np.nan, 0),
])
def test_phi_d_index_by_hand(phi_d, expected):
    assert bin_indices(0.1, 0.1, phi_d)[2] == expected


@pytest.fixture(scope="session")
def numbered_table():
    """Every bin holds its own flat index (per channel offset), so a lookup names its bin."""
    stored = np.arange(3 * N_BINS, dtype=np.float64).reshape((3,) + MERL_DIMS)
    return MerlTable(stored, source="numbered")


def test_lookup_at_nbrdf_bin_centres_returns_that_bin(numbered_table):
    wi, wo = nbrdf.merl_bin_centres()
    values, valid = numbered_table.lookup(wi, wo)
    np.testing.assert_array_equal(values, numbered_table.values.reshape(3, -1).T)
    np.testing.assert_array_equal(valid, (wi[:, 2] > 0) & (wo[:, 2] > 0))


def brdfread_indices(wi, wo):
    """A port of BRDFRead.cpp (std_coords_to_half_diff_coords and the index functions).

    Written from the C++ as it stands: spherical angles in, acos for the polar angles,
    Rodrigues rotations about the normal and the binormal, truncation to int.
    """
    theta_in, fi_in = np.arccos(wi[:, 2]), np.arctan2(wi[:, 1], wi[:, 0])
    theta_out, fi_out = np.arccos(wo[:, 2]), np.arctan2(wo[:, 1], wo[:, 0])

    def direction(theta, fi):
        v = np.stack([np.sin(theta) * np.cos(fi), np.sin(theta) * np.sin(fi), np.cos(theta)], axis=1)
        return v / np.linalg.norm(v, axis=1, keepdims=True)

    def rotate_vector(v, axis, angle):
        c, s = np.cos(angle)[:, None], np.sin(angle)[:, None]
        return v * c + axis * (v @ axis)[:, None] * (1 - c) + np.cross(axis, v) * s

    vin, vout = direction(theta_in, fi_in), direction(theta_out, fi_out)
    half = (vin + vout) / 2.0
    half /= np.linalg.norm(half, axis=1, keepdims=True)
    theta_half, fi_half = np.arccos(half[:, 2]), np.arctan2(half[:, 1], half[:, 0])
    temp = rotate_vector(vin, np.array([0.0, 0.0, 1.0]), -fi_half)
    diff = rotate_vector(temp, np.array([0.0, 1.0, 0.0]), -theta_half)
    theta_diff, fi_diff = np.arccos(diff[:, 2]), np.arctan2(diff[:, 1], diff[:, 0])

    i_h = np.sqrt(theta_half / (np.pi / 2.0) * 90 * 90).astype(int)
    i_h = np.where(theta_half <= 0.0, 0, np.clip(i_h, 0, 89))
    i_d = np.clip((theta_diff / (np.pi * 0.5) * 90).astype(int), 0, 89)
    fi_diff = np.where(fi_diff < 0.0, fi_diff + np.pi, fi_diff)
    i_phi = np.clip((fi_diff / np.pi * 360 / 2).astype(int), 0, 179)
    return i_phi + 180 * (i_d + 90 * i_h)


def random_upper_pairs(n, seed):
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(2, n, 3))
    v /= np.linalg.norm(v, axis=2, keepdims=True)
    v[..., 2] = np.abs(v[..., 2])
    return v[0], v[1]


def test_lookup_agrees_with_brdfread_port(numbered_table):
    wi, wo = random_upper_pairs(200_000, seed=1)
    values, valid = numbered_table.lookup(wi, wo)
    assert valid.all()
    by_bin = numbered_table.values.reshape(3, -1).T
    np.testing.assert_array_equal(values, by_bin[brdfread_indices(wi, wo)])


def test_lookup_is_reciprocal(merl_table):
    """Swapping wi and wo turns phi_d into phi_d +- pi, which the table folds onto itself."""
    wi, wo = random_upper_pairs(50_000, seed=2)
    np.testing.assert_array_equal(merl_table.lookup(wi, wo)[0], merl_table.lookup(wo, wi)[0])


def test_lookup_marks_horizon_nan_and_missing_bins_invalid(merl_bytes, tmp_path):
    body = body_of(merl_bytes)
    up = np.array([0.0, 0.0, 1.0])
    body[0] = -1.0  # bin (0, 0, 0): normal incidence and exitance
    table = read_merl(write_bytes(tmp_path, HEADER + body.tobytes()))
    wi = np.array([up, [0.6, 0.0, 0.8], [0.6, 0.0, -0.8], [np.nan, 0.0, 1.0], [0.0, 0.8, 0.6]])
    wo = np.array([up, [0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, -0.8, 0.6]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        values, valid = table.lookup(wi, wo)
    np.testing.assert_array_equal(valid, [False, True, False, False, True])
    assert values[0, 0] == -1.0 * MERL_SCALE[0]  # raw value kept where invalid


def test_lookup_broadcasts_leading_axes(merl_table):
    wi, wo = random_upper_pairs(20, seed=3)
    values, valid = merl_table.lookup(wi.reshape(4, 5, 3), wo.reshape(4, 5, 3))
    assert values.shape == (4, 5, 3) and valid.shape == (4, 5)
    np.testing.assert_array_equal(values.reshape(20, 3), merl_table.lookup(wi, wo)[0])


# --------------------------------------------------------------------------- Samples

def test_to_samples(merl_path, merl_table):
    samples = merl_table.to_samples()
    wi, wo, weight, above = half_diff_grid()
    assert samples.n == N_BINS and samples.channels == ("R", "G", "B") and samples.units == "1/sr"
    assert samples.source == str(merl_path)
    assert samples.attrs == {"format": "merl", "grid": [90, 90, 180]}
    np.testing.assert_array_equal(samples.wi, wi)
    np.testing.assert_array_equal(samples.weight, weight)
    np.testing.assert_array_equal(samples.valid, above)
    np.testing.assert_allclose(samples.value[samples.valid], analytic_brdf(wi[above], wo[above]), rtol=1e-15)
    samples.check()
    # Every file's samples share one grid, read-only: no sample set can change another's.
    assert merl_table.to_samples().wi is samples.wi
    for name in ("wi", "wo", "weight"):
        with pytest.raises(ValueError, match="read-only"):
            getattr(samples, name)[0] = 0.5
    np.testing.assert_array_equal(samples.wi, wi)


def test_read_samples_recognises_merl_by_name_and_by_size(merl_bytes, merl_path, tmp_path):
    assert read_samples(merl_path).n_valid == int(half_diff_grid()[3].sum())
    odd_name = write_bytes(tmp_path, merl_bytes, "table.dat")
    assert read_samples(odd_name).source == str(odd_name)
    with pytest.raises(InputFileError, match="truncated"):
        read_samples(write_bytes(tmp_path, merl_bytes[:1000], "short.binary"))


# --------------------------------------------------------------------------- refusals

def with_body(data, change):
    body = body_of(data)
    change(body)
    return HEADER + body.tobytes()


def set_below_horizon_only(body):
    """Only bins whose centre is below the horizon hold data: nothing usable remains."""
    above = np.tile(half_diff_grid()[3], 3)
    body[above] = -1.0
    body[~above] = 1.0


MALFORMED = {
    "empty": (lambda d: b"", ["empty file", "34,992,012"]),
    "short header": (lambda d: d[:5], ["5 bytes", "shorter than the 12-byte MERL header"]),
    "header only": (lambda d: d[:12], ["truncated", "12 bytes", "34,992,012"]),
    "truncated": (lambda d: d[:-8], ["truncated", "34,992,004 bytes", "expected 34,992,012"]),
    "oversized": (lambda d: d + bytes(8), ["oversized", "34,992,020 bytes", "expected 34,992,012"]),
    "theta_h dim": (lambda d: struct.pack("<3i", 45, 90, 180) + d[12:],
                    ["theta_h count is 45, expected 90"]),
    "theta_d dim": (lambda d: struct.pack("<3i", 90, 91, 180) + d[12:],
                    ["theta_d count is 91, expected 90"]),
    "phi_d dim": (lambda d: struct.pack("<3i", 90, 90, 360) + d[12:],
                  ["phi_d count is 360, expected 180"]),
    "negative dim": (lambda d: struct.pack("<3i", 90, -90, 180) + d[12:],
                     ["theta_d count is -90, expected 90"]),
    "huge dim": (lambda d: struct.pack("<3i", 2**31 - 1, 90, 180) + d[12:],
                 ["theta_h count is 2147483647, expected 90"]),
    "all dims": (lambda d: struct.pack("<3i", 1, 2, 3) + d[12:],
                 ["theta_h count is 1", "theta_d count is 2", "phi_d count is 3"]),
    "NaN": (lambda d: with_body(d, lambda b: b.__setitem__([5, N_BINS + 7, 2 * N_BINS - 1], np.nan)),
            ["3 NaN and 0 infinite values"]),
    "inf": (lambda d: with_body(d, lambda b: b.__setitem__([9, 99], [np.inf, -np.inf])),
            ["0 NaN and 2 infinite values"]),
    "all negative": (lambda d: with_body(d, lambda b: b.__setitem__(slice(None), -1.0)),
                     ["no valid bin"]),
    "only below horizon": (lambda d: with_body(d, set_below_horizon_only), ["no valid bin"]),
    # A big-endian writer swaps the header as well as the body; the header gives it away.
    "big-endian": (lambda d: struct.pack(">3i", 90, 90, 180) + body_of(d).astype(">f8").tobytes(),
                   ["byte-swapped header", "little-endian"]),
    "float32 body": (lambda d: HEADER + body_of(d).astype("<f4").tobytes(),
                     ["truncated", "17,496,012 bytes", "size of a float32 body"]),
    "text": (lambda d: b"theta_h,theta_d,phi_d,r,g,b\n" * 4, ["header dims", "are not (90, 90, 180)"]),
}


@pytest.mark.parametrize("case", MALFORMED)
def test_malformed_files_are_refused_with_name_and_problem(case, merl_bytes, tmp_path):
    make, fragments = MALFORMED[case]
    path = write_bytes(tmp_path, make(merl_bytes))
    with pytest.raises(InputFileError) as caught:
        read_merl(path)
    message = str(caught.value)
    assert message.startswith(f"{path}: ") and "\n" not in message
    for fragment in fragments:
        assert fragment in message


def test_directory_and_missing_path_are_refused(tmp_path):
    with pytest.raises(InputFileError, match=r"is a directory") as caught:
        read_merl(tmp_path)
    assert caught.value.path == str(tmp_path)
    missing = tmp_path / "nowhere.binary"
    with pytest.raises(InputFileError, match=r"no such file") as caught:
        read_merl(missing)
    assert str(caught.value) == f"{missing}: no such file"

"""MERL BRDF `.binary` tables (Matusik et al. 2003): reading, writing and bin geometry.

Layout (REFERENCE.md, docs/formats.md): a header of three little-endian int32 bin counts
(90, 90, 180) for (theta_h, theta_d, phi_d), then 3 x 90 x 90 x 180 little-endian float64,
planar (all red, then green, then blue), phi_d fastest, then theta_d, then theta_h.
Stored numbers are scaled (physical = stored * MERL_SCALE) and a negative stored number
marks a bin without a measurement.

Everything here is numpy float64 on purpose: JAX computes in float32 unless x64 is enabled,
and file data must not depend on that switch.  The formulas are the numpy twins of
fitbrdf.geometry.dirs_from_half_diff and half_diff_angles (the tests check that they agree).
"""
from __future__ import annotations

import dataclasses
import functools
import os
from collections.abc import Callable

import numpy as np

from ..errors import DataError, InputFileError
from .atomic import atomic_output
from .paths import check_input_file
from .samples import Samples, freeze

MERL_DIMS = (90, 90, 180)
MERL_SCALE = (1.0 / 1500.0, 1.15 / 1500.0, 1.66 / 1500.0)
MERL_CHANNELS = ("R", "G", "B")
MERL_HEADER_BYTES = 12
MERL_BINS = MERL_DIMS[0] * MERL_DIMS[1] * MERL_DIMS[2]
MERL_FILE_BYTES = MERL_HEADER_BYTES + 8 * len(MERL_CHANNELS) * MERL_BINS
_FLOAT32_FILE_BYTES = MERL_HEADER_BYTES + 4 * len(MERL_CHANNELS) * MERL_BINS

_DIM_NAMES = ("theta_h", "theta_d", "phi_d")
_SCALE = np.array(MERL_SCALE)


def _check_counts(n_h, n_d, n_phi):
    for name, n in zip(_DIM_NAMES, (n_h, n_d, n_phi)):
        if not isinstance(n, (int, np.integer)) or n < 1:
            raise DataError(f"the {name} bin count must be a positive integer, got {n!r}")


def bin_centre_angles(n_h=90, n_d=90, n_phi=180):
    """1-D arrays (theta_h, theta_d, phi_d) of bin centres of a MERL-style grid.

    Centres, not left edges: theta_h is the image of the middle of its bin in the
    square-root coordinate, (pi/2) ((i + 0.5) / n_h)^2, like the tabulation in nbrdf.py.
    """
    _check_counts(n_h, n_d, n_phi)
    theta_h = (np.pi / 2) * ((np.arange(n_h) + 0.5) / n_h) ** 2
    theta_d = (np.pi / 2) * (np.arange(n_d) + 0.5) / n_d
    phi_d = np.pi * (np.arange(n_phi) + 0.5) / n_phi
    return theta_h, theta_d, phi_d


def _bin_measures(n_h, n_d, n_phi):
    """(n_h, n_d) array of the (wi, wo) measure of one bin, in sr^2 (same for every phi_d).

    dwi dwo = 4 cos(theta_d) dw_h dw_d.  Integrating sin(theta_h) over a theta_h bin gives
    cos a - cos b, written 2 sin((b - a)/2) sin((a + b)/2) because the first theta_h bins
    are so narrow that the plain difference would lose most of its digits; likewise
    sin^2 b - sin^2 a = sin(b - a) sin(b + a).  phi_h contributes 2 pi (isotropy) and the
    phi_d bin pi / n_phi, doubled because MERL folds phi_d + pi onto phi_d.
    """
    edges_h = (np.pi / 2) * (np.arange(n_h + 1) / n_h) ** 2
    edges_d = (np.pi / 2) * np.arange(n_d + 1) / n_d
    a_h, b_h = edges_h[:-1], edges_h[1:]
    a_d, b_d = edges_d[:-1], edges_d[1:]
    band_h = 2.0 * np.sin((b_h - a_h) / 2) * np.sin((a_h + b_h) / 2)
    band_d = np.sin(b_d - a_d) * np.sin(b_d + a_d) / 2
    return 4.0 * (2.0 * np.pi) * 2.0 * band_h[:, None] * band_d[None, :] * (np.pi / n_phi)


def half_diff_grid(n_h=90, n_d=90, n_phi=180):
    """Bin centres of a MERL-style grid as direction pairs, in MERL file order.

    Returns (wi, wo, weight, above): wi, wo (N, 3) unit vectors with phi_h = 0, weight (N,)
    the exact (wi, wo) measure of each bin in sr^2 (they sum to 8 pi^2, the pairs whose
    half vector is in the upper hemisphere), and above (N,) True where both directions of
    the centre are strictly above the horizon.  N = n_h * n_d * n_phi, phi_d fastest.
    """
    theta_h, theta_d, phi_d = bin_centre_angles(n_h, n_d, n_phi)
    shape = (n_h, n_d, n_phi)
    # Trigonometry on the 1-D axes, and the rest one theta_h slice at a time into the
    # outputs, whose temporaries stay in the cache: on whole arrays (some 20 temporaries of
    # 12 MB) the first grid of a fresh process took 0.18-0.30 s, by slices 0.07-0.21 s (2-core
    # CPU, five each).  The same operations in the same order, so the same bits.
    sin_h, cos_h = np.sin(theta_h), np.cos(theta_h)
    sin_d, cos_d = np.sin(theta_d)[:, None], np.cos(theta_d)[:, None]
    d_x = sin_d * np.cos(phi_d)[None, :]
    d_y = sin_d * np.sin(phi_d)[None, :]
    wi = np.empty(shape + (3,))
    wo = np.empty_like(wi)
    term, wi_dot_h = np.empty(shape[1:]), np.empty(shape[1:])
    for k in range(n_h):
        sin_k, cos_k, wi_k, wo_k = sin_h[k], cos_h[k], wi[k], wo[k]
        np.add(np.multiply(cos_k, d_x, out=term), sin_k * cos_d, out=wi_k[..., 0])
        wi_k[..., 1] = d_y
        np.add(np.multiply(-sin_k, d_x, out=term), cos_k * cos_d, out=wi_k[..., 2])
        np.add(np.multiply(wi_k[..., 0], sin_k, out=wi_dot_h), np.multiply(wi_k[..., 2], cos_k, out=term), out=wi_dot_h)
        # wo is wi mirrored about h = (sin_h, 0, cos_h): 2 (wi . h) h - wi.
        np.subtract(np.multiply(np.multiply(2, wi_dot_h, out=term), sin_k, out=term), wi_k[..., 0], out=wo_k[..., 0])
        np.negative(wi_k[..., 1], out=wo_k[..., 1])
        np.subtract(np.multiply(np.multiply(2, wi_dot_h, out=term), cos_k, out=term), wi_k[..., 2], out=wo_k[..., 2])
    weight = np.broadcast_to(_bin_measures(n_h, n_d, n_phi)[:, :, None], shape)
    wi, wo = wi.reshape(-1, 3), wo.reshape(-1, 3)
    above = (wi[:, 2] > 0) & (wo[:, 2] > 0)
    return wi, wo, weight.reshape(-1).copy(), above


@functools.lru_cache(maxsize=1)
def _merl_grid():
    """The full-size grid, computed once per process, which every file's samples share:
    read-only so that sharing it is safe."""
    return tuple(freeze(a) for a in half_diff_grid(*MERL_DIMS))


def bin_indices(theta_h, theta_d, phi_d):
    """MERL bin indices (i_h, i_d, i_phi) of half/difference angles, as BRDFRead.cpp does.

    theta_h: floor(sqrt(theta_h / (pi/2) * 90 * 90)), 0 for theta_h <= 0 (the original's
    order of operations, so bin edges fall exactly where it puts them).
    theta_d: floor(theta_d / (pi/2) * 90).  phi_d: pi is added to a negative phi_d (the
    table folds phi_d + pi onto phi_d), then floor(phi_d / pi * 180).
    Every index is clamped to its range; NaN angles give index 0 (callers mark them invalid).
    """
    n_h, n_d, n_phi = MERL_DIMS
    theta_h = np.asarray(theta_h, dtype=np.float64)
    theta_d = np.asarray(theta_d, dtype=np.float64)
    phi_d = np.asarray(phi_d, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        h_position = np.where(theta_h <= 0.0, 0.0, np.sqrt(theta_h / (np.pi / 2) * n_h * n_h))
        d_position = theta_d / (np.pi / 2) * n_d
        phi_position = np.where(phi_d < 0.0, phi_d + np.pi, phi_d) / np.pi * n_phi
    return tuple(
        _clamped_floor(position, n) for position, n in
        ((h_position, n_h), (d_position, n_d), (phi_position, n_phi))
    )


def _clamped_floor(position, n):
    # Clamping before the cast: casting NaN or inf to an integer is undefined.
    position = np.where(np.isnan(position), 0.0, np.floor(position))
    return np.clip(position, 0, n - 1).astype(np.int64)


def _half_diff_angles(wi, wo):
    """(theta_h, theta_d, phi_d) of direction pairs (..., 3), Rusinkiewicz 1998.

    atan2 rather than the original reader's acos: the same angles, more accurately near
    the poles, and no need for the directions to be normalised exactly.
    """
    h = wi + wo
    theta_h = np.arctan2(np.hypot(h[..., 0], h[..., 1]), h[..., 2])
    phi_h = np.arctan2(h[..., 1], h[..., 0])
    # d = rotate_y(rotate_z(wi, -phi_h), -theta_h): wi seen from a frame whose pole is h.
    cos_p, sin_p = np.cos(phi_h), np.sin(phi_h)
    x = cos_p * wi[..., 0] + sin_p * wi[..., 1]
    y = -sin_p * wi[..., 0] + cos_p * wi[..., 1]
    cos_t, sin_t = np.cos(theta_h), np.sin(theta_h)
    d_x = cos_t * x - sin_t * wi[..., 2]
    d_z = sin_t * x + cos_t * wi[..., 2]
    theta_d = np.arctan2(np.hypot(d_x, y), d_z)
    phi_d = np.arctan2(y, d_x)
    return theta_h, theta_d, phi_d


@dataclasses.dataclass(frozen=True, eq=False)
class MerlTable:
    """A MERL table exactly as stored: `stored` (3, 90, 90, 180) float64, scaled, raw.

    A bin is valid only when all three channels are non-negative: the files mark missing
    bins with negative numbers in every channel, and a colour with one channel missing is
    no measurement of that colour.  Physical values are `values` = stored * MERL_SCALE.
    """

    stored: np.ndarray
    source: str = ""

    def __post_init__(self):
        expected = (len(MERL_CHANNELS),) + MERL_DIMS
        if self.stored.shape != expected or self.stored.dtype != np.float64:
            raise ValueError(
                f"MerlTable.stored must be float64 {expected}, got {self.stored.dtype} {self.stored.shape}"
            )

    @property
    def valid(self) -> np.ndarray:
        """(90, 90, 180) bool: True where every channel holds a measurement."""
        return np.all(self.stored >= 0.0, axis=0)

    @property
    def values(self) -> np.ndarray:
        """(3, 90, 90, 180) physical f_r in 1/sr; negative (meaningless) where not valid."""
        return self.stored * _SCALE[:, None, None, None]

    def to_samples(self) -> Samples:
        """All bins as Samples at their centres, in file order, weighted by their measure.

        valid = the bin is valid and both directions of its centre are above the horizon.
        Invalid bins keep their raw physical value (negative), never a zero.
        """
        wi, wo, weight, above = _merl_grid()
        # Row-major, as every consumer reads whole samples (a fit's row gathers: 4x faster);
        # written a channel at a time, which took 23 ms against 37 ms for numpy's transposing
        # multiply (2-core CPU).
        value = np.empty((MERL_BINS, len(MERL_CHANNELS)))
        for channel, (stored, scale) in enumerate(zip(self.stored.reshape(len(MERL_CHANNELS), -1), _SCALE)):
            np.multiply(stored, scale, out=value[:, channel])
        # The grid itself, read-only, rather than 82 MB of copies per file.
        return Samples(
            wi=wi, wo=wo, value=value, weight=weight,
            valid=self.valid.reshape(-1) & above,
            channels=MERL_CHANNELS, units="1/sr", source=self.source,
            attrs={"format": "merl", "grid": list(MERL_DIMS)},
        )

    def lookup(self, wi, wo):
        """Table values at direction pairs (..., 3), by the original reader's bin lookup.

        Returns (values (..., 3) physical, valid (...,)).  valid is False where the bin is
        not valid, where wi or wo is not strictly above the horizon, or where a direction
        is not finite; values there are the raw table entries, to be ignored.
        """
        wi = np.asarray(wi, dtype=np.float64)
        wo = np.asarray(wo, dtype=np.float64)
        wi, wo = np.broadcast_arrays(wi, wo)
        with np.errstate(invalid="ignore"):
            i_h, i_d, i_phi = bin_indices(*_half_diff_angles(wi, wo))
            finite = np.all(np.isfinite(wi), axis=-1) & np.all(np.isfinite(wo), axis=-1)
            above = (wi[..., 2] > 0) & (wo[..., 2] > 0)
        values = np.moveaxis(self.stored[:, i_h, i_d, i_phi], 0, -1) * _SCALE
        return values, self.valid[i_h, i_d, i_phi] & above & finite

    @classmethod
    def from_function(cls, fn: Callable, n_channels: int = 3) -> "MerlTable":
        """Tabulate fn(wi, wo) -> physical f_r at the bin centres, like nbrdf.write_merl.

        fn is called once, on the centres above the horizon only, and returns (M, 3), or
        (M, 1) or (M,) grey when n_channels = 1 (copied into R, G and B).  Bins below the
        horizon are stored as -1.  Values must be finite and non-negative: a negative one
        would read back as a missing measurement.
        """
        if n_channels not in (1, len(MERL_CHANNELS)):
            raise DataError(f"n_channels must be 1 or 3, got {n_channels!r}")
        wi, wo, _, above = _merl_grid()
        f = np.asarray(fn(wi[above], wo[above]), dtype=np.float64)
        m = int(above.sum())
        if n_channels == 1 and f.shape == (m,):
            f = f[:, None]
        if f.shape != (m, n_channels):
            raise DataError(f"fn returned shape {f.shape}, expected ({m}, {n_channels})")
        if not np.all(np.isfinite(f)):
            raise DataError(f"fn returned {int(np.sum(~np.isfinite(f)))} non-finite values")
        if np.any(f < 0):
            raise DataError(f"fn returned {int(np.sum(f < 0))} negative values")
        stored = np.full((MERL_BINS, len(MERL_CHANNELS)), -1.0)
        stored[above] = f / _SCALE
        return cls(np.ascontiguousarray(stored.T).reshape((len(MERL_CHANNELS),) + MERL_DIMS))

    def write(self, path) -> None:
        """Write a MERL .binary file, atomically; the exact inverse of read_merl."""
        if not np.all(np.isfinite(self.stored)):
            raise DataError("MerlTable.stored holds NaN or inf; read_merl would refuse the file")
        with atomic_output(path) as temporary:
            with open(temporary, "wb") as out:
                np.asarray(MERL_DIMS, dtype="<i4").tofile(out)
                np.ascontiguousarray(self.stored, dtype="<f8").tofile(out)


def read_merl(path) -> MerlTable:
    """Read and check a MERL .binary file; InputFileError (one line) if it is not sound.

    Checked: the file exists and is a readable regular file, the header holds exactly
    (90, 90, 180), the size is exactly 34,992,012 bytes, every number is finite, and at
    least one valid bin lies above the horizon.  Each check runs before anything large
    is allocated.
    """
    check_input_file(path, "a MERL .binary file")
    try:
        file = open(path, "rb")
    except OSError as error:
        raise InputFileError(path, f"cannot be opened ({error.strerror or error})") from None
    with file:
        size = os.fstat(file.fileno()).st_size
        if size == 0:
            raise InputFileError(path, f"empty file (a MERL .binary file has {MERL_FILE_BYTES:,} bytes)")
        if size < MERL_HEADER_BYTES:
            raise InputFileError(path, f"{size} bytes, shorter than the {MERL_HEADER_BYTES}-byte MERL header")
        header = file.read(MERL_HEADER_BYTES)
        dims = tuple(int(n) for n in np.frombuffer(header, dtype="<i4"))
        if dims != MERL_DIMS and tuple(int(n) for n in np.frombuffer(header, dtype=">i4")) == MERL_DIMS:
            raise InputFileError(
                path, f"byte-swapped header: {MERL_DIMS} written big-endian; MERL files are "
                f"little-endian throughout (swap the header and every float64 of the body)"
            )
        wrong = [
            f"{name} count is {n}, expected {expected}"
            for name, n, expected in zip(_DIM_NAMES, dims, MERL_DIMS) if n != expected
        ]
        if wrong:
            raise InputFileError(path, f"header dims {dims} are not {MERL_DIMS}: {'; '.join(wrong)}")
        if size != MERL_FILE_BYTES:
            kind = "truncated" if size < MERL_FILE_BYTES else "oversized"
            # A float32 body is the one mistake whose size alone gives it away.
            float32 = "; that is the size of a float32 body" if size == _FLOAT32_FILE_BYTES else ""
            raise InputFileError(
                path, f"{kind}: {size:,} bytes, expected {MERL_FILE_BYTES:,} "
                f"(12-byte header + 3 x 90 x 90 x 180 float64{float32})"
            )
        body = np.fromfile(file, dtype="<f8", count=len(MERL_CHANNELS) * MERL_BINS)
    if body.size != len(MERL_CHANNELS) * MERL_BINS:
        raise InputFileError(path, "truncated while being read (did the file change?)")
    stored = body.astype(np.float64, copy=False).reshape((len(MERL_CHANNELS),) + MERL_DIMS)
    if not np.all(np.isfinite(stored)):
        n_nan, n_inf = int(np.isnan(stored).sum()), int(np.isinf(stored).sum())
        raise InputFileError(path, f"{n_nan} NaN and {n_inf} infinite values in the table")
    table = MerlTable(stored, source=os.fspath(path))
    if not np.any(table.valid.reshape(-1) & _merl_grid()[3]):
        raise InputFileError(path, "no valid bin: every bin above the horizon is negative (marked missing)")
    return table

"""The one object that travels: BRDF samples in the local frame, with their measure."""
from __future__ import annotations

import dataclasses
import weakref
from typing import Any

import numpy as np

from ..errors import FitbrdfError

UNIT_TOLERANCE = 1e-6


def freeze(a: np.ndarray) -> np.ndarray:
    """a made read-only, with the array it is a view of (views taken of that earlier stay as
    they were: freeze arrays that nothing else has seen)."""
    view = a
    while isinstance(view, np.ndarray):
        view.setflags(write=False)
        view = view.base
    return a


def is_frozen(a: np.ndarray) -> bool:
    """Whether a and the array it is a view of are read-only."""
    while isinstance(a, np.ndarray):
        if a.flags.writeable:
            return False
        a = a.base
    return True


# (id, property) of read-only arrays that an earlier check found sound: the MERL grid's
# directions and measure, which every file's samples share, were checked again by every fit
# (28 ms of a 0.3 s fit).  The weak reference tells a live array from a new one at a reused id.
_SOUND: dict[tuple[int, str], weakref.ref] = {}


def _known_sound(a: np.ndarray, what: str) -> bool:
    ref = _SOUND.get((id(a), what))
    return ref is not None and ref() is a


def _remember_sound(a: np.ndarray, what: str) -> None:
    if is_frozen(a):
        key = (id(a), what)
        _SOUND[key] = weakref.ref(a, lambda _, key=key: _SOUND.pop(key, None))


@dataclasses.dataclass(frozen=True, eq=False)
class Samples:
    """Measured or tabulated BRDF values at direction pairs.

    wi, wo:  (N, 3) unit vectors in the local frame (z = normal), pointing away.
    value:   (N, C) f_r in `units` (1/sr), one column per channel.  Meaningless where
             `valid` is False (readers keep the raw number there, never a zero).
    weight:  (N,) the (wi, wo) measure each sample stands for, in sr^2, so that
             sum(weight * g) approximates the integral of g over dwi dwo.
    valid:   (N,) True where the sample is a real measurement.
    channels, units, source: what the columns are, their unit, where the data came from.
    attrs:   format-specific metadata (for example the MERL grid shape).
    """

    wi: np.ndarray
    wo: np.ndarray
    value: np.ndarray
    weight: np.ndarray
    valid: np.ndarray
    channels: tuple[str, ...] = ("R", "G", "B")
    units: str = "1/sr"
    source: str = ""
    attrs: dict[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        n = self.wi.shape[0] if self.wi.ndim == 2 else -1
        problems = []
        if self.wi.shape != (n, 3) or self.wo.shape != (n, 3):
            problems.append(f"wi and wo must be (N, 3), got {self.wi.shape} and {self.wo.shape}")
        elif self.value.ndim != 2 or self.value.shape[0] != n:
            problems.append(f"value must be (N, C) with N = {n}, got {self.value.shape}")
        elif self.weight.shape != (n,) or self.valid.shape != (n,):
            problems.append(f"weight and valid must be ({n},), got {self.weight.shape} and {self.valid.shape}")
        elif len(self.channels) != self.value.shape[1]:
            problems.append(f"{self.value.shape[1]} value columns but channels {self.channels}")
        elif self.valid.dtype != np.bool_:
            problems.append(f"valid must be boolean, got {self.valid.dtype}")
        if problems:
            raise FitbrdfError(f"{self.source or 'samples'}: {problems[0]}")

    @property
    def n(self) -> int:
        return self.wi.shape[0]

    @property
    def n_channels(self) -> int:
        return self.value.shape[1]

    @property
    def n_valid(self) -> int:
        return int(self.valid.sum())

    def check(self) -> None:
        """Refuse samples no fit can use: non-unit directions, non-finite data, no valid sample.

        Readers call this so that the message names the file.
        """
        name = self.source or "samples"
        for label, v in (("wi", self.wi), ("wo", self.wo)):
            if _known_sound(v, "unit"):
                continue
            squared = np.square(v) @ np.ones(v.shape[1])
            # A quick test where all is well (a MERL file: 3 million directions; NaN fails it),
            # the diagnosis after.
            if np.abs(squared - 1.0, out=squared).max(initial=0.0) <= UNIT_TOLERANCE:
                _remember_sound(v, "unit")
                continue
            if not np.all(np.isfinite(v)):
                raise FitbrdfError(f"{name}: {label} holds non-finite values")
            worst = np.max(np.abs(np.sqrt(np.square(v) @ np.ones(v.shape[1])) - 1.0), initial=0.0)
            if worst > UNIT_TOLERANCE:
                raise FitbrdfError(f"{name}: {label} are not unit vectors (|norm - 1| up to {worst:.3g})")
        if not _known_sound(self.weight, "measure"):
            if not np.all(np.isfinite(self.weight)) or np.any(self.weight < 0):
                raise FitbrdfError(f"{name}: weights must be finite and non-negative")
            _remember_sound(self.weight, "measure")
        # Whole-array first: per row, numpy's reduction is fifteen times slower.
        if not np.isfinite(self.value).all():
            bad = self.valid & ~np.all(np.isfinite(self.value), axis=1)
            if bad.any():
                raise FitbrdfError(f"{name}: {int(bad.sum())} valid samples hold NaN or inf values")
        if not self.valid.any():
            raise FitbrdfError(f"{name}: no valid sample")

    def select(self, index) -> "Samples":
        """A subset (boolean mask or integer index) with the same metadata; the samples
        themselves, uncopied, for a mask that keeps every sample."""
        index = np.asarray(index)
        if index.dtype == np.bool_:
            if index.shape == (self.n,) and index.all():
                return self
            index = np.flatnonzero(index)
        # take, not a[index]: rows of (N, 3) arrays six times faster (65,536 of a MERL file's: 3 ms -> 0.5 ms).
        return dataclasses.replace(self, **{name: np.take(getattr(self, name), index, axis=0)
                                            for name in ("wi", "wo", "value", "weight", "valid")})

    def only_valid(self) -> "Samples":
        return self.select(self.valid)

    def with_values(self, value) -> "Samples":
        return dataclasses.replace(self, value=np.asarray(value))

    def with_weight(self, weight) -> "Samples":
        return dataclasses.replace(self, weight=np.asarray(weight, dtype=float))

    def value_ranges(self) -> list[tuple[float, float]]:
        """(min, max) of each channel over the valid samples."""
        v = self.value[self.valid]
        return [(float(v[:, c].min()), float(v[:, c].max())) for c in range(self.n_channels)]

"""Multi-lobe fits: repeated lobes ordered by width, and lobes that add nothing reported.

Two lobes of one family are interchangeable, so a fit may return them in either order; sorting
them by width (narrowest first: 'ggx1' is the sharper lobe) makes labels mean the same thing
from fit to fit.  A lobe whose removal barely changes the loss, or that coincides with another
lobe of its family, is reported so that a user can drop it.
"""
from __future__ import annotations

import numpy as np

from ..models import LobeSum

# The parameter whose value ranks a family's lobes by width; +1 when larger is wider.
WIDTH_ORDER = {"alpha": 1, "m": 1, "roughness": 1, "sigma": 1, "n": -1, "B": -1}
_ANISOTROPIC_WIDTHS = {("alpha_x", "alpha_y"): 1, ("nu", "nv"): -1}
NEGLIGIBLE_SHARE = 1e-3
NEGLIGIBLE_LOSS_CHANGE = 1e-3
COINCIDENT_RATIO = 1.02


def width(lobe) -> float | None:
    """A number that grows with the lobe's width, or None if the family has no width."""
    # Means over channels: per-channel shapes ('ggx/separate') hold one width per channel.
    for name, sign in WIDTH_ORDER.items():
        if name in lobe.bounds:
            return float(np.mean(np.asarray(getattr(lobe, name)) ** sign))
    for names, sign in _ANISOTROPIC_WIDTHS.items():
        if all(n in lobe.bounds for n in names):
            return float(np.mean(np.sqrt(np.prod([np.asarray(getattr(lobe, n)) for n in names], axis=0)) ** sign))
    return None


def order_by_width(model: LobeSum) -> LobeSum:
    """The same material with each family's repeated lobes sorted narrowest first (labels kept)."""
    lobes = list(model.lobes)
    for cls in {type(lobe) for lobe in lobes}:
        slots = [i for i, lobe in enumerate(lobes) if type(lobe) is cls]
        widths = [width(lobes[i]) for i in slots]
        if len(slots) < 2 or any(w is None for w in widths):
            continue
        ordered = [lobes[slots[k]] for k in np.argsort(widths, kind="stable")]
        for slot, lobe in zip(slots, ordered):
            lobes[slot] = lobe
    return LobeSum(tuple(lobes), model.labels, model.spec)


def report(model: LobeSum, radiance, loss_without, loss_value: float) -> list[dict]:
    """Per lobe: its share of the reflected radiance under the sample measure, the loss without
    it, and a note when it adds nothing or coincides with another lobe of its family.

    radiance (L,) is each lobe's reflected radiance under the sample measure (any common
    factor), loss_without (L,) the fitted metric's error of the model without that lobe."""
    total = float(np.sum(radiance)) or 1.0
    out = []
    for k, (label, lobe) in enumerate(zip(model.labels, model.lobes)):
        entry = {"label": label, "share": float(radiance[k]) / total, "loss_without": float(loss_without[k]),
                 "note": ""}
        if len(model.lobes) > 1 and (entry["share"] < NEGLIGIBLE_SHARE
                                     or entry["loss_without"] <= loss_value * (1.0 + NEGLIGIBLE_LOSS_CHANGE)):
            entry["note"] = "adds nothing: the fit is as good without it"
        w_k = width(lobe)
        for j in range(k):
            other = model.lobes[j]
            w_j = width(other)
            # Of two coincident lobes one is redundant: none more when the other already is.
            if (type(other) is type(lobe) and w_k and w_j and not out[j]["note"]
                    and max(w_k, w_j) / min(w_k, w_j) < COINCIDENT_RATIO):
                entry["note"] = f"collapsed onto {model.labels[j]}: same width"
        out.append(entry)
    return out

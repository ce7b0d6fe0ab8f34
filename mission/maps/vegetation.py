"""Vegetation indices and their canopy threshold (Otsu), for multispectral and RGB cameras.

The threshold is fitted once on a sample of the whole raster and then applied
window by window, so every window of a large orthomosaic is cut at the same
value.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from mission.maps.ortho import Raster
from mission.maps.priority import PriorityError

INDEX_BANDS = {
    "ndvi": ("R", "NIR"),
    "ndre": ("RE", "NIR"),
    "exg": ("R", "G", "B"),
    "vari": ("R", "G", "B"),
    "gli": ("R", "G", "B"),
}


def vegetation_index(r: Raster, index: str) -> np.ndarray:
    """The index per pixel, NaN where undefined or invalid.

    ndvi, ndre: normalised differences with NIR. exg: excess green 2g - r - b on
    chromatic coordinates (each band over R + G + B), so brightness cancels.
    vari: (G - R) / (G + R - B), clipped to [-1, 1]. gli: (2G - R - B) / (2G + R + B).
    """
    d = r.data
    missing = [b for b in INDEX_BANDS[index] if b not in d]
    if missing:
        raise PriorityError(f"{r.path}: index {index} needs band(s) {','.join(missing)} (name them in --bands)")
    with np.errstate(invalid="ignore", divide="ignore"):
        if index in ("ndvi", "ndre"):
            red = d["RE"] if index == "ndre" else d["R"]
            vi = (d["NIR"] - red) / (d["NIR"] + red)
        elif index == "exg":
            R, G, B = d["R"], d["G"], d["B"]
            s = R + G + B
            vi = (2 * G - R - B) / s
        elif index == "vari":
            vi = np.clip((d["G"] - d["R"]) / (d["G"] + d["R"] - d["B"]), -1.0, 1.0)
        else:
            vi = (2 * d["G"] - d["R"] - d["B"]) / (2 * d["G"] + d["R"] + d["B"])
    return np.where(r.valid & np.isfinite(vi), vi, np.nan).astype(np.float32)


def otsu_threshold(values: np.ndarray, what: str) -> float:
    """Otsu's threshold of finite values, quantised to 256 levels between their 0.5 and 99.5 percentiles."""
    v = values[np.isfinite(values)]
    if v.size < 16:
        raise PriorityError(f"{what}: too few valid pixels for a vegetation index")
    lo, hi = np.percentile(v, [0.5, 99.5])
    if hi - lo < 0.02:
        raise PriorityError(f"{what}: no canopy found: the index is uniform ({np.median(v):.2f}), "
                            "nothing to tell canopy from ground")
    u8 = np.round((np.clip(v, lo, hi) - lo) / (hi - lo) * 255).astype(np.uint8).reshape(-1, 1)
    th, _ = cv2.threshold(u8, 0, 1, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    return float(lo + (th + 0.5) / 255 * (hi - lo))


@dataclass
class IndexSegmenter:
    """Canopy where the index exceeds one threshold (fitted on a sample of the raster)."""

    index: str
    threshold: float

    @classmethod
    def fit(cls, sample: Raster, index: str) -> IndexSegmenter:
        return cls(index, otsu_threshold(vegetation_index(sample, index), f"{sample.path} ({index})"))

    def __call__(self, r: Raster) -> np.ndarray:
        vi = vegetation_index(r, self.index)
        with np.errstate(invalid="ignore"):
            return (vi > self.threshold) & r.valid


def segment_index(r: Raster, index: str = "ndvi") -> np.ndarray:
    """Canopy of one raster by its own Otsu threshold."""
    return IndexSegmenter.fit(r, index)(r)

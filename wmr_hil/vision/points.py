"""Identified image points: what a detector or tracker hands to the camera process for PointTracks."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray


@dataclass(frozen=True)
class ImagePoints:
    """Point ids and their pixels (N, 2), OpenCV convention (u right, v down, pixel centres integer)."""

    ids: tuple[int, ...]
    uv: NDArray[np.float64] = field(repr=False)

    def __post_init__(self) -> None:
        uv = np.asarray(self.uv, dtype=np.float64).reshape(-1, 2)
        if uv.shape[0] != len(self.ids):
            raise ValueError(f"ImagePoints: {len(self.ids)} ids but {uv.shape[0]} pixels")
        object.__setattr__(self, "uv", uv)

    @classmethod
    def empty(cls) -> ImagePoints:
        return cls((), np.empty((0, 2)))

    def __len__(self) -> int:
        return len(self.ids)

    def subset(self, mask: ArrayLike) -> ImagePoints:
        """The points where boolean ``mask`` (N,) is true."""
        mask = np.asarray(mask, dtype=bool)
        return ImagePoints(tuple(i for i, k in zip(self.ids, mask, strict=True) if k), self.uv[mask])

    def lookup(self, ids: tuple[int, ...]) -> tuple[NDArray[np.bool_], NDArray[np.float64]]:
        """For each id of ``ids``: whether this set has it, and its pixel (NaN where missing)."""
        index = {i: k for k, i in enumerate(self.ids)}
        found = np.array([i in index for i in ids], dtype=bool)
        uv = np.full((len(ids), 2), np.nan)
        for k, i in enumerate(ids):
            if i in index:
                uv[k] = self.uv[index[i]]
        return found, uv

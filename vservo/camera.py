"""Pinhole camera intrinsics and pixel ↔ normalized image coordinates.

Normalized coordinates: x = (u − c_x)/f_x, y = (v − c_y)/f_y.
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class CameraIntrinsics:
    """Focal lengths and principal point in pixels, image size in pixels."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

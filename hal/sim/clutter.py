"""Clutter around the simulator's target (`SimScene(clutter=True)`, the trials' ``clutter`` scenario).

What a lab camera sees besides the target, laid out once from the scene's seed (its own stream) in the
target frame of the scene as built (`hal.sim.scene`: z along the target's normal):

- a textured table: a `PATCH` m square centred on the target, a smooth multi-octave noise texture
  (`noise_texture`, grey levels `TEXTURE_LEVELS`, lighter than a dark target, darker than white);
- distractors (`distractor_layout`) of the target's polarity (dark, grey `DISTRACTOR_GREY`) and size
  class: flat rectangles and ellipses on the table whose areas are the target's times `AREA_FACTORS`
  (two larger, two similar, two smaller), each at least `GAP` m from the target's outline and `SPACING`
  m from one another, within `REACH` m of it (so that they are in view around it);
- a tool in the image (`TOOL`, a polygon of image fractions, grey `TOOL_GREY`): a part of the gripper
  that the eye-in-hand camera always sees in its bottom-right corner, drawn at exact coverage over the
  image (it hides the background there; `SimScene.occluded` tells where, so that trial starts keep the
  target clear of it).
The light gradient of the scenario is an image effect (`ImageEffects.gradient`, `hal.sim.trials`).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

PATCH = 0.5
TEXTURE_PX = 1024
TEXTURE_LEVELS = (150.0, 235.0)
AREA_FACTORS = ((1.3, 1.8), (1.3, 1.8), (0.8, 1.05), (0.8, 1.05), (0.3, 0.5), (0.3, 0.5))
DISTRACTOR_GREY = (0.03, 0.12)
GAP, SPACING, REACH = 0.012, 0.006, 0.045
TOOL = np.array([[0.80, 1.02], [0.86, 0.82], [0.93, 0.74], [1.02, 0.76], [1.02, 1.02]])
TOOL_GREY = 130.0
_STEP = 0.002  # m, outline sampling of the distance test


@dataclass(frozen=True)
class Distractor:
    """A flat distractor: its convex outline (N, 2) in target-frame metres, counter-clockwise, and its grey in [0, 1]."""

    outline: np.ndarray
    grey: float


def noise_texture(rng: np.random.Generator, px: int = TEXTURE_PX) -> np.ndarray:
    """(px, px) uint8: octaves of uniform noise on 4…128-cell grids, each upsampled (bicubic) and weighted by
    its cell size, summed, stretched to `TEXTURE_LEVELS`."""
    total = np.zeros((px, px), np.float32)
    for cells in (4, 8, 16, 32, 64, 128):
        layer = rng.uniform(0.0, 1.0, (cells, cells)).astype(np.float32)
        total += cv2.resize(layer, (px, px), interpolation=cv2.INTER_CUBIC) / cells ** 0.7
    lo, hi = TEXTURE_LEVELS
    total = (total - total.min()) / max(float(np.ptp(total)), 1e-6)
    return np.clip(np.rint(lo + (hi - lo) * total), 0, 255).astype(np.uint8)


def _area(v: np.ndarray) -> float:
    w = np.roll(v, -1, axis=0)
    return 0.5 * float(np.sum(v[:, 0] * w[:, 1] - w[:, 0] * v[:, 1]))


def _dense(v: np.ndarray) -> np.ndarray:
    """The outline sampled every ≤ `_STEP` m along its edges."""
    out = []
    for a, b in zip(v, np.roll(v, -1, axis=0), strict=True):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / _STEP)))
        out.append(a + np.linspace(0.0, 1.0, n, endpoint=False)[:, None] * (b - a))
    return np.concatenate(out)


def clearance(a: np.ndarray, b: np.ndarray) -> float:
    """Distance between two polygons (to `_STEP`), 0 if they overlap."""
    pa, pb = _dense(a), _dense(b)
    for poly, pts in ((a, pb), (b, pa)):
        contour = poly.astype(np.float32).reshape(-1, 1, 2)
        if any(cv2.pointPolygonTest(contour, (float(x), float(y)), False) >= 0 for x, y in pts[::4]):
            return 0.0
    return float(np.sqrt(((pa[:, None, :] - pb[None, :, :]) ** 2).sum(-1)).min())


def _shape(rng: np.random.Generator, area: float) -> np.ndarray:
    """A rectangle (aspect 1…2.5) or an ellipse (24-gon, aspect 1…2) of `area`, centred on the origin, turned."""
    if rng.uniform() < 0.5:
        k = rng.uniform(1.0, 2.5)
        w, h = np.sqrt(area * k), np.sqrt(area / k)
        v = np.array([[w, h], [-w, h], [-w, -h], [w, -h]]) / 2
    else:
        k = rng.uniform(1.0, 2.0)
        t = np.linspace(0.0, 2 * np.pi, 24, endpoint=False)
        v = np.column_stack([np.cos(t), np.sin(t)]) * (np.sqrt(k), 1 / np.sqrt(k))
        v *= np.sqrt(area / abs(_area(v)))
    c, s = np.cos(phi := rng.uniform(0, np.pi)), np.sin(phi)
    return v @ np.array([[c, s], [-s, c]])


def distractor_layout(rng: np.random.Generator, target: np.ndarray, attempts: int = 300) -> list[Distractor]:
    """Distractors around the target outline `target` (N, 2) (module doc); one that finds no place within
    `attempts` draws is left out."""
    target = np.asarray(target, dtype=float)
    area = abs(_area(target))
    radius = float(np.linalg.norm(target, axis=1).max())
    placed: list[Distractor] = []
    for lo, hi in AREA_FACTORS:
        shape = _shape(rng, rng.uniform(lo, hi) * area)
        reach = radius + float(np.linalg.norm(shape, axis=1).max()) + REACH
        for _ in range(attempts):
            phi, r = rng.uniform(0.0, 2 * np.pi), rng.uniform(0.0, reach)
            v = shape + r * np.array([np.cos(phi), np.sin(phi)])
            gap = clearance(v, target)
            if GAP <= gap <= REACH and all(clearance(v, d.outline) >= SPACING for d in placed):
                placed.append(Distractor(v, float(rng.uniform(*DISTRACTOR_GREY))))
                break
    return placed

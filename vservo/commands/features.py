"""`vservo features IMAGE`: the moment features of one image (and optionally a plot of the segmentation).

Without --intrinsics the camera is a 60° horizontal field of view pinhole with square pixels
and the principal point at the image centre (`CameraIntrinsics.from_fov(W, H, 60)`).
"""
from __future__ import annotations

import math

import cv2
import numpy as np

from rigmodel.camera import CameraIntrinsics
from vservo.cli import add_json_flag
from vservo.features import extract_features, find_region, check_image

DEFAULT_HFOV_DEG = 60.0


def register(sub):
    p = sub.add_parser("features", help="image-moment features (centroid, area, orientation) of one image")
    p.add_argument("image", help="image file (any format OpenCV reads)")
    p.add_argument("--intrinsics", help="fx,fy,cx,cy in pixels (default: 60° horizontal field of view)")
    pol = p.add_mutually_exclusive_group()
    pol.add_argument("--dark", dest="polarity", action="store_const", const="dark", help="dark target (default)")
    pol.add_argument("--light", dest="polarity", action="store_const", const="light", help="light target")
    p.add_argument("--plot", metavar="F.png", help="draw the segmentation, centroid and axis over the image")
    add_json_flag(p)
    p.set_defaults(func=run, polarity="dark")


def parse_intrinsics(text: str | None, width: int, height: int) -> CameraIntrinsics:
    """--intrinsics fx,fy,cx,cy for a width×height image (default: 60° horizontal field of view)."""
    if text is None:
        return CameraIntrinsics.from_fov(width, height, DEFAULT_HFOV_DEG)
    try:
        fx, fy, cx, cy = (float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"--intrinsics must be four numbers fx,fy,cx,cy, got {text!r}") from None
    return CameraIntrinsics(fx, fy, cx, cy, width, height)


def _plot(path: str, image: np.ndarray, intr: CameraIntrinsics, polarity: str, feats) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(intr.width / 100, intr.height / 100), dpi=100)
    shown = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    ax.imshow(shown, cmap="gray", vmin=0, vmax=255)
    checked, _ = check_image(image)
    region = find_region(intr.undistort_image(checked), polarity=polarity) if checked is not None else None
    if region is not None and region.mask is not None:
        h, w = region.mask.shape
        ax.contour(np.arange(w) + region.x0, np.arange(h) + region.y0, region.mask, levels=[0.5], colors="lime")
    if feats.valid:
        u, v = feats.centroid_px
        r = 0.5 * math.sqrt(feats.m00)
        du, dv = r * math.cos(feats.alpha) * intr.fx / intr.fy, r * math.sin(feats.alpha)
        ax.plot([u - du, u + du], [v - dv, v + dv], "r-", lw=1.5)
        ax.plot(u, v, "r+", ms=12)
    ax.set_title(f"α = {math.degrees(feats.alpha):.2f}°" if feats.valid else feats.reason, fontsize=8)
    ax.axis("off")
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)


def run(args):
    image = cv2.imread(args.image, cv2.IMREAD_UNCHANGED)
    if image is None:
        raise OSError(f"cannot read image {args.image!r}")
    intr = parse_intrinsics(args.intrinsics, image.shape[1], image.shape[0])
    feats = extract_features(image, intr, polarity=args.polarity)
    if args.plot:
        _plot(args.plot, image, intr, args.polarity, feats)
    result = {"image": args.image, "intrinsics": intr.to_dict(), "polarity": args.polarity,
              "features": feats.to_dict()}
    if feats.valid:
        args.text = (f"{args.image}: x_g = {feats.xg:+.5f}, y_g = {feats.yg:+.5f}, a = {feats.a:.6f}, "
                     f"α = {math.degrees(feats.alpha):+.3f}°  (centroid {feats.centroid_px[0]:.2f}, "
                     f"{feats.centroid_px[1]:.2f} px, area {feats.m00:.0f} px)")
    else:
        args.text = f"{args.image}: no valid features: {feats.reason}"
    return result

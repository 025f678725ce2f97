"""`vservo features IMAGE`: the moment features of one image (and optionally a plot of the segmentation).

Without --intrinsics the camera is a 60° horizontal field of view pinhole with square pixels
and the principal point at the image centre (`CameraIntrinsics.from_fov(W, H, 60)`).
The image is read defensively (`vservo.safe_io.read_image`): PNG, JPEG, BMP, PNM or WebP,
its size checked from the header against `--max-image-pixels` before it is decoded.  With --json the
features of an image without a target are null (strict JSON), and "reason" says why.  The parser
imports no numpy or OpenCV: `run` does.
"""
from __future__ import annotations

import math

from vservo.cli import add_json_flag
from vservo.cli_types import (
    PLOT_SUFFIXES,
    HelpFormatter,
    add_force_flag,
    add_image_limit_argument,
    check_intrinsics,
    image_limits,
    output_path,
)

DEFAULT_HFOV_DEG = 60.0
BORDER_REASON = "touches the image border"


def register(sub):
    p = sub.add_parser("features", help="image-moment features (centroid, area, orientation) of one image",
                       formatter_class=HelpFormatter, description=__doc__.splitlines()[0])
    p.add_argument("image", help="image file: PNG, JPEG, BMP, PNM or WebP")
    p.add_argument("--intrinsics", metavar="FILE|fx,fy,cx,cy",
                   help="calibration file (OpenCV YAML/XML, ROS camera_info) or fx,fy,cx,cy in pixels "
                        "(default: 60° horizontal field of view, centred)")
    pol = p.add_mutually_exclusive_group()
    pol.add_argument("--dark", dest="polarity", action="store_const", const="dark",
                     help="the target is darker than the background (default)")
    pol.add_argument("--light", dest="polarity", action="store_const", const="light",
                     help="the target is lighter than the background")
    p.add_argument("--plot", type=output_path(PLOT_SUFFIXES), metavar="F.png",
                   help="draw the segmentation, centroid and axis over the image (.png, .pdf, .svg, …)")
    add_force_flag(p)
    add_image_limit_argument(p)
    add_json_flag(p)
    p.set_defaults(func=run, polarity="dark")


def parse_intrinsics(text: str | None, width: int, height: int):
    """--intrinsics (a calibration file or fx,fy,cx,cy) for a width×height image, checked by
    `vservo.cli_types.check_intrinsics`; None: a 60° horizontal field of view, centred."""
    from rigmodel.camera import CameraIntrinsics
    if text is None:
        return CameraIntrinsics.from_fov(width, height, DEFAULT_HFOV_DEG)
    from rigmodel.calibration_files import parse_intrinsics as parse
    try:
        intr = parse(text, width, height)
    except FileNotFoundError as exc:
        raise ValueError(str(exc)) from None
    except ValueError as exc:
        raise ValueError(f"--intrinsics {text}: {exc}") from None
    check_intrinsics(intr, f"--intrinsics {text}")
    return intr


def _plot(path, image, intr, polarity: str, feats) -> None:
    import cv2
    import matplotlib
    import numpy as np

    from vservo.features import check_image, find_region
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(min(intr.width, 4000) / 100, min(intr.height, 4000) / 100), dpi=100)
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


def _reason(feats, image, intr, polarity: str) -> str:
    """Why there are no features; when the region touches the border but the other polarity
    finds a target, the background was taken for the target: say the polarity is probably wrong."""
    from vservo.features import extract_features
    if BORDER_REASON not in feats.reason:
        return feats.reason
    other = "light" if polarity == "dark" else "dark"
    if extract_features(image, intr, polarity=other).valid:
        return (f"{feats.reason} — with --{other} a target is found: the polarity is probably wrong "
                f"(the {polarity} region is the background)")
    return feats.reason


def run(args):
    from vservo.features import extract_features
    from vservo.safe_io import read_image

    image = read_image(args.image, image_limits(args))
    intr = parse_intrinsics(args.intrinsics, image.shape[1], image.shape[0])
    feats = extract_features(image, intr, polarity=args.polarity)
    if args.plot:
        _plot(args.plot, image, intr, args.polarity, feats)
    reason = "" if feats.valid else _reason(feats, image, intr, args.polarity)
    result = {"image": args.image, "intrinsics": intr.to_dict(), "polarity": args.polarity,
              "features": {**feats.to_dict(), "reason": reason}}
    if feats.valid:
        args.text = (f"{args.image}: x_g = {feats.xg:+.5f}, y_g = {feats.yg:+.5f}, a = {feats.a:.6f}, "
                     f"α = {math.degrees(feats.alpha):+.3f}°  (centroid {feats.centroid_px[0]:.2f}, "
                     f"{feats.centroid_px[1]:.2f} px, area {feats.m00:.0f} px)")
    else:
        args.text = f"{args.image}: no valid features: {reason}"
    return result

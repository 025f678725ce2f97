"""`vservo features IMAGE`: the moment features of one image (and optionally a plot of the segmentation).

Without --target the features are `vservo.vision.features.extract_features`' (the one dominant region of the
polarity); with `--target SPEC` (`vservo.vision.targets.parse_target`: region[:dark|light], dots:N[:dark|light],
apriltag:FAMILY[:ID], aruco:DICT[:ID]) they are that target's, acquired from `--roi X,Y,W,H` (pixels) when
given, else by matching the reference's features, else as the only candidate.  A tag target also lists
every tag of its family in view ("targets": id, corners_px, T_camera_tag with `--tag-size` and
`--intrinsics`, centroid_px, area_px, alpha_deg).

With `--reference REF_IMAGE` (same size) α is the rotation of the target from REF_IMAGE to IMAGE, in image
axes (positive clockwise on the screen): over the whole turn, in (−180°, 180°], from the third-order
moments (`vservo.vision.features.full_turn_alpha`) or a tag's corners, or modulo 180° (in (−90°, 90°]) when the
target is centrally symmetric ("alpha_turn": "full" or "half"); "features.symmetric" is the image's own
third-order test and "alpha_image_deg" its orientation modulo 180°.

Without --intrinsics the camera is a 60° horizontal field of view pinhole with square pixels
and the principal point at the image centre (`CameraIntrinsics.from_fov(W, H, 60)`).
The image is read defensively (`vservo.outputs.safe_io.read_image`): PNG, JPEG, BMP, PNM or WebP,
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
    add_target_arguments,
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
    add_target_arguments(p, absent="the dominant region of the polarity, not tracked")
    p.add_argument("--reference", metavar="REF_IMAGE",
                   help="report α as the rotation of the target from this image (same size) to IMAGE, over the "
                        "whole turn when the target is not centrally symmetric")
    p.add_argument("--plot", type=output_path(PLOT_SUFFIXES), metavar="F.png",
                   help="draw the segmentation, centroid and axis over the image (.png, .pdf, .svg, …)")
    add_force_flag(p)
    add_image_limit_argument(p)
    add_json_flag(p)
    p.set_defaults(func=run, polarity=None)


def parse_intrinsics(text: str | None, width: int, height: int):
    """--intrinsics (a calibration file or fx,fy,cx,cy) for a width×height image, checked by meaning
    (`rigmodel.camera.implausible`, applied by the parser); None: a 60° horizontal field of view, centred."""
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
    return intr


def _plot(path, image, intr, polarity: str, feats, segmentation: bool = True) -> None:
    import cv2
    import matplotlib
    import numpy as np

    from vservo.vision.features import check_image, find_region
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(min(intr.width, 4000) / 100, min(intr.height, 4000) / 100), dpi=100)
    shown = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    ax.imshow(shown, cmap="gray", vmin=0, vmax=255)
    checked, _ = check_image(image)
    region = (find_region(intr.undistort_image(checked), polarity=polarity)
              if checked is not None and segmentation else None)
    if feats.corners_px is not None:
        pts = np.vstack([feats.corners_px, feats.corners_px[:1]])
        ax.plot(pts[:, 0], pts[:, 1], "-", color="lime", lw=1)
    elif feats.bbox is not None and not segmentation:
        x, y, w, h = feats.bbox
        ax.plot([x, x + w, x + w, x, x], [y, y, y + h, y + h, y], "-", color="lime", lw=1)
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
    from vservo.vision.features import extract_features
    if BORDER_REASON not in feats.reason:
        return feats.reason
    other = "light" if polarity == "dark" else "dark"
    if extract_features(image, intr, polarity=other).valid:
        return (f"{feats.reason} — with --{other} a target is found: the polarity is probably wrong "
                f"(the {polarity} region is the background)")
    return feats.reason


def _read_image(path: str, args, what: str):
    from vservo.outputs.safe_io import read_image
    return read_image(path, image_limits(args), what=what)


def _rotation(feats, ref) -> tuple[float, str]:
    """(the rotation θ of the target from `ref` to `feats`, radians, and "full" or "half"): a tag's from its
    corners over the whole turn; a region's by `full_turn_alpha` (half a turn when either is symmetric)."""
    import numpy as np

    from vservo.vision.features import full_turn_alpha, wrap_half_pi
    if not (feats.valid and ref.valid):
        return math.nan, "half"
    if feats.tag_id is not None and feats.corners_px is not None and ref.corners_px is not None:
        def heading(c):
            d = (c[1] - c[0]) + (c[2] - c[3])
            return math.atan2(d[1], d[0])
        theta = heading(np.asarray(feats.corners_px)) - heading(np.asarray(ref.corners_px))
        return math.pi - (math.pi - theta) % (2 * math.pi), "full"
    theta = full_turn_alpha(feats, ref) - ref.alpha
    full = feats.symmetric is False and ref.symmetric is False
    return (theta if full else float(wrap_half_pi(theta))), ("full" if full else "half")


def _tag_entry(tag, intr) -> dict:
    from vservo.vision.markers import tag_features
    f = tag_features(tag, intr)
    return {**tag.to_dict(), "centroid_px": list(f.centroid_px) if f.valid else None,
            "area_px": f.m00 if f.valid else None, "alpha_deg": math.degrees(f.alpha) if f.valid else None}


def _make_target(args, image, intr, reference):
    """The --target (with --roi, --tag-size, the polarity) checked by meaning; None without --target/--roi."""
    from vservo.vision.targets import DEFAULT_SPEC, check_roi, parse_roi, parse_target
    roi = None
    if args.roi is not None:
        try:
            roi = parse_roi(args.roi)
            check_roi(roi, image.shape[1], image.shape[0])
        except ValueError as exc:
            raise ValueError(f"--roi: {exc}") from None
    if args.target is None and args.tag_size is not None:
        raise ValueError("--tag-size applies to a tag target: give --target apriltag:FAMILY[:ID] or aruco:DICT[:ID]")
    if args.target is None and roi is None:
        return None
    spec = args.target or DEFAULT_SPEC
    if args.tag_size is not None and args.intrinsics is None:
        raise ValueError("--tag-size: a tag's pose needs the camera's --intrinsics (its focal lengths)")
    try:
        return parse_target(spec, polarity=args.polarity, roi=roi, tag_size=args.tag_size, reference=reference)
    except ValueError as exc:
        raise ValueError(f"--target: {exc}") from None


def run(args):
    from dataclasses import replace

    from vservo.vision.features import extract_features

    image = _read_image(args.image, args, "image")
    intr = parse_intrinsics(args.intrinsics, image.shape[1], image.shape[0])
    polarity = args.polarity or "dark"
    ref_feats = None
    if args.reference is not None:
        ref_image = _read_image(args.reference, args, "reference image")
        if ref_image.shape[:2] != image.shape[:2]:
            raise ValueError(f"--reference {args.reference} is {ref_image.shape[1]}×{ref_image.shape[0]} but "
                             f"{args.image} is {image.shape[1]}×{image.shape[0]}: give a view from the same camera")
        ref_target = _make_target(_without_roi(args), ref_image, intr, None)
        ref_feats = (extract_features(ref_image, intr, polarity=polarity) if ref_target is None
                     else ref_target.measure(ref_image, intr))
        if not ref_feats.valid:
            raise ValueError(f"--reference {args.reference}: no usable target ({ref_feats.reason})")
    target = _make_target(args, image, intr, ref_feats)
    feats = extract_features(image, intr, polarity=polarity) if target is None else target.measure(image, intr)
    if args.plot:
        _plot(args.plot, image, intr, polarity, feats, segmentation=target is None)
    reason = "" if feats.valid else (_reason(feats, image, intr, polarity)
                                     if target is None or target.spec.startswith("region") else feats.reason)
    is_tag = target is not None and hasattr(target, "detect")
    result = {"image": args.image, "intrinsics": intr.to_dict(), "polarity": None if is_tag else polarity,
              "target": None if target is None else target.spec}
    shown = feats
    if ref_feats is not None:
        theta, turn = _rotation(feats, ref_feats)
        shown = replace(feats, alpha=theta)
        result.update(reference={"image": args.reference, "features": ref_feats.to_dict()}, alpha_turn=turn,
                      alpha_image_deg=math.degrees(feats.alpha))
    result["features"] = {**shown.to_dict(), "reason": reason}
    if is_tag:
        result["targets"] = [_tag_entry(tag, intr) for tag in target.detect(image, intr)]
    if feats.valid:
        what = "rotation from the reference" if ref_feats is not None else "α"
        turn = "" if ref_feats is None else f" ({result['alpha_turn']} turn)"
        args.text = (f"{args.image}: x_g = {feats.xg:+.5f}, y_g = {feats.yg:+.5f}, a = {feats.a:.6f}, "
                     f"{what} = {math.degrees(shown.alpha):+.3f}°{turn}  (centroid {feats.centroid_px[0]:.2f}, "
                     f"{feats.centroid_px[1]:.2f} px, area {feats.m00:.0f} px)")
    else:
        args.text = f"{args.image}: no valid features: {reason}"
    if "targets" in result:
        lines = [f"  tag {t['id']}: centroid ({t['centroid_px'][0]:.2f}, {t['centroid_px'][1]:.2f}) px"
                 + ("" if t["T_camera_tag"] is None else
                    f", at ({', '.join(f'{row[3]:+.4f}' for row in t['T_camera_tag'][:3])}) m")
                 for t in result["targets"]]
        args.text += f"\n{len(lines)} {target.spec.split(':')[0]} tag(s) in view" + "".join("\n" + x for x in lines)
    return result


def _without_roi(args):
    """`args` without --roi (which locates the target in IMAGE, not in the reference)."""
    import argparse
    return argparse.Namespace(**{**vars(args), "roi": None})

"""`vservo calibrate camera|hand-eye`: calibrate the camera and its mount from board images.

    vservo calibrate camera --images DIR --pattern chessboard:COLSxROWS:SQUARE_M [--out camera.yaml]
                            [--format opencv|ros] [--plot F.png] [--zero-tangent-dist] [--k3] [--json]
    vservo calibrate hand-eye --images DIR [--poses DIR/poses.json] --pattern … --intrinsics camera.yaml
                              [--method tsai|park|horaud|andreff|daniilidis] [--out hand_eye.json]
                              [--plot F.png] [--json]

DIR holds the views (PNG, JPEG, BMP, PNM or WebP), taken in sorted file-name order; for the
hand–eye, poses.json holds one flange pose per image in that order (`{"T_base_flange": [4×4,
…]}`, metres) — the layout `vservo capture` writes.  COLSxROWS counts inner corners; a
ChArUco board is `charuco:COLSxROWS:SQUARE_M:MARKER_M[:DICT]`.  Images where the board is
not found are named, skipped and reported; fewer usable views than the method needs, or a
pose count that is not the image count, is an error.  The algorithms are OpenCV's
(`vservo.vision.calibration`).  The camera's distortion model is k1, k2, p1, p2 by default, as ROS's
camera_calibration estimates it (`--zero-tangent-dist` fixes p1 = p2 = 0, `--k3` frees k3);
every estimated term is printed with its standard deviation, and a term the views do not
identify is named (`vservo.vision.calibration.identifiability`).  `--out` files are what
`--intrinsics` and `--hand-eye` read: OpenCV FileStorage, or with `--format ros` ROS
camera_info YAML.  Output paths are checked before any work.

The hand–eye's `--robot` (with `--base-link`, `--tip-link`; default the PowerCube) is the arm the views were
taken on: its tip link is the "flange" of the poses.  It is refused when DIR/capture.json (`vservo capture`)
records another arm, and the result is compared with the arm's built-in mount (`from_nominal`: how far the
calibrated camera lies from it, mm and degrees).
"""
from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from rigmodel.calibration_files import (
    load_flange_poses,
    load_intrinsics,
    save_camera_info,
    save_hand_eye,
    save_intrinsics,
)
from rigmodel.camera import implausible
from vservo.cli import add_json_flag
from vservo.cli_types import (
    add_force_flag,
    add_image_limit_argument,
    add_robot_arguments,
    check_outputs,
    image_limits,
    output_path,
)
from vservo.outputs.safe_io import DEFAULT_IMAGE_LIMITS, IMAGE_FORMATS, ImageLimits, read_image
from vservo.vision.calibration import (
    HAND_EYE_METHODS,
    MIN_HAND_EYE_VIEWS,
    Pattern,
    board_pose,
    calibrate_camera,
    calibrate_hand_eye,
    detect_all,
    plot_camera_calibration,
    plot_hand_eye,
    require_views,
)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".pgm", ".ppm", ".pnm", ".webp")
PLOT_SUFFIXES = (".png", ".pdf", ".svg")
#: --format → (what it writes, the suffixes it takes)
FORMATS = {"opencv": (save_intrinsics, (".yaml", ".yml", ".xml")), "ros": (save_camera_info, (".yaml", ".yml"))}
MAX_IMAGES = 1000


def pattern_arg(text: str) -> Pattern:
    """argparse type of --pattern (`Pattern.parse`)."""
    try:
        return Pattern.parse(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def register(sub):
    p = sub.add_parser("calibrate", help="camera intrinsics or hand-eye mount from images of a calibration board")
    targets = p.add_subparsers(dest="target", required=True, metavar="camera|hand-eye")

    c = targets.add_parser("camera", help="intrinsics and lens distortion (cv2.calibrateCamera)")
    _common(c)
    c.add_argument("--out", type=output_path((".yaml", ".yml", ".xml")), metavar="camera.yaml",
                   help="write the intrinsics (what --intrinsics reads)")
    c.add_argument("--format", choices=tuple(FORMATS), default="opencv",
                   help="--out as OpenCV FileStorage (camera_matrix, distortion_coefficients, image_width, "
                        "image_height; .yaml/.yml/.xml) or ROS camera_info YAML (default opencv)")
    c.add_argument("--plot", type=output_path(PLOT_SUFFIXES), metavar="F.png",
                   help="detected corners with their residual vectors, and the error per view")
    c.add_argument("--zero-tangent-dist", action="store_true",
                   help="fix the tangential terms p1 = p2 = 0 (default: estimate k1, k2, p1, p2)")
    c.add_argument("--k3", action="store_true", help="also estimate the radial term k3")
    c.set_defaults(func=run_camera, target_parser=c)

    h = targets.add_parser("hand-eye", help="T_flange_camera of an eye-in-hand camera (cv2.calibrateHandEye)")
    _common(h)
    h.add_argument("--poses", metavar="poses.json", help='{"T_base_flange": [4×4, …]}, one per image in sorted '
                   "file-name order, metres (default: DIR/poses.json)")
    h.add_argument("--intrinsics", required=True, metavar="camera.yaml",
                   help="the camera's calibration (OpenCV FileStorage or ROS camera_info)")
    h.add_argument("--method", choices=tuple(HAND_EYE_METHODS), default="tsai", help="OpenCV's solver (default tsai)")
    h.add_argument("--out", type=output_path((".json",)), metavar="hand_eye.json",
                   help='write {"T_flange_camera": 4×4} (what --hand-eye reads)')
    h.add_argument("--plot", type=output_path(PLOT_SUFFIXES), metavar="F.png",
                   help="the consistency residuals per view (translation mm, rotation degrees)")
    add_robot_arguments(h)
    h.set_defaults(func=run_hand_eye, target_parser=h)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--images", required=True, metavar="DIR", help="folder of board images (sorted by file name)")
    p.add_argument("--pattern", required=True, type=pattern_arg, metavar="chessboard:COLSxROWS:SQUARE_M",
                   help="the board: COLSxROWS inner corners, square side in metres "
                        "(or charuco:COLSxROWS:SQUARE_M:MARKER_M[:DICT])")
    add_image_limit_argument(p)
    add_force_flag(p)
    add_json_flag(p)
    p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help=argparse.SUPPRESS)
    p.add_argument("-v", "--verbose", action="count", default=argparse.SUPPRESS, help=argparse.SUPPRESS)


def load_views(directory, limits: ImageLimits = DEFAULT_IMAGE_LIMITS) -> list[tuple[str, np.ndarray]]:
    """(file name, image) of every image in `directory`, sorted by file name, all of one size."""
    if not str(directory):
        raise ValueError("--images '': an empty folder name")
    directory = Path(directory)
    if not directory.is_dir():
        raise ValueError(f"--images {directory}: no such folder")
    files = sorted(f for f in directory.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES and f.is_file())
    if not files:
        raise ValueError(f"--images {directory}: no images ({', '.join(IMAGE_FORMATS)})")
    if len(files) > MAX_IMAGES:
        raise ValueError(f"--images {directory}: {len(files)} images, more than {MAX_IMAGES}")
    views = [(f.name, read_image(f, limits, what="calibration image")) for f in files]
    sizes = sorted({(im.shape[1], im.shape[0]) for _, im in views})
    if len(sizes) > 1:
        raise ValueError(f"--images {directory}: images of different sizes {', '.join(f'{w}×{h}' for w, h in sizes)}")
    return views


def _detections(args):
    views = load_views(args.images, image_limits(args))
    detections, missing = detect_all(views, args.pattern)
    h, w = views[0][1].shape[:2]
    return views, detections, missing, (w, h)


def run_camera(args) -> dict:
    check_outputs(args.target_parser, args)
    save, suffixes = FORMATS[args.format]
    if args.out and args.out.suffix.lower() not in suffixes:
        raise ValueError(f"--out {args.out}: --format {args.format} is written as {' or '.join(suffixes)}")
    views, detections, missing, size = _detections(args)
    calib = calibrate_camera(detections, size, tangential=not args.zero_tangent_dist, k3=args.k3, missing=missing)
    problem = implausible(calib.intrinsics)
    if problem is not None and args.out:
        raise ValueError(f"the calibration is no lens's, so --intrinsics would refuse it: {problem[1]}; nothing "
                         f"written to {args.out}: estimate fewer terms (without --k3) or add views nearer the "
                         "image's edges")
    if args.out:
        save(args.out, calib.intrinsics)
    if args.plot:
        plot_camera_calibration(calib, detections, args.plot)
    result = {"pattern": str(args.pattern), "images": len(views), "used": len(detections), "not_found": missing,
              **calib.to_dict(), "out": args.out, "format": args.format, "plot": args.plot}
    args.text = _camera_text(result)
    return result


def _camera_text(r: dict) -> str:
    lines = [f"camera calibration from {r['used']} of {r['images']} images ({r['pattern']}, "
             f"{r['width']}×{r['height']} px, distortion model {', '.join(r['model'])})",
             "  " + "  ".join(f"{n} {r[n]:.3f} ± {r['std'][n]:.3f}" for n in ("fx", "fy", "cx", "cy")) + " px (± 1σ)",
             "  distortion " + ", ".join(
                 f"{n} {c:.5g}" + (f" ± {r['std'][n]:.2g}" if n in r["std"] else " (fixed)")
                 for n, c in zip(("k1", "k2", "p1", "p2", "k3"), r["distortion"])),
             f"  reprojection RMS {r['rms_px']:.3f} px"]
    lines += [f"  {n} is not identifiable from these views: {why}" for n, why in r["unidentified"].items()]
    for v in r["views"]:
        lines.append(f"    {v['image']}: RMS {v['rms_px']:.3f} px, max {v['max_px']:.3f} px"
                     + ("  OUTLIER" if v["outlier"] else ""))
    if r["outliers"]:
        lines.append(f"  outlier views (consider removing them): {', '.join(r['outliers'])}")
    if r["not_found"]:
        lines.append(f"  board not found, skipped: {', '.join(r['not_found'])}")
    if r["out"]:
        lines.append(f"  intrinsics written to {r['out']}" + (" (ROS camera_info)" if r["format"] == "ros" else ""))
    if r["plot"]:
        lines.append(f"  plot written to {r['plot']}")
    return "\n".join(lines)


def _captured_on(images, arm) -> None:
    """ValueError when images/capture.json (`vservo capture`) records another arm than `arm`."""
    from vservo.outputs.safe_io import load_json
    meta_path = Path(images) / "capture.json"
    meta = load_json(meta_path, what="capture record") if meta_path.is_file() else {}
    recorded = meta.get("robot") if isinstance(meta, dict) else None
    if recorded is not None and recorded != arm.name:
        raise ValueError(f"--robot {arm.name}: the views in {images} were captured on {recorded} ({meta_path}); "
                         f"give --robot {recorded}")


def from_nominal(T, nominal) -> dict:
    """How far the calibrated mount T lies from the `nominal` one: ‖t − t_nominal‖ (mm) and the angle of
    R_nominalᵀ R (degrees)."""
    T, nominal = np.asarray(T), np.asarray(nominal)
    cos = (np.trace(nominal[:3, :3].T @ T[:3, :3]) - 1) / 2
    return {"mm": float(1e3 * np.linalg.norm(T[:3, 3] - nominal[:3, 3])),
            "deg": math.degrees(math.acos(np.clip(cos, -1.0, 1.0)))}


def run_hand_eye(args) -> dict:
    from vservo.commands.arm_option import load_robot
    check_outputs(args.target_parser, args)
    arm = load_robot(args)
    _captured_on(args.images, arm)
    pattern = args.pattern
    if not pattern.unambiguous:
        raise ValueError(f"--pattern {pattern}: COLS + ROWS is even, so the board looks the same turned by 180° and "
                         "its pose is ambiguous; use one odd and one even count (e.g. 9x6) or a ChArUco board")
    intr = load_intrinsics(args.intrinsics)
    poses_path = Path(args.poses) if args.poses else Path(args.images) / "poses.json"
    if not poses_path.exists():
        raise ValueError(f"--poses {poses_path}: no such file (one flange pose per image, as vservo capture writes)")
    flanges = load_flange_poses(poses_path)
    views, detections, missing, size = _detections(args)
    if len(flanges) != len(views):
        raise ValueError(f"{poses_path} holds {len(flanges)} flange poses but {args.images} has {len(views)} images; "
                         "there must be one pose per image, in sorted file-name order")
    if size != (intr.width, intr.height):
        raise ValueError(f"--intrinsics {args.intrinsics} is for {intr.width}×{intr.height} images, "
                         f"the images are {size[0]}×{size[1]}")
    require_views(detections, missing, MIN_HAND_EYE_VIEWS, "hand-eye calibration")
    by_name = dict(zip((name for name, _ in views), flanges, strict=True))
    boards = [board_pose(d, intr) for d in detections]
    calib = calibrate_hand_eye([by_name[d.name] for d in detections], boards, method=args.method,
                               names=[d.name for d in detections])
    if args.out:
        save_hand_eye(args.out, calib.T_flange_camera)
    if args.plot:
        plot_hand_eye(calib, args.plot)
    result = {"robot": arm.name, "pattern": str(pattern), "images": len(views), "used": len(detections),
              "not_found": missing, "intrinsics": str(args.intrinsics), "poses": str(poses_path), **calib.to_dict(),
              "from_nominal": from_nominal(calib.T_flange_camera, arm.hand_eye), "out": args.out, "plot": args.plot}
    args.text = _hand_eye_text(result)
    return result


def _hand_eye_text(r: dict) -> str:
    T = np.asarray(r["T_flange_camera"])
    angle = math.degrees(math.acos(np.clip((np.trace(T[:3, :3]) - 1) / 2, -1.0, 1.0)))
    c = r["consistency"]
    lines = [f"hand-eye calibration ({r['method']}) of {r['robot']} from {r['used']} of {r['images']} views "
             f"({r['pattern']})",
             "  T_flange_camera:"]
    lines += ["    [" + ", ".join(f"{v:+.6f}" for v in row) + "]" for row in T]
    lines += [f"  camera {1e3 * np.linalg.norm(T[:3, 3]):.2f} mm from the flange origin, turned {angle:.2f}°; "
              f"{r['from_nominal']['mm']:.2f} mm and {r['from_nominal']['deg']:.2f}° from the arm's built-in mount",
              f"  consistency (the board's pose in the base over all views): RMS {c['rms_mm']:.3f} mm "
              f"(max {c['max_mm']:.3f}), RMS {c['rms_deg']:.3f}° (max {c['max_deg']:.3f})"]
    lines += [f"    {v['image']}: {v['mm']:.3f} mm, {v['deg']:.3f}°" for v in c["per_view"]]
    if r["not_found"]:
        lines.append(f"  board not found, skipped: {', '.join(r['not_found'])}")
    if r["out"]:
        lines.append(f"  hand-eye written to {r['out']}")
    if r["plot"]:
        lines.append(f"  plot written to {r['plot']}")
    return "\n".join(lines)

"""`vservo track SOURCE --target SPEC`: the front end alone on a stream, frame by frame — does the camera see the target?

SOURCE is a folder of images (natural order: img2 before img10), a printf pattern (image.%04d.png), a
video file, a camera index or a stream URL (`hal.image_sequence`, `hal.opencv_camera`).  Files are
played frame by frame, none dropped; a camera or stream delivers its newest frame.  Image files are read
by the bounded reader (`vservo.outputs.safe_io.read_bgr`, `--max-image-pixels` checked from the header before
decoding); a frame that cannot be read is an error naming its file.

The target (`vservo.vision.targets.parse_target(SPEC, roi=…, tag_size=…)`) is acquired on the first frame —
from `--roi X,Y,W,H` (pixels), else the only candidate — then tracked: each frame gives its features,
or a lost frame with the reason.  A lost frame is a result, not a failure.

Intrinsics: a tag target (apriltag:…, aruco:…) needs `--intrinsics` (its pose and normalized features
are only as good as them); a region or dots target without them is measured with a nominal pinhole, a
60° horizontal field of view centred on the image, and the summary says so ("intrinsics_source").

Per frame (JSON "frames", CSV rows): index (the source's frame count; gaps are frames a live camera
dropped), file (image sequences), valid, reason (null when valid), centroid_px [u, v], area_px (m00),
alpha_deg, symmetric, tag_id, corners_px ([[u, v], …]: a tag's corners (pixels of the image as read),
the dots' centres or a region's quadrilateral (pixels of the undistorted image)), T_camera_tag (4×4, m;
with --tag-size).  Missing values are null in JSON (strict: `vservo.cli.dumps`), empty CSV cells.  The
summary: frames, valid, lost, lost_frames, lost_reasons (reason → count), fps (frames per second of wall
time, reading included), measure_ms (median time of one measurement), how the stream ended.

`--video` draws each frame with the target's outline and corners, its centroid, its track (the last
`TRAIL` centroids) and, on a lost frame, the reason (`vservo.outputs.annotate.RunVideo`'s drawing, at
`VIDEO_FPS`); `--plot` the centroid, area and α per frame (`vservo.outputs.plots`), lost frames marked.
Output paths are checked before any work.  Progress goes to stderr on a terminal.

Exit status: 0 when every frame of the stream (or --max-frames of them) was processed; 2 for bad input
(an option, SOURCE, an unreadable frame); 1 when the camera was lost mid-stream (the summary so far is
printed); a stop signal (Ctrl-C) ends a live stream: the outputs are written complete, the summary so
far printed, and the status is 128 + the signal.  The parser imports no numpy or OpenCV.
"""
from __future__ import annotations

import argparse
import csv
import math
import os
import statistics
import time
from pathlib import Path

from vservo.cli import add_json_flag
from vservo.cli_types import (
    PLOT_SUFFIXES,
    HelpFormatter,
    add_force_flag,
    add_image_limit_argument,
    add_target_arguments,
    bounded_int,
    image_limits,
    output_path,
)
from vservo.commands.features import DEFAULT_HFOV_DEG

MAX_FRAMES = 1_000_000_000
TAG_KINDS = ("apriltag", "aruco")
NOMINAL_INTRINSICS = f"nominal: {DEFAULT_HFOV_DEG:g}° horizontal field of view, centred (no --intrinsics given)"
TRAIL = 30          # centroids drawn as the track in --video
VIDEO_FPS = 10.0    # the --video frame rate (files have none to copy)
LISTED_LOST = 10    # lost frames the text summary names
CORNER_COLUMNS = 4  # corner columns of the CSV at least (more when a target gives more points)
SOURCE_KINDS = "a folder of images, a pattern such as image.%04d.png, a video file, a camera index or a stream URL"


def source_arg(text: str) -> str:
    """SOURCE checked by meaning without opening it: an existing file or folder, a camera index, a URL, a
    registered camera name (not "sim": its camera needs the simulated arm), or a printf pattern in an
    existing folder."""
    if not text.strip():
        raise argparse.ArgumentTypeError(f"SOURCE is empty: give {SOURCE_KINDS}")
    if os.path.lexists(text):
        return text
    if text == "sim":
        raise argparse.ArgumentTypeError("sim: the simulator's camera needs its arm: use `vservo servo --camera sim`")
    from hal.cameras import camera_names  # the registry's names: no backend is loaded
    if text.strip().isdigit() or "://" in text or text in camera_names():
        return text
    path = Path(text)
    if "%" in path.name:
        if not path.parent.is_dir():
            raise argparse.ArgumentTypeError(f"{text}: folder {path.parent} does not exist")
        return text
    raise argparse.ArgumentTypeError(f"{text}: no such file or folder (SOURCE is {SOURCE_KINDS})")


def register(sub):
    p = sub.add_parser("track", help="run the target tracking alone on images, a video or a camera, frame by frame",
                       formatter_class=HelpFormatter, description=__doc__.splitlines()[0])
    p.add_argument("source", metavar="SOURCE", type=source_arg,
                   help="folder of images, printf pattern (image.%%04d.png), video file, camera index or stream URL")
    add_target_arguments(p, default="region:dark", absent="region:dark")
    p.add_argument("--intrinsics", metavar="FILE|fx,fy,cx,cy",
                   help="calibration file (OpenCV YAML/XML, ROS camera_info) or fx,fy,cx,cy in pixels; needed for "
                        f"tags (default for regions: a nominal {DEFAULT_HFOV_DEG:g}° horizontal field of view)")
    p.add_argument("--max-frames", type=bounded_int(1, MAX_FRAMES), metavar="N",
                   help="stop after N frames (default: the end of the files; a camera runs until Ctrl-C)")
    p.add_argument("--csv", type=output_path((".csv",)), metavar="F.csv", help="write one row per frame")
    p.add_argument("--video", type=output_path((".mp4", ".avi")), metavar="F.mp4",
                   help="annotated video: the target's outline, corners and centroid, its track, the reason of "
                        "each lost frame")
    p.add_argument("--plot", type=output_path(PLOT_SUFFIXES), metavar="F.png",
                   help="centroid, area and α per frame (.png, .pdf, .svg, …)")
    add_force_flag(p)
    add_image_limit_argument(p)
    add_json_flag(p)
    p.set_defaults(func=run)


# ---------------------------------------------------------------------------- measuring
def _num(v) -> float | None:
    return None if v is None or not math.isfinite(v) else float(v)


def _corners_px(f, intr):
    """The target's points in pixels: `corners_px` when the target gives them (a tag's: in the image as
    read), else its normalized `corners` mapped by u = f_x x + c_x, v = f_y y + c_y (the undistorted
    image); None when it has neither."""
    import numpy as np
    px = getattr(f, "corners_px", None)
    if px is None and getattr(f, "corners", None) is not None:
        px = np.asarray(f.corners, float) * (intr.fx, intr.fy) + (intr.cx, intr.cy)
    return None if px is None else np.asarray(px, float).reshape(-1, 2)


def frame_row(index: int, file, f, intr) -> dict:
    """The per-frame result (module docstring) of `Features` f measured on frame `index`."""
    corners = _corners_px(f, intr)
    pose = getattr(f, "T_camera_target", None)
    symmetric = getattr(f, "symmetric", None)
    tag_id = getattr(f, "tag_id", None)
    valid = bool(f.valid)
    return {"index": int(index), "file": None if file is None else str(file), "valid": valid,
            "reason": None if valid else (f.reason or "not found"),
            "centroid_px": [_num(v) for v in f.centroid_px] if valid else None,
            "area_px": _num(f.m00) if valid else None,
            "alpha_deg": _num(math.degrees(f.alpha)) if valid else None,
            "symmetric": None if symmetric is None else bool(symmetric),
            "tag_id": None if tag_id is None else int(tag_id),
            "corners_px": None if corners is None or not valid else corners.tolist(),
            "T_camera_tag": None if pose is None or not valid else [[float(v) for v in r] for r in pose]}


def track(camera, target, *, max_frames: int | None = None, on_frame=None, corners: bool = True) -> dict:
    """Measure `target` (a `vservo.vision.targets.Target`) on every frame `camera` gives, until it ends
    (`EOFError`) or `max_frames`; `on_frame(frame, features, row)` after each.  Returns {"frames": rows,
    "ended": why, "lost_camera": message or None, "elapsed_s", "measure_s": per-frame times}.  A camera
    lost mid-stream ends the run (its message kept); a stop signal ends it too, marked "interrupted"
    (`vservo.cli.Stopped`: "stop_signal" the signal number)."""
    from hal.errors import CameraLost
    from vservo.cli import Stopped
    files = getattr(camera, "file_of", None)
    rows, times = [], []
    out = {"frames": rows, "ended": "end of the source", "lost_camera": None, "stop_signal": None,
           "measure_s": times}
    start = time.perf_counter()
    target.reset()
    try:
        while max_frames is None or len(rows) < max_frames:
            try:
                frame = camera.grab()
            except EOFError:
                break
            except CameraLost as exc:
                if not rows:
                    raise
                out["ended"], out["lost_camera"] = f"camera lost: {exc}", str(exc)
                break
            t0 = time.perf_counter()
            f = target.measure(frame.image, camera.intrinsics, corners=corners)
            times.append(time.perf_counter() - t0)
            row = frame_row(frame.index, files(frame.index) if files else None, f, camera.intrinsics)
            rows.append(row)
            if on_frame is not None:
                on_frame(frame, f, row)
        else:
            out["ended"] = f"--max-frames {max_frames}"
    except Stopped as exc:
        out["ended"], out["stop_signal"] = "interrupted", exc.signum
    out["elapsed_s"] = time.perf_counter() - start
    return out


def summary(rows: list[dict], elapsed: float, measure_s: list[float]) -> dict:
    """frames, valid, lost, lost_frames, lost_reasons (reason → count, most frequent first), fps (frames
    per second of wall time, reading and drawing included), measure_ms (median per measurement)."""
    lost = [r for r in rows if not r["valid"]]
    reasons: dict[str, int] = {}
    for r in lost:
        reasons[r["reason"]] = reasons.get(r["reason"], 0) + 1
    return {"frames": len(rows), "valid": len(rows) - len(lost), "lost": len(lost),
            "lost_frames": [r["index"] for r in lost],
            "lost_reasons": dict(sorted(reasons.items(), key=lambda kv: -kv[1])),
            "fps": len(rows) / elapsed if elapsed > 0 and rows else None,
            "measure_ms": 1e3 * statistics.median(measure_s) if measure_s else None}


# ---------------------------------------------------------------------------- outputs
def csv_fields(corner_count: int = CORNER_COLUMNS) -> tuple[str, ...]:
    """index, file, valid, reason, u, v (centroid px), area_px, alpha_deg, symmetric, tag_id, u1, v1 … (the
    corners, px), then T_camera_tag as t_x, t_y, t_z (m) and θu_x, θu_y, θu_z (its rotation vector, °)."""
    corners = tuple(c for i in range(1, corner_count + 1) for c in (f"u{i}", f"v{i}"))
    return ("index", "file", "valid", "reason", "u", "v", "area_px", "alpha_deg", "symmetric", "tag_id", *corners,
            "t_x", "t_y", "t_z", "thetau_x_deg", "thetau_y_deg", "thetau_z_deg")


def _pose_cells(T) -> list:
    if T is None:
        return [None] * 6
    import cv2
    import numpy as np
    T = np.asarray(T, float)
    rvec, _ = cv2.Rodrigues(T[:3, :3])
    return [*T[:3, 3].tolist(), *np.degrees(rvec.ravel()).tolist()]


def write_csv(path, rows: list[dict]) -> None:
    """`rows` as CSV (`csv_fields`, as many corner columns as the most points a frame has, at least
    CORNER_COLUMNS); a missing value is an empty cell.  OSError naming `path` if it cannot be written."""
    n = max([CORNER_COLUMNS] + [len(r["corners_px"]) for r in rows if r["corners_px"]])
    try:
        with open(path, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(csv_fields(n))
            for r in rows:
                points = [c for p in (r["corners_px"] or []) for c in p]
                w.writerow([r["index"], r["file"], int(r["valid"]), r["reason"], *(r["centroid_px"] or [None, None]),
                            r["area_px"], r["alpha_deg"], None if r["symmetric"] is None else int(r["symmetric"]),
                            r["tag_id"], *points, *[None] * (2 * n - len(points)), *_pose_cells(r["T_camera_tag"])])
    except OSError as exc:
        raise OSError(f"--csv {path}: could not write ({exc.strerror or exc})") from exc


def plot(path, rows: list[dict], title: str) -> None:
    """Centroid u, v (px), area (px) and α (°) per frame on three axes (`vservo.outputs.plots`); lost frames are
    gaps, marked in red under the centroid axis."""
    import numpy as np

    from vservo.outputs.plots import bottom_xlabel, save_figure, stacked_axes
    k = np.array([r["index"] for r in rows])

    def series(get):
        return np.array([np.nan if get(r) is None else get(r) for r in rows], float)
    u = series(lambda r: r["centroid_px"] and r["centroid_px"][0])
    v = series(lambda r: r["centroid_px"] and r["centroid_px"][1])
    fig, axes = stacked_axes(3)
    axes[0].plot(k, u, label="u")
    axes[0].plot(k, v, label="v")
    lost = k[[not r["valid"] for r in rows]]
    if len(lost):
        low = np.nanmin(np.concatenate([u, v])) if np.isfinite(u).any() else 0.0
        axes[0].plot(lost, np.full(len(lost), low), "|", color="red", ms=12, label=f"lost ({len(lost)})")
    axes[0].set(ylabel="px", title=f"{title}: centroid")
    axes[1].plot(k, series(lambda r: r["area_px"]), label="area")
    axes[1].set(ylabel="pixels", title="area")
    axes[2].plot(k, series(lambda r: r["alpha_deg"]), label="α")
    axes[2].set(xlabel="frame", ylabel="°", title="orientation α")
    bottom_xlabel(axes)
    save_figure(fig, axes, path)


def _track_video(path, intrinsics, polarity: str):
    """A `vservo.outputs.annotate.RunVideo` drawing a tracked target (no desired view, no errors): the target's
    outline, its corners (the first one ringed), its centroid and axis, its last TRAIL centroids, and a
    line "frame i  VALID | LOST: reason" (u, v, area, α when valid)."""
    import cv2
    import numpy as np

    from vservo.outputs.annotate import _FONT, CURRENT, LOST, TEXT, RunVideo
    from vservo.vision.features import Features

    class TrackVideo(RunVideo):
        def __init__(self):
            # RunVideo wants desired features; tracking has none, and draws none (_draw_desired)
            super().__init__(path, intrinsics, Features.from_values(0.0, 0.0, 1.0, 0.0), fps=VIDEO_FPS,
                             polarity=polarity)

        def annotate(self, image, record):
            del self._path_px[:-TRAIL + 1]         # the track: the recent centroids only
            out = super().annotate(image, record)
            points = record.corners_px
            if record.valid and points is not None:
                pts = np.round(np.asarray(points) * 16).astype(np.int32)
                cv2.polylines(out, [pts], True, CURRENT, 1, cv2.LINE_AA, shift=4)
                for i, p in enumerate(pts):
                    cv2.circle(out, tuple(int(c) for c in p), 16 * (4 if i == 0 else 2), CURRENT, 1, cv2.LINE_AA,
                               shift=4)
            return out

        def _contour_of_region(self, image, f):
            if f.bbox is None or not math.isfinite(f.threshold):
                return None                          # no segmentation (a tag): its corners are drawn instead
            return super()._contour_of_region(image, f)

        def _draw_desired(self, out):
            pass

        def _draw_text(self, out, record):
            r = record.row
            if record.valid:
                u, v = r["centroid_px"]
                state = f"frame {r['index']}  ({u:.1f}, {v:.1f}) px  area {r['area_px']:.0f} px"
                if r["alpha_deg"] is not None:
                    state += f"  alpha {r['alpha_deg']:+.1f} deg"
            else:
                state = f"frame {r['index']}  LOST: {r['reason']}"
            scale = max(0.3, out.shape[1] / 800)
            step = int(16 * scale / 0.4)
            lines = _wrap(state, out.shape[1] - 8, lambda t: cv2.getTextSize(t, _FONT, scale, 1)[0][0])
            width = max(cv2.getTextSize(line, _FONT, scale, 1)[0][0] for line in lines) + 8
            out[:step * len(lines) + 4, :width] >>= 1           # darkened behind the text
            for i, line in enumerate(lines):
                cv2.putText(out, line, (4, step * (i + 1) - 2), _FONT, scale, TEXT if record.valid else LOST, 1,
                            cv2.LINE_8)

    return TrackVideo()


def _wrap(text: str, width: int, measure) -> list[str]:
    """`text` in lines of at most `width` (as `measure(line)` gives it), broken between words; a word
    wider than `width` gets a line of its own."""
    lines: list[str] = []
    for word in text.split(" "):
        candidate = f"{lines[-1]} {word}" if lines else word
        if lines and measure(candidate) <= width:
            lines[-1] = candidate
        else:
            lines.append(word)
    return lines


class _Record:
    """What RunVideo.annotate reads of a frame (index, features, valid), the row, and the corners to draw
    in pixels of the undistorted image RunVideo draws on (from the normalized `corners` when known: a
    tag's `corners_px` are those of the image as read)."""

    def __init__(self, row: dict, features, intrinsics):
        self.row, self.features, self.index = row, features, row["index"]
        self.valid = row["valid"]
        if getattr(features, "corners", None) is not None:
            self.corners_px = [[intrinsics.fx * x + intrinsics.cx, intrinsics.fy * y + intrinsics.cy]
                               for x, y in features.corners]
        else:
            self.corners_px = row["corners_px"]


# ---------------------------------------------------------------------------- the command
def _open_source(source: str, intrinsics, limits):
    """The camera of SOURCE: a folder, pattern or image an `ImageSequenceCamera` read by `read_bgr` within
    `limits`; any other path an `OpenCVCamera`; an index, URL or camera name `hal.open_camera`'s."""
    import functools

    from hal import open_camera
    from hal.opencv_camera import open_opencv_camera
    from vservo.outputs.safe_io import read_bgr
    reader = functools.partial(read_bgr, limits=limits)
    if os.path.lexists(source) or "%" in Path(source).name:   # a path: never a registered camera's name
        return open_opencv_camera(source, intrinsics, read=reader)
    return open_camera(source, intrinsics=intrinsics)


def _progress(total):
    from tqdm import tqdm
    return tqdm(total=total, desc="track", unit="frame", disable=None, leave=False)


def run(args) -> dict:
    from vservo.commands.features import parse_intrinsics
    from vservo.vision.targets import check_roi, parse_roi, parse_target

    roi = None
    if args.roi is not None:
        try:
            roi = parse_roi(args.roi)
        except ValueError as exc:
            raise ValueError(f"--roi: {exc}") from None
    target = parse_target(args.target, roi=roi, tag_size=args.tag_size)
    if target.spec.split(":")[0] in TAG_KINDS and args.intrinsics is None:
        raise ValueError(f"--target {args.target}: a tag needs --intrinsics (its pose and features depend on "
                         "them; calibrate with `vservo calibrate camera`)")
    camera = _open_source(args.source, lambda w, h: parse_intrinsics(args.intrinsics, w, h), image_limits(args))
    video = None
    try:
        intr = camera.intrinsics
        if roi is not None:
            try:
                check_roi(roi, intr.width, intr.height)
            except ValueError as exc:
                raise ValueError(f"--roi: {exc}") from None
        if args.video:
            video = _track_video(args.video, intr, getattr(target, "polarity", "dark"))
        total = len(camera) if hasattr(camera, "__len__") else None
        if total is not None and args.max_frames is not None:
            total = min(total, args.max_frames)
        with _progress(total) as bar:
            def on_frame(frame, features, row):
                if video is not None:
                    video.add(frame.image, _Record(row, features, intr))
                bar.update(1)
            run_ = track(camera, target, max_frames=args.max_frames, on_frame=on_frame)
    finally:
        camera.close()
        if video is not None:
            video.close()
    rows = run_["frames"]
    if not rows:
        raise ValueError(f"{args.source}: no frames")
    if args.csv:
        write_csv(args.csv, rows)
    if args.plot:
        plot(args.plot, rows, target.spec)
    result = {"frames": rows,
              "summary": {"source": args.source, "target": target.spec, "roi": roi, "tag_size": args.tag_size,
                          "intrinsics": intr.to_dict(),
                          "intrinsics_source": "given" if args.intrinsics is not None else NOMINAL_INTRINSICS,
                          **summary(rows, run_["elapsed_s"], run_["measure_s"]), "ended": run_["ended"]}}
    if run_["stop_signal"] is not None:
        args.status = 128 + run_["stop_signal"]
    elif run_["lost_camera"] is not None:
        args.status = 1
    args.text = render_text(result)
    return result


def render_text(result: dict) -> str:
    """The summary: frames, valid, lost (the first LISTED_LOST named with their reason), the reasons
    counted, the rate, --roi suggested when a region was never acquired without one, the intrinsics when
    nominal, how the stream ended."""
    s, rows = result["summary"], result["frames"]
    lines = [f"{s['source']}: {s['frames']} frames, target {s['target']} seen in {s['valid']}, lost in {s['lost']}"]
    lost = [r for r in rows if not r["valid"]]
    for r in lost[:LISTED_LOST]:
        name = f" ({Path(r['file']).name})" if r["file"] else ""
        lines.append(f"  lost frame {r['index']}{name}: {r['reason']}")
    if len(lost) > LISTED_LOST:
        lines.append(f"  … and {len(lost) - LISTED_LOST} more lost frames")
    if len(s["lost_reasons"]) > 1 or len(lost) > LISTED_LOST:
        lines.append("  reasons: " + "; ".join(f"{n}× {why}" for why, n in s["lost_reasons"].items()))
    last = next((r for r in reversed(rows) if r["valid"]), None)
    if last is not None:
        u, v = last["centroid_px"]
        lines.append(f"  last seen in frame {last['index']} at ({u:.1f}, {v:.1f}) px, area {last['area_px']:.0f} px"
                     + (f", α {last['alpha_deg']:+.1f}°" if last["alpha_deg"] is not None else ""))
    if s["fps"] is not None:
        lines.append(f"  {s['fps']:.1f} frames/s, {s['measure_ms']:.2f} ms per measurement (median)")
    if s["valid"] == 0 and s["roi"] is None and s["target"].split(":")[0] not in TAG_KINDS:
        lines.append("  the target was never acquired: give --roi X,Y,W,H around it in the first frame")
    if s["intrinsics_source"] != "given":
        lines.append(f"  intrinsics {s['intrinsics_source']}")
    lines.append(f"  ended: {s['ended']}")
    return "\n".join(lines)

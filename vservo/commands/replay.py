"""`vservo replay SOURCE`: the servo pipeline run offline, frame by frame, on recorded images.

SOURCE is a `vservo-sequence/1` directory, or a video file / camera index / stream URL read
through `hal.open_camera` (then `--desired IMAGE` gives s*, `--depth` Z*, `--intrinsics` the
camera, and there are no joint angles: features, error and v_c only).

The pipeline is rebuilt from the sequence: s* from its desired image or features, the loop
settings from its "servo" field when `vservo servo --record` wrote it (defaults of
`vservo.pipeline.DEFAULT_SETTINGS` otherwise), and run by the same `vservo.servo.Servo` as a
live servo, without a robot.  Per frame: features, validity, error e = s − s*, v_c, and —
when the frame has q — the base-frame twist and the joint step dq (resolved at the recorded
q).  A frame where the target is lost is reported (valid false, reason) and gives zero
velocity.  For a sequence recorded by `vservo servo`, the v_c and dq recorded live are
compared with the replayed ones: they match when the largest difference is within
`MATCH_TOLERANCE` (the compiled resolver's floating-point summation order may differ
between CPUs; on the recording machine they agree to the last bit).
"""
from __future__ import annotations

import csv
import functools
import math
from pathlib import Path

import numpy as np

from vservo.cli import add_json_flag
from vservo.pipeline import build_pipeline, recorded_settings
from vservo.sequence import SequenceCamera, read_sequence
from vservo.servo import Servo, ServoConfig
from vservo.visual_features import DEFAULT_FEATURE_SET, FEATURE_SETS

CSV_FIELDS = ("file", "valid", "reason", "xg", "yg", "a", "alpha", "e_xg", "e_yg", "e_a", "e_alpha",
              *(f"v_c{i}" for i in range(6)), *(f"twist{i}" for i in range(6)), *(f"dq{i + 1}" for i in range(7)))
MATCH_TOLERANCE = 1e-9  # m/s, rad/s and rad: largest |recorded − replayed| still counted equal
MAX_FRAMES = 1_000_000


def register(sub):
    p = sub.add_parser("replay", help="run the servo pipeline on a recorded image sequence, a video or a camera")
    p.add_argument("directory", metavar="SOURCE",
                   help="sequence directory (holding sequence.json), video file, camera index or stream URL")
    p.add_argument("--desired", metavar="IMAGE", help="video/camera: the image seen at the desired pose")
    p.add_argument("--depth", type=float, default=0.10, help="video/camera: depth Z* of the desired pose, m "
                   "(default 0.10)")
    p.add_argument("--intrinsics", metavar="FILE|fx,fy,cx,cy", help="video/camera: calibration file (OpenCV "
                   "YAML/XML, ROS camera_info) or fx,fy,cx,cy (default: 60° horizontal FOV)")
    p.add_argument("--features", choices=FEATURE_SETS, default=DEFAULT_FEATURE_SET,
                   help=f"video/camera: the visual feature set (default {DEFAULT_FEATURE_SET}; a sequence brings its own)")
    p.add_argument("--max-frames", type=int, help="video/camera: stop after this many frames (default: the "
                   "end of the video; a camera needs it)")
    p.add_argument("--csv", metavar="F", help="write one row per frame")
    p.add_argument("--plot", metavar="F.png", help="feature errors and v_c per frame")
    p.add_argument("--video", metavar="F.mp4", help="annotated video: each frame with the current and desired "
                   "contours, the centroid path, the major axis and the errors")
    p.add_argument("--force", action="store_true", help="overwrite an existing --video file")
    add_json_flag(p)
    p.set_defaults(func=run)


def _num(v: float):
    return None if not math.isfinite(v) else float(v)


def _largest_difference(recorded, replayed) -> float:
    a, b = np.asarray(recorded, float), np.asarray(replayed, float)
    return math.inf if a.shape != b.shape else float(np.max(np.abs(a - b), initial=0.0))


def _run(pipeline, camera, config: ServoConfig, video_path, joints=None) -> list:
    """The records of `pipeline` over `camera`'s frames (offline), drawn into `video_path` if given."""
    video = None
    if video_path is not None:
        from vservo.annotate import RunVideo
        video = RunVideo(video_path, pipeline.intrinsics, pipeline.law.desired, fps=1.0 / pipeline.dt,
                         polarity=pipeline.polarity)
    try:
        servo = Servo(pipeline, camera, None, config, joints=joints,
                      on_iteration=None if video is None else lambda rec, frame: video.add(frame.image, rec))
        return servo.run().records
    finally:
        if video is not None:
            video.close()


def replay(directory, video: str | None = None) -> tuple[dict, list]:
    """(result dict, records) of replaying the sequence in `directory` (annotated into `video`)."""
    from vservo.sequence import validate_servo_settings
    seq = read_sequence(directory)
    settings = recorded_settings(validate_servo_settings(seq.meta.get("servo", {}),
                                                         f"{seq.path / 'sequence.json'}: field 'servo'"))
    if seq.critic is not None:  # the file the recording's name stands for, confined by read_sequence
        settings["critic"] = str(seq.critic)
    pipeline = build_pipeline(settings, seq.intrinsics, seq.depth, desired_image=seq.desired_image(),
                              desired_features=seq.desired_features)
    joints = iter(seq.joints()).__next__ if seq.has_q else None
    records = _run(pipeline, SequenceCamera(seq), ServoConfig(max_iter=max(len(seq), 1), stop_when_converged=False),
                   video, joints)
    rows = _rows(records, [info.file for info in seq.frame_info])
    diffs = [max(_largest_difference(info.extra["v_c"], row["v_c"]),
                 _largest_difference(info.extra["dq"], row["dq"]) if "dq" in info.extra and "dq" in row else 0.0)
             for info, row in zip(seq.frame_info, rows) if "v_c" in info.extra]
    largest = max(diffs) if diffs else None
    return _result(seq.path, seq.intrinsics, rows, seq.has_q, None if largest is None
                   else largest <= MATCH_TOLERANCE, largest), records


def replay_video(source, desired_image, depth: float = 0.10, intrinsics: str | None = None,
                 max_frames: int | None = None, video: str | None = None,
                 features: str = DEFAULT_FEATURE_SET) -> tuple[dict, list]:
    """(result dict, records) of running the pipeline on a video file, camera or stream (no joint angles)."""
    from hal import open_camera
    from rigmodel.calibration_files import intrinsics_arg
    from vservo.safe_io import read_image
    if desired_image is None:
        raise ValueError(f"{source}: a video or camera source needs --desired IMAGE (the view at the goal)")
    desired = read_image(desired_image, what="--desired")
    intr = intrinsics_arg(intrinsics, desired.shape[1], desired.shape[0])
    pipeline = build_pipeline({"features": features}, intr, depth, desired_image=desired)
    camera = open_camera(str(source), intrinsics=functools.partial(intrinsics_arg, intrinsics))
    try:
        records = _run(pipeline, camera, ServoConfig(max_iter=max_frames or MAX_FRAMES, stop_when_converged=False),
                       video)
    finally:
        camera.close()
    rows = _rows(records, [f"frame {r.index}" for r in records])
    return _result(source, intr, rows, False, None, None), records


def _rows(records, names) -> list[dict]:
    rows = []
    for name, rec in zip(names, records):
        f = rec.features
        row = {"file": name, "valid": rec.valid, "reason": rec.reason, "xg": _num(f.xg), "yg": _num(f.yg),
               "a": _num(f.a), "alpha": _num(f.alpha), "error": [_num(v) for v in rec.error],
               "v_c": rec.v_c.tolist()}
        if rec.dq is not None:
            row["twist_base"] = rec.twist_base.tolist()
            row["dq"] = rec.dq.tolist()
        rows.append(row)
    return rows


def _result(source, intrinsics, rows, has_q: bool, matches, largest) -> dict:
    return {"directory": str(source), "intrinsics": intrinsics.to_dict(), "frames": len(rows),
            "valid": sum(r["valid"] for r in rows),
            "lost": [r["file"] for r in rows if not r["valid"]], "has_q": has_q,
            "matches_recorded": matches, "largest_difference": largest, "tolerance": MATCH_TOLERANCE, "rows": rows}


def write_csv(path, rows: list[dict]) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(CSV_FIELDS)
        for r in rows:
            w.writerow([r["file"], int(r["valid"]), r["reason"], r["xg"], r["yg"], r["a"], r["alpha"],
                        *r["error"], *r["v_c"], *r.get("twist_base", [None] * 6), *r.get("dq", [None] * 7)])


def plot(path, rows: list[dict], intrinsics_fx: float, intrinsics_fy: float) -> None:
    from vservo.plots import plt, save_figure
    k = np.arange(len(rows))
    err = np.array([[np.nan if v is None else v for v in r["error"]] for r in rows])
    v = np.array([r["v_c"] for r in rows])
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    ax[0].plot(k, err[:, 0] * intrinsics_fx, label="x_g (px)")
    ax[0].plot(k, err[:, 1] * intrinsics_fy, label="y_g (px)")
    ax[0].plot(k, np.degrees(err[:, 3]), label="α (°)")
    ax[0].set(xlabel="frame", title="feature errors (gaps: target lost)")
    for i, name in ((0, "v_x"), (1, "v_y"), (2, "v_z")):
        ax[1].plot(k, v[:, i], label=f"{name} (m/s)")
    ax[1].plot(k, v[:, 5], label="ω_z (rad/s)")
    ax[1].set(xlabel="frame", title="camera velocity v_c")
    save_figure(fig, ax, path)


def run(args) -> dict:
    source = args.directory
    if args.max_frames is not None and not 1 <= args.max_frames <= MAX_FRAMES:
        raise ValueError(f"--max-frames must be in 1..{MAX_FRAMES}, got {args.max_frames}")
    if not (math.isfinite(args.depth) and 0 < args.depth <= 100):
        raise ValueError(f"--depth must be in (0, 100] m, got {args.depth}")
    for flag, path in (("--csv", args.csv), ("--plot", args.plot), ("--video", args.video)):
        if path is not None and not Path(path).parent.is_dir():
            raise ValueError(f"{flag} {path}: folder {Path(path).parent} does not exist")
    if args.video is not None and Path(args.video).exists() and not args.force:
        raise ValueError(f"--video {args.video}: exists (--force overwrites)")
    if Path(source).is_dir():
        given = [f for f, v in (("--desired", args.desired), ("--intrinsics", args.intrinsics),
                                ("--max-frames", args.max_frames)) if v is not None]
        if given:
            raise ValueError(f"{given[0]}: a sequence brings its own; the option is for a video or camera")
        result, _ = replay(source, args.video)
    else:
        result, _ = replay_video(source, args.desired, args.depth, args.intrinsics, args.max_frames, args.video,
                                 args.features)
    if not result["rows"]:
        raise ValueError(f"{source}: no frames")
    if args.csv:
        write_csv(args.csv, result["rows"])
    if args.plot:
        plot(args.plot, result["rows"], result["intrinsics"]["fx"], result["intrinsics"]["fy"])
    largest = result["largest_difference"]
    if largest is None:
        match = "no recorded commands to compare"
    else:
        verdict = "equal" if result["matches_recorded"] else "DIFFER from"
        match = (f"replayed commands {verdict} the recorded ones (largest difference {largest:.2g}, "
                 f"tolerance {MATCH_TOLERANCE:g})")
    lines = [f"{result['directory']}: {result['frames']} frames, {result['valid']} with the target",
             f"  lost: {', '.join(result['lost']) or 'none'}", f"  {match}"]
    last = result["rows"][-1]
    lines.append(f"  last frame {last['file']}: v_c = [{', '.join(f'{v:+.4f}' for v in last['v_c'])}]")
    args.text = "\n".join(lines)
    return result

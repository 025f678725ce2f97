"""`vservo replay SOURCE`: the servo pipeline run offline, frame by frame, on recorded images.

SOURCE is a `vservo-sequence/1` directory, or a folder of images (in name order), a printf pattern
(image.%04d.png), a video file / camera index / stream URL read through `hal.open_camera` (then
`--desired IMAGE` gives s*, `--depth` Z*, `--intrinsics` the camera, `--target`/`--roi`/`--tag-size`/
`--law` the target and law, and there are no joint angles: features, error and v_c only).

The pipeline is rebuilt from the sequence: s* from its desired image or features, the loop
settings from its "servo" field when `vservo servo --record` wrote it (defaults of
`vservo.settings.DEFAULTS` otherwise), and run by the same `vservo.loop.servo.Servo` as a
live servo, without a robot.  The arm is the one the sequence records (its "servo" settings' robot, the
PowerCube for a sequence that names none); `--robot` (with `--base-link`, `--tip-link`) replaces it, e.g. by
the same arm's refined URDF, only with as many joints as the recorded postures (another count is refused:
the recorded q and dq could not be those of that arm).  Per frame: features, validity, error e = s − s*, v_c, and —
when the frame has q — the base-frame twist and the joint step dq (resolved at the recorded
q).  A frame where the target is lost is reported (valid false, reason) and gives zero
velocity.  For a sequence recorded by `vservo servo`, the v_c and dq recorded live are
compared with the replayed ones: they match when the largest difference is within
`MATCH_TOLERANCE` (the compiled resolver's floating-point summation order may differ
between CPUs; on the recording machine they agree to the last bit).

Every output names the feature set in use and all its features: the rows' and the CSV's
`feature_error` (one column e_<name> per feature of the set), the figure (one axis per unit, and
all six components of v_c, linear m/s and angular °/s), the video (with the trial number a
recording carries).  A lost frame has no error: null in JSON, an empty CSV cell, a gap in the
figure, and the text summary leaves it out and says so.  SOURCE and every output path are
checked before any work (`vservo.cli_types.output_path`: the suffix, an existing writable
folder, not a folder; an existing file only with --force).  This module imports only what its
parser needs; numpy, OpenCV and matplotlib are imported when the command runs.
"""
from __future__ import annotations

import csv
import functools
import math
import os
from pathlib import Path

from vservo.cli import add_json_flag

MATCH_TOLERANCE = 1e-9  # m/s, rad/s and rad: largest |recorded − replayed| still counted equal
MAX_FRAMES = 1_000_000
SOURCE_KINDS = ("a sequence folder (holding sequence.json), a folder of images, a video file, a camera index or a "
                "stream URL")
LISTED_LOST = 10  # the text summary names this many lost frames, then counts the rest


def register(sub):
    from vservo.cli_types import PLOT_SUFFIXES, add_force_flag, add_robot_arguments, output_path
    from vservo.settings import DEFAULTS, FEATURE_SETS
    p = sub.add_parser("replay", help="run the servo pipeline on a recorded image sequence, a video or a camera")
    p.add_argument("directory", metavar="SOURCE",
                   help="sequence directory (holding sequence.json), video file, camera index or stream URL")
    p.add_argument("--desired", metavar="IMAGE", help="video/camera: the image seen at the desired pose")
    p.add_argument("--depth", type=float, default=0.10, help="video/camera: depth Z* of the desired pose, m "
                   "(default 0.10)")
    p.add_argument("--intrinsics", metavar="FILE|fx,fy,cx,cy", help="video/camera: calibration file (OpenCV "
                   "YAML/XML, ROS camera_info) or fx,fy,cx,cy (default: 60° horizontal FOV)")
    p.add_argument("--features", choices=FEATURE_SETS,
                   help=f"video/camera: the visual feature set (default {DEFAULTS.features}, points for a tag; a "
                        f"sequence brings its own)")
    from vservo.commands.servo import add_target_arguments
    add_target_arguments(p.add_argument_group("video/camera: the target (a sequence brings its own)"), law=True)
    p.add_argument("--max-frames", type=int, help="video/camera: stop after this many frames (default: the "
                   "end of the video; a camera needs it)")
    p.add_argument("--csv", type=output_path((".csv",)), metavar="F.csv",
                   help="write one row per frame: features, the set's errors e_<name>, v_c, twist, dq")
    p.add_argument("--plot", type=output_path(PLOT_SUFFIXES), metavar="F.png",
                   help="every feature error of the set (one axis per unit) and the 6 components of v_c per frame")
    p.add_argument("--video", type=output_path((".mp4", ".avi")), metavar="F.mp4",
                   help="annotated video: each frame with the current and desired contours, the centroid path, "
                        "the major axis, the errors and the trial")
    add_robot_arguments(p)
    robot = next(a for a in p._actions if a.dest == "robot")
    robot.help = ("the arm: a shipped name or a URDF file (default: the one the sequence records; the PowerCube for a "
                  "video, a camera or a sequence that names none)")
    add_force_flag(p)
    add_json_flag(p)
    p.set_defaults(func=run, robot=None)


def _num(v: float):
    return None if not math.isfinite(v) else float(v)


def _largest_difference(recorded, replayed) -> float:
    import numpy as np
    a, b = np.asarray(recorded, float), np.asarray(replayed, float)
    return math.inf if a.shape != b.shape else float(np.max(np.abs(a - b), initial=0.0))


def _run(pipeline, camera, config, video_path, joints=None, trial: int = 1) -> list:
    """The records of `pipeline` over `camera`'s frames (offline), drawn into `video_path` if given
    (the overlay numbering the run `trial`)."""
    from vservo.loop.servo import Servo
    video = None
    if video_path is not None:
        from vservo.outputs.annotate import RunVideo
        video = RunVideo(video_path, pipeline.intrinsics, pipeline.law.desired, fps=1.0 / pipeline.dt,
                         polarity=pipeline.polarity, trial=trial)
    try:
        servo = Servo(pipeline, camera, None, config, joints=joints,
                      on_iteration=None if video is None else lambda rec, frame: video.add(frame.image, rec))
        return servo.run().records
    finally:
        if video is not None:
            video.close()


def _recorded_trial(meta: dict) -> int:
    """The trial number (from 1) of a sequence `vservo servo --record` wrote (its 0-based "trial"), else 1."""
    t = meta.get("trial")
    return t + 1 if isinstance(t, int) and not isinstance(t, bool) and t >= 0 else 1


def _desired_roi(seq):
    """The box a recording's desired target was taken in ("desired_roi", `vservo servo --record` in clutter),
    checked as a ROI (X,Y,W,H inside the image); None when it records none."""
    roi = seq.meta.get("desired_roi")
    if roi is None:
        return None
    from vservo.vision.targets import check_roi, parse_roi
    try:
        roi = parse_roi(roi)
        check_roi(roi, seq.intrinsics.width, seq.intrinsics.height)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"{seq.path / 'sequence.json'}: field 'desired_roi': {exc}") from None
    return roi


def robot_override(args) -> dict | None:
    """The `ServoSettings` fields (robot, base_link, tip_link) of --robot, --base-link, --tip-link, the model
    loaded once to check them (`arm_option.load_robot`); None without --robot (the source's own arm), a
    ValueError for a link given without it."""
    if args.robot is None:
        given = [f for f, v in (("--base-link", args.base_link), ("--tip-link", args.tip_link)) if v is not None]
        if given:
            raise ValueError(f"{given[0]} needs --robot (a sequence records its own chain)")
        return None
    from vservo.commands.arm_option import load_robot
    load_robot(args)
    return {"robot": args.robot, "base_link": args.base_link, "tip_link": args.tip_link}


def _check_joints(seq, arm) -> None:
    """ValueError unless the recorded postures have `arm`'s number of joints."""
    q = next((info.q for info in seq.frame_info if info.q is not None), None)
    if q is not None and len(q) != arm.n:
        recorded = seq.meta.get("servo", {}).get("robot", "powercube")
        raise ValueError(f"--robot {arm.name}: an arm of {arm.n} joints, the sequence's postures have {len(q)} "
                         f"(recorded on {recorded})")


def replay(directory, video: str | None = None, robot: dict | None = None) -> tuple[dict, list]:
    """(result dict, records) of replaying the sequence in `directory` (annotated into `video`), on the arm it
    records or on the one `robot` names (`robot_override`: as many joints as the recorded postures)."""
    from vservo.loop.pipeline import build_pipeline, recorded_settings
    from vservo.loop.sequence import SequenceCamera, read_sequence, validate_servo_settings
    from vservo.loop.servo import ServoConfig
    from vservo.settings import ServoSettings
    seq = read_sequence(directory)
    where = f"{seq.path / 'sequence.json'}: field 'servo'"
    settings = recorded_settings(validate_servo_settings(seq.meta.get("servo", {}), where))
    if seq.critic is not None:  # the file the recording's name stands for, confined by read_sequence
        settings["critic"] = str(seq.critic)
    settings = ServoSettings.from_dict({**settings, **(robot or {})}, where)
    if robot is not None:
        _check_joints(seq, settings.arm())
    pipeline = build_pipeline(settings, seq.intrinsics, seq.depth, desired_image=seq.desired_image(),
                              desired_features=seq.desired_features, desired_roi=_desired_roi(seq))
    joints = iter(seq.joints()).__next__ if seq.has_q else None
    records = _run(pipeline, SequenceCamera(seq), ServoConfig(max_iter=max(len(seq), 1), stop_when_converged=False),
                   video, joints, trial=_recorded_trial(seq.meta))
    rows = _rows(records, [info.file for info in seq.frame_info])
    diffs = [max(_largest_difference(info.extra["v_c"], row["v_c"]),
                 _largest_difference(info.extra["dq"], row["dq"]) if "dq" in info.extra and "dq" in row else 0.0)
             for info, row in zip(seq.frame_info, rows) if "v_c" in info.extra]
    largest = max(diffs) if diffs else None
    return _result(seq.path, settings.arm(), pipeline, rows, seq.has_q, None if largest is None
                   else largest <= MATCH_TOLERANCE, largest), records


def replay_settings(args):
    """The `ServoSettings` of a video/camera replay: --features, --target, --roi, --tag-size, --law and the arm
    (`robot_override`, the default arm without --robot; the others at their defaults), checked by meaning;
    ValueError naming the flag."""
    from vservo.settings import ServoSettings, SettingsError
    flags = {"features": "--features", "target": "--target", "roi": "--roi", "tag_size": "--tag-size", "law": "--law",
             "robot": "--robot"}
    try:
        return ServoSettings(features=args.features, target=args.target, roi=args.roi, tag_size=args.tag_size,
                             law=args.law, **(robot_override(args) or {}))
    except SettingsError as exc:
        raise ValueError(f"{flags.get(exc.field, exc.field)} {exc.problem}") from None


def replay_video(source, desired_image, depth: float = 0.10, intrinsics: str | None = None,
                 max_frames: int | None = None, video: str | None = None,
                 features: str | None = None, *, settings=None) -> tuple[dict, list]:
    """(result dict, records) of running the pipeline on a video file, camera or stream (no joint angles),
    with `settings` (a `ServoSettings`: the target, the law), else the feature set `features` (the default
    set if None)."""
    from hal import open_camera
    from rigmodel.calibration_files import intrinsics_arg
    from vservo.loop.pipeline import build_pipeline
    from vservo.loop.servo import ServoConfig
    from vservo.outputs.safe_io import read_image
    from vservo.settings import DEFAULTS, ServoSettings
    if desired_image is None:
        raise ValueError(f"{source}: a video or camera source needs --desired IMAGE (the view at the goal)")
    desired = read_image(desired_image, what="--desired")
    intr = intrinsics_arg(intrinsics, desired.shape[1], desired.shape[0])
    settings = settings if settings is not None else ServoSettings(features=features or DEFAULTS.features)
    pipeline = build_pipeline(settings, intr, depth, desired_image=desired)
    camera = open_camera(str(source), intrinsics=functools.partial(intrinsics_arg, intrinsics))
    try:
        records = _run(pipeline, camera, ServoConfig(max_iter=max_frames or MAX_FRAMES, stop_when_converged=False),
                       video)
    finally:
        camera.close()
    rows = _rows(records, [f"frame {r.index}" for r in records])
    return _result(source, settings.arm(), pipeline, rows, False, None, None), records


def _rows(records, names) -> list[dict]:
    """One dict per record: the moments seen, the moment error `error` [Δx_g, Δy_g, Δa, Δα], the feature
    set's `feature_error` (in the order of the result's feature_names), v_c, and with q the twist and dq;
    None for what a lost frame does not have."""
    rows = []
    for name, rec in zip(names, records):
        f = rec.features
        fe = rec.feature_error
        row = {"file": name, "valid": rec.valid, "reason": rec.reason, "xg": _num(f.xg), "yg": _num(f.yg),
               "a": _num(f.a), "alpha": _num(f.alpha), "error": [_num(v) for v in rec.error],
               "feature_error": None if fe is None else [_num(v) for v in fe], "v_c": rec.v_c.tolist()}
        if rec.dq is not None:
            row["twist_base"] = rec.twist_base.tolist()
            row["dq"] = rec.dq.tolist()
        rows.append(row)
    return rows


def _result(source, arm, pipeline, rows, has_q: bool, matches, largest) -> dict:
    from vservo.commands.arm_option import arm_summary
    features = pipeline.law.features
    return {"directory": str(source), **arm_summary(arm), "intrinsics": pipeline.intrinsics.to_dict(),
            "feature_set": pipeline.law.feature_set, "feature_names": list(features.names), "frames": len(rows),
            "valid": sum(r["valid"] for r in rows),
            "lost": [r["file"] for r in rows if not r["valid"]], "has_q": has_q,
            "matches_recorded": matches, "largest_difference": largest, "tolerance": MATCH_TOLERANCE, "rows": rows}


def csv_fields(feature_names, joints: int) -> tuple[str, ...]:
    """The CSV header: file, valid, reason, the moments seen (xg, yg, a, alpha), one error column
    e_<name> per feature of the set, v_c0..5, twist0..5 (base frame), dq1..dq<joints> (the arm's n)."""
    return ("file", "valid", "reason", "xg", "yg", "a", "alpha", *(f"e_{n}" for n in feature_names),
            *(f"v_c{i}" for i in range(6)), *(f"twist{i}" for i in range(6)), *(f"dq{i + 1}" for i in range(joints)))


def write_csv(path, rows: list[dict], feature_names, joints: int) -> None:
    """`rows` (`_rows`) as CSV at `path` (`csv_fields` header; a missing value is an empty cell);
    OSError naming `path` when it cannot be written."""
    n = len(feature_names)
    try:
        with open(path, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(csv_fields(feature_names, joints))
            for r in rows:
                w.writerow([r["file"], int(r["valid"]), r["reason"], r["xg"], r["yg"], r["a"], r["alpha"],
                            *(r["feature_error"] or [None] * n), *r["v_c"], *r.get("twist_base", [None] * 6),
                            *r.get("dq", [None] * joints)])
    except OSError as exc:
        raise OSError(f"--csv {path}: could not write ({exc.strerror or exc})") from exc


def replay_figure(rows: list[dict], feature_names):
    """(figure, axes): each feature error of the set per frame, one axis per unit
    (`vservo.outputs.plots.plot_feature_errors`), then v_c: linear (m/s) and angular (°/s) on their own axes."""
    import numpy as np

    from vservo.outputs.plots import (
        bottom_xlabel,
        feature_error_array,
        plot_feature_errors,
        plot_twist,
        stacked_axes,
        unit_groups,
    )
    names = tuple(feature_names)
    k = np.arange(len(rows))
    err = feature_error_array([r["feature_error"] for r in rows], len(names))
    v = np.array([r["v_c"] for r in rows], float)
    fig, axes = stacked_axes(len(unit_groups(names)) + 2)
    plot_feature_errors(axes[:-2], k, err, names, "frame")
    axes[0].set_title(f"{axes[0].get_title()} (gaps: target lost)")
    plot_twist(axes[-2], axes[-1], k, v, "frame")
    bottom_xlabel(axes)
    return fig, axes


def plot(path, rows: list[dict], feature_names) -> None:
    """`replay_figure` written to `path` (the format its suffix names)."""
    from vservo.outputs.plots import save_figure
    fig, axes = replay_figure(rows, feature_names)
    save_figure(fig, axes, path)


def source_kind(source: str) -> str:
    """"sequence" (a folder holding sequence.json), "video" (any other existing path: a video or image file,
    a folder of images read in name order, a device node), or "camera" (a device index, a URL with "://", a
    registered camera name); ValueError naming SOURCE otherwise (empty, or a path that does not exist)."""
    if not source.strip():
        raise ValueError(f"SOURCE {source!r} is empty: give {SOURCE_KINDS}")
    path = Path(source)
    if path.is_dir():
        return "sequence" if (path / "sequence.json").exists() else "video"
    if os.path.lexists(path) or "%" in path.name:  # a printf pattern: hal.open_camera names a missing file
        return "video"
    from hal.cameras import camera_names
    if source.strip().isdigit() or "://" in source or source in camera_names():
        return "camera"
    missing = next((p for p in reversed(path.parents) if p != Path(".") and not p.exists()), None)
    why = f"folder {missing} does not exist" if missing is not None else "no such file or folder"
    raise ValueError(f"SOURCE {source}: {why} (SOURCE is {SOURCE_KINDS})")


def run(args) -> dict:
    source = args.directory
    if args.max_frames is not None and not 1 <= args.max_frames <= MAX_FRAMES:
        raise ValueError(f"--max-frames must be in 1..{MAX_FRAMES}, got {args.max_frames}")
    if not (math.isfinite(args.depth) and 0 < args.depth <= 100):
        raise ValueError(f"--depth must be in (0, 100] m, got {args.depth}")
    if source_kind(source) == "sequence":
        given = [f for f, v in (("--desired", args.desired), ("--intrinsics", args.intrinsics),
                                ("--max-frames", args.max_frames), ("--features", args.features),
                                ("--target", args.target), ("--roi", args.roi), ("--tag-size", args.tag_size),
                                ("--law", None if args.law == "ibvs" else args.law)) if v is not None]
        if given:
            raise ValueError(f"{given[0]}: a sequence brings its own; the option is for a video or camera")
        result, _ = replay(source, args.video, robot_override(args))
    else:
        result, _ = replay_video(source, args.desired, args.depth, args.intrinsics, args.max_frames, args.video,
                                 settings=replay_settings(args))
    if not result["rows"]:
        raise ValueError(f"{source}: no frames")
    if args.csv:
        write_csv(args.csv, result["rows"], result["feature_names"], result["joints"])
    if args.plot:
        plot(args.plot, result["rows"], result["feature_names"])
    args.text = render_text(result)
    return result


def _has_error(row: dict) -> bool:
    e = row["feature_error"]
    return row["valid"] and e is not None and all(v is not None for v in e)


def _errors_text(row: dict, names) -> str:
    return ", ".join(f"{n} {v:+.3g}" for n, v in zip(names, row["feature_error"]))


def render_text(result: dict) -> str:
    """The summary: frames and frames with the target, the lost ones (named, and said to have no
    error: they are left out of every error shown), the comparison with the recorded commands, and
    the last frame's feature errors and v_c (or, when the target is lost there, the last frame that
    had it).  No value shown is NaN or infinite."""
    rows, names = result["rows"], result["feature_names"]
    lines = [f"{result['directory']}: {result['frames']} frames, {result['valid']} with the target "
             f"(feature set {result['feature_set']}: {', '.join(names)})"]
    lost = result["lost"]
    if lost:
        listed = ", ".join(lost[:LISTED_LOST]) + (f" and {len(lost) - LISTED_LOST} more" if len(lost) > LISTED_LOST
                                                  else "")
        lines.append(f"  lost: {len(lost)} frame{'s' if len(lost) > 1 else ''} ({listed}): the target was not "
                     f"seen, so they have no error and are left out of the errors below")
    else:
        lines.append("  lost: none")
    largest = result["largest_difference"]
    if largest is None:
        lines.append("  no recorded commands to compare")
    elif not math.isfinite(largest):
        lines.append("  replayed commands DIFFER from the recorded ones (a recorded command has another length)")
    else:
        verdict = "equal" if result["matches_recorded"] else "DIFFER from"
        lines.append(f"  replayed commands {verdict} the recorded ones (largest difference {largest:.2g}, "
                     f"tolerance {MATCH_TOLERANCE:g})")
    last = rows[-1]
    v_c = f"v_c = [{', '.join(f'{v:+.4f}' for v in last['v_c'])}]"
    if _has_error(last):
        lines.append(f"  last frame {last['file']}: e = [{_errors_text(last, names)}], {v_c}")
    else:
        lines.append(f"  last frame {last['file']}: target lost ({last['reason']}), no error; {v_c}")
        seen = next((r for r in reversed(rows) if _has_error(r)), None)
        if seen is not None:
            lines.append(f"  last frame with the target {seen['file']}: e = [{_errors_text(seen, names)}]")
    return "\n".join(lines)

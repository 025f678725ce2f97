"""`vservo replay SOURCE`: the servo pipeline run offline, frame by frame, on recorded images.

SOURCE is a `vservo-sequence/1` directory, or a video file / camera index read with
cv2.VideoCapture (then `--desired IMAGE` gives s*, `--depth` Z*, `--intrinsics` the camera,
and there are no joint angles: features, error and v_c only).

The pipeline is rebuilt from the sequence: s* from its desired image or features, the
loop settings from its "servo" field when `vservo servo --record` wrote it (defaults of
`vservo.pipeline.DEFAULT_SETTINGS` otherwise).  Per frame: features, validity, error
e = s − s*, v_c, and — when the frame has q — the base-frame twist and the joint step dq
(resolved at the recorded q).  A frame where the target is lost is reported (valid false,
reason) and gives zero velocity.  For a sequence recorded by `vservo servo`, the v_c and dq
recorded live are compared with the replayed ones (`matches_recorded`: exact equality).
"""
from __future__ import annotations

import csv
import math
from pathlib import Path

import cv2
import numpy as np

from vservo.cli import add_json_flag
from vservo.commands.features import parse_intrinsics
from vservo.pipeline import ServoLoop, build_pipeline
from vservo.sequence import VideoFrames, read_sequence

CSV_FIELDS = ("file", "valid", "reason", "xg", "yg", "a", "alpha", "e_xg", "e_yg", "e_a", "e_alpha",
              *(f"v_c{i}" for i in range(6)), *(f"twist{i}" for i in range(6)), *(f"dq{i + 1}" for i in range(7)))


def register(sub):
    p = sub.add_parser("replay", help="run the servo pipeline on a recorded image sequence")
    p.add_argument("directory", metavar="SOURCE",
                   help="sequence directory (holding sequence.json), video file, or camera index")
    p.add_argument("--desired", metavar="IMAGE", help="video/camera: the image seen at the desired pose")
    p.add_argument("--depth", type=float, default=0.10, help="video/camera: depth Z* of the desired pose, m")
    p.add_argument("--intrinsics", help="video/camera: fx,fy,cx,cy in pixels (default: 60° horizontal FOV)")
    p.add_argument("--max-frames", type=int, help="video/camera: stop after this many frames")
    p.add_argument("--csv", metavar="F", help="write one row per frame")
    p.add_argument("--plot", metavar="F.png", help="feature errors and v_c per frame")
    add_json_flag(p)
    p.set_defaults(func=run)


def _num(v: float):
    return None if not math.isfinite(v) else float(v)


def replay(directory) -> tuple[dict, list]:
    """(result dict, records) of replaying the sequence in `directory`."""
    seq = read_sequence(directory)
    settings = seq.meta.get("servo", {})
    if not isinstance(settings, dict):
        raise ValueError(f"{seq.path / 'sequence.json'}: field 'servo' must be an object")
    pipeline = build_pipeline(settings, seq.intrinsics, seq.depth, desired_image=seq.desired_image(),
                              desired_features=seq.desired_features)
    loop = ServoLoop(pipeline, frames=seq.frames(), joints=seq.joints() if seq.has_q else None)
    records = list(loop.run())
    rows = _rows(records, [info.file for info in seq.frame_info])
    matches = [info.extra["v_c"] == row["v_c"] and info.extra.get("dq") == row.get("dq")
               for info, row in zip(seq.frame_info, rows) if "v_c" in info.extra]
    return _result(seq.path, seq.intrinsics, rows, seq.has_q, all(matches) if matches else None), records


def replay_video(source, desired_image, depth: float = 0.10, intrinsics: str | None = None,
                 max_frames: int | None = None) -> tuple[dict, list]:
    """(result dict, records) of running the pipeline on a video file or camera (no joint angles)."""
    if desired_image is None:
        raise ValueError(f"{source}: a video or camera source needs --desired IMAGE (the view at the goal)")
    desired = cv2.imread(str(desired_image), cv2.IMREAD_UNCHANGED)
    if desired is None:
        raise OSError(f"{desired_image}: cannot read the desired image")
    intr = parse_intrinsics(intrinsics, desired.shape[1], desired.shape[0])
    pipeline = build_pipeline({}, intr, depth, desired_image=desired)
    with VideoFrames(source, intr) as video:
        records = list(ServoLoop(pipeline, frames=iter(video)).run(max_frames))
    rows = _rows(records, [f"frame {r.index}" for r in records])
    return _result(source, intr, rows, False, None), records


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


def _result(source, intrinsics, rows, has_q: bool, matches) -> dict:
    return {"directory": str(source), "intrinsics": intrinsics.to_dict(), "frames": len(rows),
            "valid": sum(r["valid"] for r in rows),
            "lost": [r["file"] for r in rows if not r["valid"]], "has_q": has_q,
            "matches_recorded": matches, "rows": rows}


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
    if Path(source).is_dir():
        result, _ = replay(source)
    else:
        camera = int(source) if source.isdigit() else source
        result, _ = replay_video(camera, args.desired, args.depth, args.intrinsics, args.max_frames)
    if not result["rows"]:
        raise ValueError(f"{source}: no frames")
    if args.csv:
        write_csv(args.csv, result["rows"])
    if args.plot:
        plot(args.plot, result["rows"], result["intrinsics"]["fx"], result["intrinsics"]["fy"])
    match = {None: "no recorded commands to compare", True: "replayed commands equal the recorded ones",
             False: "replayed commands DIFFER from the recorded ones"}[result["matches_recorded"]]
    lines = [f"{result['directory']}: {result['frames']} frames, {result['valid']} with the target",
             f"  lost: {', '.join(result['lost']) or 'none'}", f"  {match}"]
    last = result["rows"][-1]
    lines.append(f"  last frame {last['file']}: v_c = [{', '.join(f'{v:+.4f}' for v in last['v_c'])}]")
    args.text = "\n".join(lines)
    return result

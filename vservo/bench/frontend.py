"""Bench section "frontend": the front end per 640×480 frame against bare OpenCV calls, interleaved.

1. features + control law vs a bare `cv2.moments` of the same frame (a synthetic grey image of the
   3:2 target, ~180×110 px, slight noise).  Target: < 1 ms median and < 3× the bare call.
2. a tracked `region:dark` target (`vservo.vision.targets`, in its steady state: each frame searched near
   the last) vs today's untracked `extract_features`, on the same frame.  Target: ≤ 1.5×.
3. an AprilTag (36h11, ~120 px) found, refined, its pose and moment features (`vservo.vision.markers`) vs a
   bare `cv2.aruco.ArucoDetector.detectMarkers` of the same frame.  Target: ≤ 1.2×.
"""
from __future__ import annotations

import cv2
import numpy as np

from rigmodel.camera import CameraIntrinsics
from vservo.bench.timing import compare, format_table
from vservo.vision.control import VisualServoLaw
from vservo.vision.features import extract_features
from vservo.vision.markers import detect_tags, dictionary, render_tag, tag_features
from vservo.vision.synthetic import facing_pose, render_target
from vservo.vision.targets import parse_target

TRACKING_TARGET, TAG_TARGET = 1.5, 1.2


def run(quick: bool):
    intr = CameraIntrinsics.from_fov(640, 480, 60.0)
    size, depth = (0.08, 0.05), 0.25
    law = VisualServoLaw(extract_features(render_target(intr, facing_pose(depth, yaw=0.2), size=size), intr), depth,
                         feature_set="paper")
    frame = render_target(intr, facing_pose(0.3, x=0.02, y=-0.01, yaw=0.5), size=size)
    noise = np.random.default_rng(0).integers(0, 8, frame.shape, dtype=np.uint8)
    frame = cv2.add(frame, noise)
    grey_bgr = cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
    assert extract_features(frame, intr).valid

    contenders = {
        "cv2.moments (bare)": lambda: cv2.moments(frame),
        "extract_features": lambda: extract_features(frame, intr),
        "features + law": lambda: law.compute(extract_features(frame, intr)),
        "features + law (BGR)": lambda: law.compute(extract_features(grey_bgr, intr)),
    }
    rows = compare(contenders, rounds=6 if quick else 30, number=30 if quick else 200)
    front = rows["features + law"]
    result = {"rows": rows, "frame": "640x480 uint8 grey",
              "front_end_median_us": front["median_us"], "ratio_to_moments": front["ratio"],
              "meets_1ms": front["median_us"] < 1000.0, "meets_3x": front["ratio"] < 3.0}
    text = format_table("front end per 640×480 frame", rows, "cv2.moments (bare)")
    text += (f"\n  target < 1000 µs and < 3× moments: {front['median_us']:.0f} µs, "
             f"{front['ratio']:.2f}× → {'met' if result['meets_1ms'] and result['meets_3x'] else 'NOT met'}")
    for name, (section, target) in {"tracking": _tracking(frame, intr, quick), "tags": _tags(intr, quick)}.items():
        result[name] = section
        rows = section["rows"]
        reference, contender = list(rows)
        text += "\n" + format_table(f"{name} per 640×480 frame", rows, reference)
        text += (f"\n  target ≤ {target:g}× {reference}: {rows[contender]['ratio']:.2f}× → "
                 f"{'met' if section['meets_target'] else 'NOT met'}")
    return result, text


def _tracking(frame, intr, quick: bool):
    """Rows of today's untracked extraction and a tracked region target, on `frame`."""
    target = parse_target("region:dark")
    assert target.measure(frame, intr).valid  # acquired: what follows is the tracking
    rows = compare({"extract_features": lambda: extract_features(frame, intr),
                    "region:dark tracked": lambda: target.measure(frame, intr)},
                   rounds=6 if quick else 30, number=30 if quick else 200)
    return {"rows": rows, "meets_target": rows["region:dark tracked"]["ratio"] <= TRACKING_TARGET}, TRACKING_TARGET


def _tags(intr, quick: bool):
    """Rows of a bare ArUco detection and the whole tag path (refined corners, pose, moments) on one frame,
    and `parts_us`: what each stage adds, timed in the same interleaved run (`detect_tags` unrefined,
    then with the edge fit, with the pose, with `tag_features`), µs over the row before."""
    frame = np.full((intr.height, intr.width), 200, np.uint8)
    tag = render_tag("apriltag", "36h11", 3, 120)
    y, x = (intr.height - tag.shape[0]) // 2 + 17, (intr.width - tag.shape[1]) // 2 + 31
    frame[y:y + tag.shape[0], x:x + tag.shape[1]] = tag
    frame = cv2.GaussianBlur(frame, (0, 0), 0.7)
    import cv2.aruco as aruco
    bare = aruco.ArucoDetector(dictionary("apriltag", "36h11"))
    assert len(detect_tags(frame, "apriltag", "36h11", intrinsics=intr, tag_size=0.05)) == 1

    def whole():
        return [tag_features(t, intr) for t in detect_tags(frame, "apriltag", "36h11", intrinsics=intr,
                                                                tag_size=0.05)]
    stages = {"detectMarkers (bare)": lambda: bare.detectMarkers(frame),
              "detection bookkeeping": lambda: detect_tags(frame, "apriltag", "36h11", refine="none"),
              "edge fit": lambda: detect_tags(frame, "apriltag", "36h11"),
              "pose": lambda: detect_tags(frame, "apriltag", "36h11", intrinsics=intr, tag_size=0.05),
              "tag: found, pose, moments": whole}
    timed = compare(stages, rounds=6 if quick else 30, number=10 if quick else 50)
    rows = {name: timed[name] for name in ("detectMarkers (bare)", "tag: found, pose, moments")}
    names = list(timed)
    parts = {("tag_features" if later == names[-1] else later): timed[later]["median_us"] - timed[earlier]["median_us"]
             for earlier, later in zip(names, names[1:])}
    return ({"rows": rows, "parts_us": parts, "meets_target": rows["tag: found, pose, moments"]["ratio"] <= TAG_TARGET},
            TAG_TARGET)

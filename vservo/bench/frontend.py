"""Bench section "frontend": features + control law per 640×480 frame vs a bare cv2.moments call.

The frame is a synthetic grey 640×480 image of the 3:2 target (~180×110 px, slight noise); the
reference is `cv2.moments` of that same whole image, timed interleaved in the same run.
Target: front end < 1 ms median and < 3× the bare moments call.
"""
from __future__ import annotations

import cv2
import numpy as np

from rigmodel.camera import CameraIntrinsics
from vservo.bench.timing import compare, format_table
from vservo.control import VisualServoLaw
from vservo.features import extract_features
from vservo.synthetic import facing_pose, render_target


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
    return result, text

"""Measured figures of the calibration chain and of the annotated video (not a test: prints them).

    python tests/calibration_figures.py chain [--seeds 5] [--pattern chessboard:8x5:0.008] [--distortion=K1,K2[,P1,P2]]
                                              [--andreff-in-metres]
    python tests/calibration_figures.py video [--reps 8]

chain: per seed, in the simulator (distortion k1 = −0.2, k2 = 0.05 unless --distortion; noise σ = 1
grey level; the mount turned by ~2° and shifted by ~5 mm from the built-in one), through the CLI:
`vservo capture` of 15 views from HOME → `vservo calibrate camera` (its default model k1, k2, p1, p2)
on all 15 → `vservo calibrate hand-eye` with every method on the first 10; errors against the
simulator's truth.  On the same detections, the principal point error of the other models:
p1 = p2 = 0 fixed (`--zero-tangent-dist`, the default before) and OpenCV's default (k3 free too).

video: servo runs in the simulator (40 iterations, kinematic arm) without a video, with the
annotated camera video, and with the third-person view beside it (160×120, its default budget),
interleaved; the median run time of each and the overhead against no video.
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from rigmodel.calibration_files import load_flange_poses, save_flange_poses, save_hand_eye
from rigmodel.frames import DEFAULT_HAND_EYE
from rigmodel.kinematics import rotation_exp, rotation_log
from vservo.cli import main
from vservo.vision import calibration

METHODS = tuple(calibration.HAND_EYE_METHODS)


def cli(argv) -> dict:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        status = main([*argv, "--json"])
    if status != 0:
        raise SystemExit(f"vservo {' '.join(argv)} failed ({status})")
    return json.loads(out.getvalue())


def chain(args) -> None:
    if args.andreff_in_metres:
        calibration._LENGTH_UNIT["andreff"] = 1.0
    root = Path(tempfile.mkdtemp(prefix="vservo-figures-"))
    worst = {"f_pct": 0.0, "pp_px": 0.0, "k1": 0.0, **{m: [0.0, 0.0] for m in METHODS}}
    worst_pp: dict[str, float] = {}
    true_dist = [float(v) for v in args.distortion.split(",")]
    try:
        for seed in range(args.seeds):
            rng = np.random.default_rng(100 + seed)
            X = DEFAULT_HAND_EYE.copy()
            X[:3, :3] = X[:3, :3] @ rotation_exp(rng.normal(0, 0.03, 3))
            X[:3, 3] += rng.normal(0, 0.005, 3)
            d = root / f"seed{seed}"
            d.mkdir()
            save_hand_eye(d / "mount.json", X)
            views = d / "views"
            cli(["capture", "--out", str(views), "--pattern", args.pattern, "--views", "15", "--kinematic",
                 "--seed", str(seed), f"--sim-distortion={args.distortion}", "--sim-hand-eye", str(d / "mount.json"),
                 "--sim-noise", "1", "--sim-supersample", str(args.supersample)])
            r = cli(["calibrate", "camera", "--images", str(views), "--pattern", args.pattern,
                     "--out", str(d / "camera.yaml")])
            pp_models = principal_point_by_model(views, args.pattern)
            first = d / "first10"
            first.mkdir()
            for f in sorted(views.glob("view_*.png"))[:10]:
                shutil.copy(f, first)
            save_flange_poses(first / "poses.json", load_flange_poses(views / "poses.json")[:10])
            f_pct = [100 * (r["fx"] / 250 - 1), 100 * (r["fy"] / 250 - 1)]
            pp = [r["cx"] - 159.5, r["cy"] - 119.5]
            k1 = r["distortion"][0] - true_dist[0]
            print(f"seed {seed}: {r['used']}/15 views  fx {f_pct[0]:+.3f} %  fy {f_pct[1]:+.3f} %  cx {pp[0]:+.3f} px  "
                  f"cy {pp[1]:+.3f} px  k1 {r['distortion'][0]:+.4f} (error {k1:+.4f})  p1, p2 "
                  f"{r['distortion'][2]:+.5f}, {r['distortion'][3]:+.5f}  RMS {r['rms_px']:.3f} px"
                  f"{'  not identified: ' + ', '.join(r['unidentified']) if r['unidentified'] else ''}")
            print("    principal point off by " + ", ".join(f"{m} {e:.3f} px" for m, e in pp_models.items()))
            worst["f_pct"] = max(worst["f_pct"], *map(abs, f_pct))
            worst["pp_px"] = max(worst["pp_px"], *map(abs, pp))
            for m, e in pp_models.items():
                worst_pp[m] = max(worst_pp.get(m, 0.0), e)
            worst["k1"] = max(worst["k1"], abs(k1))
            line = []
            for m in METHODS:
                h = cli(["calibrate", "hand-eye", "--images", str(first), "--pattern", args.pattern,
                         "--intrinsics", str(d / "camera.yaml"), "--method", m])
                dX = np.linalg.inv(X) @ np.array(h["T_flange_camera"])
                mm, deg = 1e3 * np.linalg.norm(dX[:3, 3]), np.degrees(np.linalg.norm(rotation_log(dX[:3, :3])))
                worst[m] = [max(worst[m][0], mm), max(worst[m][1], deg)]
                line.append(f"{m} {mm:.2f} mm {deg:.3f}° (spread {h['consistency']['rms_mm']:.2f} mm)")
            print("    hand-eye from 10: " + ", ".join(line))
    finally:
        shutil.rmtree(root, ignore_errors=True)
    print(f"worst over {args.seeds} seeds (lens {args.distortion}): |f| {worst['f_pct']:.3f} %, principal point "
          f"{worst['pp_px']:.3f} px (per axis), k1 {worst['k1']:.4f}")
    print("  principal point |Δc| on the same detections: "
          + ", ".join(f"{m} {e:.3f} px" for m, e in worst_pp.items()))
    for m in METHODS:
        print(f"  {m:10s} {worst[m][0]:.3f} mm  {worst[m][1]:.3f}°")


def principal_point_by_model(views: Path, pattern: str) -> dict[str, float]:
    """|Δc| (px, against the sim's (159.5, 119.5)) of three distortion models on the same detections."""
    from vservo.commands.calibrate import load_views
    dets, _ = calibration.detect_all(load_views(views), calibration.Pattern.parse(pattern))
    out = {}
    for name, kw in (("k1,k2,p1,p2 (default)", {}), ("k1,k2 (--zero-tangent-dist)", {"tangential": False}),
                     ("OpenCV's default (k3 too)", {"k3": True})):
        k = calibration.calibrate_camera(dets, (320, 240), **kw).intrinsics
        out[name] = float(np.hypot(k.cx - 159.5, k.cy - 119.5))
    return out


def video(args) -> None:
    from hal.sim import SimCamera, SimRobot, SimScene
    from hal.sim.trials import SCENARIOS, ScenarioCamera, SimTrials
    from vservo.loop.pipeline import build_pipeline
    from vservo.loop.servo import Servo, ServoConfig
    from vservo.outputs.annotate import RunVideo
    from vservo.vision.features import extract_features

    scene = SimScene()
    camera = ScenarioCamera(SimCamera(scene, grey=True), SCENARIOS["clean"])
    trials = SimTrials(scene, camera, seed=1)
    desired = trials.desired_image().image
    pipeline = build_pipeline({}, scene.intrinsics, 0.10, desired_image=desired)
    pipeline.step(desired, trials.desired_configuration)
    robot = SimRobot(scene, kinematic=True)
    s_star = extract_features(desired, scene.intrinsics)
    folder = Path(tempfile.mkdtemp(prefix="vservo-video-"))
    times = {"none": [], "camera": [], "camera+third-person": []}
    sizes = {}
    try:
        for _ in range(args.reps):
            start = trials.draw_start()
            for mode in times:
                video = None
                if mode != "none":
                    side = (lambda: scene.third_person_view(160, 120)) if "third" in mode else None
                    video = RunVideo(folder / f"{mode}.mp4", scene.intrinsics, s_star, desired_image=desired,
                                     third_person=side)
                servo = Servo(pipeline, camera, robot, ServoConfig(max_iter=40, stop_when_converged=False),
                              on_iteration=None if video is None else (lambda rec, fr, v=video: v.add(fr.image, rec)))
                trials.place(robot, start)
                t0 = time.perf_counter()
                servo.run()
                if video is not None:
                    video.close()
                times[mode].append(time.perf_counter() - t0)
                if video is not None:
                    sizes[mode] = (folder / f"{mode}.mp4").stat().st_size / video.frames
    finally:
        shutil.rmtree(folder, ignore_errors=True)
        scene.close()
    base = float(np.median(times["none"]))
    for mode, t in times.items():
        med = float(np.median(t))
        size = f", {sizes[mode] / 1e3:.1f} kB/frame" if mode in sizes else ""
        print(f"{mode:20s} {1e3 * med / 40:.2f} ms/iteration, overhead {100 * (med / base - 1):+.1f} %{size}")


def run(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="what", required=True)
    c = sub.add_parser("chain")
    c.add_argument("--seeds", type=int, default=5)
    c.add_argument("--pattern", default="chessboard:8x5:0.008")
    c.add_argument("--supersample", type=int, default=2)
    c.add_argument("--distortion", default="-0.2,0.05", help="the simulated lens, K1,K2[,P1,P2[,K3]]")
    c.add_argument("--andreff-in-metres", action="store_true", help="hand Andreff's method metres, not mm")
    v = sub.add_parser("video")
    v.add_argument("--reps", type=int, default=8)
    args = p.parse_args(argv)
    chain(args) if args.what == "chain" else video(args)


if __name__ == "__main__":
    run(sys.argv[1:])

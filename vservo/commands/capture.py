"""`vservo capture`: record calibration views, or the desired image, with a robot and a camera opened by name.

    vservo capture --out DIR --pattern chessboard:COLSxROWS:SQUARE_M [--views 15 | --poses F.json] …
    vservo capture --desired OUT.png [--target-size W,H] …

Calibration views: from the present pose, where the camera must see the whole board, the
arm is moved (`Robot.point_move`) to each view, the latest frame is grabbed after
`--settle-time` s, and the flange pose T_base_flange = FK(q) of the joint angles read there is
recorded.  DIR receives `view_000.png`, `view_001.png`, … and `poses.json`
(`{"T_base_flange": [4×4, …]}`, one per image in file-name order, metres) — what
`vservo calibrate camera|hand-eye --images DIR` reads — and `capture.json` (the arm, the joint
angles, the pattern and the options, for the record).  The arm returns to its start at the end.
The arm is --robot's (default the PowerCube; `--base-link`, `--tip-link` for a URDF's chain): its model
gives FK, the inverse kinematics of the views and the default mount, its tip link is the "flange".

The views are given (`--poses F.json`: `{"q": [[n angles], …]}`, or `{"T_base_flange": […]}`
solved by inverse kinematics from the present angles), or planned around the present
pose (`vservo.vision.calibration.plan_views`): the board is located in the present frame with the
nominal intrinsics (`--intrinsics`, default the camera's) and mount (`--hand-eye`, default
the arm's built-in one), and views are drawn at up to `--tilt` degrees about the board, rolled up to
`--roll`, keeping every corner `VIEW_MARGIN_PX` inside the image; a draw the arm cannot reach
within its joint limits is dropped.

Desired image: the present frame is written to OUT.png and its moment features printed;
given the target's size (`--target-size W,H`, metres, a rectangle parallel to the image),
also the depth estimate Z = sqrt(W·H / a) (a = normalized area: the target's area over Z²).
`--target SPEC` (`vservo.vision.targets`: a region, dots, an AprilTag or ArUco tag; `--roi X,Y,W,H` where to
find it) names what is measured; a tag with `--tag-size M` gives its pose, whose depth is printed
instead (and the simulator shows that tag on the target plane).

Simulator (`--backend sim`, or `--camera sim` for a CAN chain in the loop): with `--pattern`
the scene shows the board (on the target); `--sim-distortion`, `--sim-hand-eye`,
`--sim-noise`, `--sim-supersample` set what the simulated camera really is, so that the
calibration has something to find.
"""
from __future__ import annotations

import contextlib
import functools
import json
import logging
import math
import time
from pathlib import Path

import cv2
import numpy as np

from rigmodel.calibration_files import intrinsics_arg, load_flange_poses, load_hand_eye, save_flange_poses
from rigmodel.frames import invert_transform
from vservo.cli import add_json_flag
from vservo.cli_types import (
    add_force_flag,
    add_target_arguments,
    bounded_float,
    bounded_int,
    finite_float,
    float_list,
    output_path,
    positive_float,
    seed,
)
from vservo.cli_types import add_robot_arguments as add_arm_arguments
from vservo.commands.arm_option import arm_keyword, load_robot
from vservo.commands.calibrate import pattern_arg
from vservo.commands.rig import add_robot_arguments, bus_robot, check_robot_arguments, confirm, halting
from vservo.outputs.safe_io import load_json
from vservo.vision.calibration import board_pose, detect, plan_views
from vservo.vision.features import extract_features

logger = logging.getLogger(__name__)

VIEW_MARGIN_PX = 15.0
#: capture's default --max-speed: point-to-point moves between views at this fraction of the limits.
MOVE_SPEED = 0.3
#: A board that the simulated camera sees whole from HOME (10 cm above the target): 8.8 × 6.4 cm with its border.
SIM_PATTERN = "chessboard:8x5:0.008"
MAX_VIEWS = 200


def register(sub):
    p = sub.add_parser("capture", help="record calibration views (images + flange poses) or the desired image")
    add_robot_arguments(p)
    add_arm_arguments(p)
    c = p.add_argument_group("camera")
    c.add_argument("--camera", default="sim", metavar="sim|INDEX|PATH|URL",
                   help="sim (the simulator's camera), or a device index, video file or stream URL")
    c.add_argument("--intrinsics", metavar="FILE|fx,fy,cx,cy",
                   help="nominal intrinsics for planning views and for the features (default: the camera's)")
    c.add_argument("--hand-eye", metavar="FILE", help='nominal mount, JSON {"T_flange_camera": 4×4} '
                   "(default: the arm's built-in one); used to plan views")
    c.add_argument("--camera-timeout", type=positive_float(60.0, "s"), default=1.0,
                   help="a camera without a fresh frame for this long is lost (s)")
    c.add_argument("--settle-time", type=bounded_float(0.0, 60.0, unit="s"), metavar="S",
                   help="wait S seconds after each move before grabbing (default 0 in sim, 0.5 otherwise)")
    k = p.add_argument_group("calibration views")
    k.add_argument("--out", metavar="DIR", help="folder for view_NNN.png, poses.json, capture.json (created)")
    k.add_argument("--pattern", type=pattern_arg, metavar="chessboard:COLSxROWS:SQUARE_M",
                   help="the calibration board (inner corners, metres); in sim it is drawn on the target")
    k.add_argument("--views", type=bounded_int(1, MAX_VIEWS), default=15, help="planned views (default 15)")
    k.add_argument("--poses", metavar="F.json", help='the views instead of planning them: {"q": [[n angles], …]} '
                   'or {"T_base_flange": [4×4, …]}')
    k.add_argument("--tilt", type=bounded_float(0.0, 80.0, unit="°"), default=50.0,
                   help="largest tilt of a planned view about the board, degrees (default 50)")
    k.add_argument("--roll", type=bounded_float(0.0, 180.0, unit="°"), default=30.0,
                   help="largest roll about the optical axis, degrees (default 30)")
    k.add_argument("--seed", type=seed, default=0, help="random seed of the planned views and sim noise (default 0)")
    d = p.add_argument_group("desired image")
    d.add_argument("--desired", type=output_path((".png",)), metavar="OUT.png",
                   help="grab the desired image at the present pose instead")
    d.add_argument("--target-size", type=float_list((2, 2), positive_float(10.0, "m")), metavar="W,H",
                   help="the target rectangle's sides, metres: also estimate the depth")
    add_target_arguments(d, absent="the region found alone; the simulator shows the tag a spec names")
    pol = d.add_mutually_exclusive_group()
    pol.add_argument("--dark", dest="polarity", action="store_const", const="dark",
                     help="the target is darker than the background (default)")
    pol.add_argument("--light", dest="polarity", action="store_const", const="light",
                     help="the target is lighter than the background")
    s = p.add_argument_group("simulated camera (what calibration should find)")
    s.add_argument("--sim-distortion", type=float_list((1, 5), finite_float), metavar="K1[,K2[,P1,P2[,K3]]]",
                   help="lens distortion of the simulated camera (OpenCV order; a negative first value "
                        "needs the = form: --sim-distortion=-0.2,0.05)")
    s.add_argument("--sim-hand-eye", metavar="FILE", help='the simulated mount, JSON {"T_flange_camera": 4×4} '
                   "(default: the arm's built-in one)")
    s.add_argument("--sim-noise", type=bounded_float(0.0, 50.0), default=0.0, help="image noise σ, grey levels")
    s.add_argument("--sim-supersample", type=bounded_int(1, 4), default=2,
                   help="anti-aliasing: render at N× and average down (default 2)")
    add_force_flag(p)
    add_json_flag(p)
    p.set_defaults(func=run, polarity="dark", max_speed=MOVE_SPEED)
    speed = next(a for a in p._actions if a.dest == "max_speed")
    speed.help = (f"move between views at F × the joint velocity limits, F in (0, 1] (default {MOVE_SPEED:g})")


def check_arguments(args) -> None:
    check_robot_arguments(args)
    if (args.out is None) == (args.desired is None):
        raise ValueError("give either --out DIR (calibration views) or --desired OUT.png (the desired image)")
    if args.out is not None:
        if args.pattern is None:
            raise ValueError("--out needs --pattern (the board to look for)")
        out = Path(args.out)
        if out.exists() and (not out.is_dir() or any(out.iterdir())) and not args.force:
            raise ValueError(f"--out {out}: exists and is not an empty folder (--force writes into it)")
        if not out.parent.is_dir():
            raise ValueError(f"--out {out}: folder {out.parent} does not exist (it is not created)")
    elif args.pattern is not None or args.poses is not None:
        raise ValueError("--pattern and --poses are for calibration views (--out), not --desired")
    given = [f for f, v in (("--target", args.target), ("--roi", args.roi), ("--tag-size", args.tag_size)) if v]
    if given and args.desired is None:
        raise ValueError(f"{given[0]} is for the desired image (--desired), not calibration views")
    if args.target is not None:
        _desired_target(args)  # the spec, ROI and tag size checked by meaning before anything is opened
    sim_camera = args.camera == "sim"
    given = [f for f, v in (("--sim-distortion", args.sim_distortion), ("--sim-hand-eye", args.sim_hand_eye),
                            ("--sim-noise", args.sim_noise)) if v]
    if given and not sim_camera:
        raise ValueError(f"{', '.join(given)}: only with --camera sim")
    if args.sim_distortion is not None and len(args.sim_distortion) == 3:
        raise ValueError("--sim-distortion: give K1, K1,K2, K1,K2,P1,P2 or K1,K2,P1,P2,K3")


def _scene_options(args, arm) -> dict:
    """SimScene keyword arguments of the --sim-* options (the board of --pattern, the arm of --robot)."""
    kw = {"seed": args.seed, "supersample": args.sim_supersample, **arm_keyword(arm)}
    if args.sim_distortion:
        dist = tuple(args.sim_distortion)
        kw["distortion"] = dist + (0.0,) * ((4 if len(dist) <= 4 else 5) - len(dist))
    if args.sim_hand_eye:
        kw["hand_eye"] = load_hand_eye(args.sim_hand_eye)
    if args.out is not None:
        kw.update(board_image=args.pattern.board_image(), board_size=args.pattern.board_size())
    elif args.target is not None and _desired_target(args).spec.split(":")[0] in ("apriltag", "aruco"):
        kw["scene_target"] = _desired_target(args).spec
        if args.tag_size is not None:
            kw["tag_size"] = args.tag_size
    return kw


def _desired_target(args):
    """The `vservo.vision.targets` target of --target/--roi/--tag-size (a region/dots spec naming no polarity takes
    --dark/--light's); ValueError naming the option."""
    from vservo.vision.targets import parse_target
    spec = args.target.strip()
    kind, *rest = spec.split(":")
    named = kind.lower() in ("region", "dots") and rest and rest[-1].lower() in ("dark", "light")
    polarity = args.polarity if kind.lower() in ("region", "dots") and not named else None
    try:
        return parse_target(spec, polarity=polarity, roi=args.roi, tag_size=args.tag_size)
    except ValueError as exc:
        flag = "--roi" if str(exc).startswith("ROI") else "--tag-size" if "tag size" in str(exc) else "--target"
        raise ValueError(f"{flag}: {exc}") from None


@contextlib.contextmanager
def open_rig(args, arm):
    """(robot, camera) opened by name for `arm` (the --robot model), closed on exit."""
    from hal import open_camera, open_robot
    scene_kw = _scene_options(args, arm) if args.camera == "sim" else {}
    with contextlib.ExitStack() as stack:
        if args.backend == "sim":
            robot = open_robot("sim", kinematic=args.kinematic, gui=args.gui, **{**arm_keyword(arm), **scene_kw})
            stack.callback(robot.close)
            scene_kw = {}  # the sim camera renders the robot's own scene
        else:
            robot = stack.enter_context(bus_robot(args, arm.home))
        if args.camera == "sim":
            camera = open_camera("sim", robot=robot, **scene_kw)
            if args.sim_noise:
                camera.scene.set_effects(noise_std=args.sim_noise)
        else:
            camera = open_camera(args.camera, intrinsics=functools.partial(intrinsics_arg, args.intrinsics),
                                 timeout=args.camera_timeout)
        stack.callback(camera.close)
        yield robot, camera


def _nominal_intrinsics(args, camera):
    k = camera.intrinsics
    return intrinsics_arg(args.intrinsics, k.width, k.height) if args.intrinsics else k


def run(args) -> dict:
    arm = load_robot(args)
    check_arguments(args)
    if args.settle_time is None:
        args.settle_time = 0.0 if args.backend == "sim" else 0.5
    hand_eye = load_hand_eye(args.hand_eye) if args.hand_eye else arm.hand_eye
    with open_rig(args, arm) as (robot, camera):
        result = (capture_desired(args, arm, robot, camera) if args.desired
                  else capture_views(args, arm, robot, camera, hand_eye))
    args.text = _text(result)
    return result


# ---------------------------------------------------------------------------- desired image
def capture_desired(args, arm, robot, camera) -> dict:
    image = camera.grab().image
    intr = _nominal_intrinsics(args, camera)
    if args.target is None:
        f = extract_features(image, intr, polarity=args.polarity)
    else:
        f = _desired_target(args).measure(image, intr, corners=True)
    if not f.valid:
        raise ValueError(f"no usable target in the present frame ({f.reason}); nothing written")
    if not cv2.imwrite(str(args.desired), image):
        raise OSError(f"--desired {args.desired}: could not be written")
    q = robot.joint_positions()
    out = {"desired": str(args.desired), "robot": arm.name, "features": f.to_dict(), "q": q, "T_base_flange": arm.fk(q),
           "intrinsics": intr.to_dict()}
    if args.target is not None:
        out["target"] = _desired_target(args).spec
    if f.T_camera_target is not None:  # a tag of known size: its depth is its pose's
        out["depth_m"] = float(np.asarray(f.T_camera_target)[2, 3])
    elif args.target_size is not None:
        w, h = args.target_size
        out["target_size_m"] = [w, h]
        out["depth_m"] = math.sqrt(w * h / f.a)
    return out


# ---------------------------------------------------------------------------- calibration views
def _given_targets(path, arm, q0: np.ndarray) -> list[np.ndarray]:
    doc = load_json(path, what="--poses file")
    if isinstance(doc, dict) and "q" in doc:
        qs = np.array(doc["q"], dtype=float)
        if qs.ndim != 2 or qs.shape[1] != arm.n or not len(qs) or not np.all(np.isfinite(qs)):
            raise ValueError(f"--poses {path}: field 'q' must be a non-empty list of {arm.n} finite joint angles "
                             f"(rad) each, the joints of {arm.name}")
        return list(qs)
    targets = []
    for i, T in enumerate(load_flange_poses(path)):
        try:
            targets.append(arm.inverse_kinematics(T, q0))
        except ValueError as exc:
            raise ValueError(f"--poses {path}: T_base_flange[{i}]: {exc}") from None
    return targets


def _planned_targets(args, image, intr, hand_eye, arm, q0: np.ndarray, camera=None) -> list[np.ndarray]:
    found = detect(image, args.pattern, "the present frame")
    if found is None:
        raise ValueError(f"board {args.pattern} not found in the present frame: move the arm so that the camera "
                         f"sees the whole board, then capture{_sim_board_hint(camera, args.pattern)}")
    T_base_camera = arm.fk(q0) @ hand_eye
    flange_from_camera = invert_transform(hand_eye)

    def reachable(T):
        try:
            return arm.inverse_kinematics(T @ flange_from_camera, q0)
        except ValueError:
            return None  # not within the joint limits: plan_views draws again

    views = plan_views(T_base_camera, board_pose(found, intr), args.pattern, intr, args.views,
                       np.random.default_rng(args.seed), tilt_deg=args.tilt, roll_deg=args.roll,
                       margin_px=VIEW_MARGIN_PX, accept=reachable)
    if len(views) < args.views:
        raise ValueError(f"only {len(views)} of {args.views} views are reachable around the present pose; "
                         "lower --tilt or --views, or start nearer the middle of the workspace")
    return [q for _, q in views]


def _sim_board_hint(camera, pattern) -> str:
    """For the simulated camera: the part of the board's plane it sees from here, W·d/f_x × H·d/f_y
    (d the board centre's depth), beside the printed board's size, when the board does not fit."""
    scene = getattr(camera, "scene", None)
    if scene is None or getattr(scene, "board_id", None) is None:
        return ""
    depth = float((invert_transform(scene.camera_pose()) @ scene.board_pose())[2, 3])
    k = camera.intrinsics
    seen = (k.width * depth / k.fx, k.height * depth / k.fy)
    board = pattern.board_size()
    if depth > 0 and board[0] <= seen[0] and board[1] <= seen[1]:
        return ""
    return (f"; the simulated camera sees {100 * seen[0]:.1f} × {100 * seen[1]:.1f} cm of the board's plane "
            f"{100 * depth:.1f} cm away, the board with its border is {100 * board[0]:.1f} × {100 * board[1]:.1f} "
            f"cm: use a smaller one, e.g. {SIM_PATTERN}")


def capture_views(args, arm, robot, camera, hand_eye: np.ndarray) -> dict:
    """The calibration views around the present pose of `robot` (an `arm`, the --robot model: its
    kinematics plan the views and give each view's flange pose), written to --out."""
    q0 = robot.joint_positions()
    first = camera.grab().image
    intr = _nominal_intrinsics(args, camera)
    targets = (_given_targets(args.poses, arm, q0) if args.poses
               else _planned_targets(args, first, intr, hand_eye, arm, q0, camera))
    out = Path(args.out)
    out.mkdir(exist_ok=True)
    confirm(robot, args)
    names, flanges, joints, found = [], [], [], []
    with halting(robot):
        for i, q in enumerate(targets):
            robot.point_move(q, speed=args.max_speed)
            if args.settle_time:
                time.sleep(args.settle_time)
            image = camera.grab().image
            q_read = robot.joint_positions()
            name = f"view_{i:03d}.png"
            if not cv2.imwrite(str(out / name), image):
                raise OSError(f"{out / name}: could not be written")
            names.append(name)
            joints.append(q_read)
            flanges.append(arm.fk(q_read))
            found.append(detect(image, args.pattern, name) is not None)
            logger.info("view %d/%d: %s, board %s", i + 1, len(targets), name, "found" if found[-1] else "NOT found")
        robot.point_move(q0, speed=args.max_speed)
    save_flange_poses(out / "poses.json", flanges)
    meta = {"format": "vservo-capture/1", "robot": arm.name, "pattern": str(args.pattern), "images": names,
            "q": [q.tolist() for q in joints], "board_found": found, "start_q": q0.tolist(),
            "source": f"vservo capture --backend {args.backend} --camera {args.camera}",
            "planned": args.poses is None, "seed": args.seed}
    (out / "capture.json").write_text(json.dumps(meta, indent=1) + "\n")
    return {"out": str(out), "robot": arm.name, "views": len(names), "board_found": int(sum(found)),
            "not_found": [n for n, ok in zip(names, found) if not ok], "pattern": str(args.pattern),
            "poses": str(out / "poses.json"), "intrinsics": intr.to_dict()}


def _text(r: dict) -> str:
    if "desired" in r:
        f = r["features"]
        lines = [f"desired image written to {r['desired']}",
                 f"  features: x_g {f['xg']:+.5f}  y_g {f['yg']:+.5f}  a {f['a']:.6f}  α {f['alpha_deg']:+.3f}°  "
                 f"({f['m00']:.0f} px)"]
        if "target" in r:
            lines[0] += f" (target {r['target']}" + (f", tag {f['tag_id']})" if f.get("tag_id") is not None else ")")
        if "target_size_m" in r:
            w, h = r["target_size_m"]
            lines.append(f"  depth estimate {r['depth_m']:.4f} m (a {w:g} × {h:g} m target parallel to the image)")
        elif "depth_m" in r:
            lines.append(f"  depth {r['depth_m']:.4f} m (the tag's pose, from its size)")
        return "\n".join(lines)
    lines = [f"{r['views']} views written to {r['out']} (poses in {r['poses']}); board {r['pattern']} found in "
             f"{r['board_found']} of them"]
    if r["not_found"]:
        lines.append(f"  board not found in: {', '.join(r['not_found'])}")
    lines.append(f"  next: vservo calibrate camera --images {r['out']} --pattern {r['pattern']} --out camera.yaml")
    return "\n".join(lines)


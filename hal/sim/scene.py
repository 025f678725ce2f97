"""pybullet scene of the eye-in-hand set-up: an arm (`rigmodel.arm.ArmModel`), a table, a planar target.

The arm: the PowerCube's URDF is generated from its DH model (`hal.sim.urdf`); an arm stated by a
URDF (the shipped panda, iiwa14, xarm6, or a user's file) is loaded from that file, its meshes found
relative to the file's folder (pybullet's search path), so a link's mesh shows where the file has
one.  The model's joints are pybullet's joints of the same names (`arm.joint_names`), other joints
(a gripper's fingers) are left at their rest; the camera is mounted on `arm.tip_link`'s link frame
(pybullet's URDF link frame, not its centre of mass) by the hand–eye transform T_tip_camera.

Frames: the pybullet world is the arm's base frame (`arm.base_link`: when it is not the URDF's root,
the body is placed so that it is).  `T_a_b` is the pose of b in a.
The target frame sits at the centre of the target's top face (the target plane), z
along its normal (up, towards the camera), x along the first side of `target_size`.

Camera model (OpenCV axes: x right, y down, z forward).  A point X_c = (X, Y, Z) in
the camera frame projects to u = f_x X/Z + c_x, v = f_y Y/Z + c_y, with pixel (i, j)
*centred* on integer (u, v) = (i, j), the convention of OpenCV image moments.  The
OpenGL matrices given to pybullet implement exactly this:

    view = diag(1, −1, −1, 1) · T_base_camera⁻¹          (OpenCV → OpenGL eye axes)
    proj = [[2f_x/W, 0, 1 − 2c'_x/W, 0], [0, 2f_y/H, 2c'_y/H − 1, 0],
            [0, 0, −(f+n)/(f−n), −2fn/(f−n)], [0, 0, −1, 0]],   c'_x = c_x, c'_y = c_y + 1,

which maps X_c to window coordinates (f_x X/Z + c'_x, f_y Y/Z + c'_y).  TinyRenderer
samples column i at window x = i and, its rows being flipped on output, row j at
window y = j + 1 (measured: a rectangle's pixel centroid is unbiased over sub-pixel
shifts with these offsets); so the pixel centres are the OpenCV ones.  Rendering is
aliased by default: edges are resolved to whole pixels (see `supersample` below).

Lens distortion (optional, `distortion=`, OpenCV's model and order (k1, k2, p1, p2[, k3…])):
the image is the pinhole render resampled.  Output pixel (u_d, v_d) shows the ray of the
undistorted normalized point (x, y) = undistort((u_d, v_d)) (cv2.undistortPoints, iterated),
taken from a pinhole render with the same f_x, f_y over a canvas wide enough for every such
ray (cv2.remap, bilinear; the maps are built once).  `intrinsics` stays the pinhole part (what
an uncalibrated camera reports); `true_intrinsics` carries the distortion too.

Calibration board (optional, `board_image=`): a plane textured with that image (e.g. a
chessboard), `board_size` = (width, height) in metres of the whole image.  Its frame
(`board_pose()`): origin at the image centre on the printed face, x along the image columns,
y towards the image's top row, z out of the print (towards a camera that sees it); so texel
(column c, row r) of a W×H image sits at (x, y) = ((c/W − ½)·width, (½ − r/H)·height).  By
default it lies on the target, lifted `BOARD_LIFT` along the normal (hiding the target).

Anti-aliasing (optional, `supersample=s`): the render is made on an s× finer grid
(`supersampled`) and averaged down (cv2.INTER_AREA over s×s blocks), so an edge is resolved
to 1/s px and a pixel's value is its coverage, as with a real sensor.  It costs about s² the
render time; corner detection on an aliased board is biased by up to ½ px along edges nearly
parallel to the pixel rows or columns.

Target look (`scene_target=`, `hal.sim.shapes`): "rectangle" (default, `target_size`, `target_color`),
"arrow" (a non-symmetric planar arrow in the same bounding box and colour), or a fiducial tag
"apriltag:FAMILY[:ID]" / "aruco:DICT[:ID]" (`tag_size` the black square's side; its white plate
and black modules textured on the target plane; the target frame is then OpenCV's ArUco tag frame).

Exact target (optional, `exact_target=True`; no calibration board): the target is drawn
analytically over a pybullet render of everything else (the target hidden from it, the render at
`supersample`).  Its plate and marks, planar polygons of known pose, are projected exactly (clipped
at the near plane) and each canvas pixel's coverage c by them is its exact area
(`hal.sim.coverage.polygon_coverage`), so that

    I = B·(1 − c_plate) + P·(c_plate − c_marks) + M·c_marks

with B the pybullet render, P and M the plate's and the marks' colours as TinyRenderer shades them
(read from a 3×3 probe render straight above a point of each, once per target orientation: the
shading depends on the face normal and the light, not the view).  An edge is then resolved to the
exact area, better than a 4× supersampled render (to 1/16 of a pixel) at the cost of an aliased one.
Whatever pybullet draws in front of the target (the arm, a distractor) is drawn behind it: keep
them out of the target's line of sight.

Clutter (optional, `clutter=True`, `hal.sim.clutter`, laid out from `seed`): a textured table patch
around the target, dark distractors of the target's size class on it, and a tool always in the
image's bottom-right corner (`occluded`).  TinyRenderer texturing the table costs a full-frame fill (see
below); with `exact_target` the patch is hidden from it instead and drawn where it drew nothing (its
segmentation mask is −1): the texture warped by the patch plane's homography (cv2.warpPerspective,
bilinear) times its shading (probed once, as the target's), the same image to 1 grey level.

Images are rendered by the CPU TinyRenderer without shadows.  By default the table is
fully transparent, which TinyRenderer skips, so the renderer's white background is the
light table (the rasteriser's cost is per filled pixel: a 320×240 frame takes about
2.7 ms instead of 12 ms with a drawn table); `table_color` draws it.
Optional effects (lighting change, blur, noise) are numpy/OpenCV post-processing
driven by one seeded generator.
"""
from __future__ import annotations

import ctypes
import math
import os
import sys
import tempfile
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import pybullet as p
from scipy.spatial.transform import Rotation

from hal.sim import clutter as _clutter
from hal.sim.coverage import polygon_coverage
from hal.sim.shapes import QUIET_MODULES, TargetLook, parse_scene_target
from hal.sim.urdf import BASE_LINK, CAMERA_LINK, FLANGE_LINK, JOINT_NAMES, LINK_NAMES, generate_urdf
from rigmodel.arm import ArmModel
from rigmodel.camera import CameraIntrinsics
from rigmodel.frames import check_transform
from rigmodel.robots import CAMERA_HEIGHT, load_arm

#: 320×240 camera; the default 6 cm × 4 cm target seen from 10 cm spans 150 × 100 px.
DEFAULT_INTRINSICS = CameraIntrinsics(fx=250.0, fy=250.0, cx=159.5, cy=119.5, width=320, height=240)

#: The PowerCube's target (its `ArmModel.target_pose`), on the table under the camera at home: centre
#: (0.45, 0, 0), long side along base y, so that `camera_pose_above_target(0.10, 0.0)` is the camera
#: pose at home (to 0.02 mm: home is given to 0.01°).  Every arm's scene puts the target at its model's.
DEFAULT_TARGET_POSE = np.array([
    [0.0, -1.0, 0.0, 0.45],
    [1.0, 0.0, 0.0, 0.0],
    [0.0, 0.0, 1.0, 0.0],
    [0.0, 0.0, 0.0, 1.0],
])

TARGET_THICKNESS = 0.001   # m; the target is a thin box whose top face is the target plane
BOARD_LIFT = 0.0005        # m; the default board pose: on the target, this far above its top face
TABLE_SIZE = (1.6, 1.6, 0.04)
_FLIP = np.diag([1.0, -1.0, -1.0, 1.0])  # OpenCV camera axes → OpenGL eye axes


@dataclass(frozen=True)
class ImageEffects:
    """Post-processing of rendered images, in this order (grey levels 0..255):

    lighting  I ← gain·I + bias + gradient·255·(u/W − ½)   (a global change plus a ramp across the image)
    blur      Gaussian, standard deviation `blur_sigma` px (0: none)
    noise     additive Gaussian, standard deviation `noise_std` grey levels (0: none)
    then clipped to 0..255.
    """

    noise_std: float = 0.0
    blur_sigma: float = 0.0
    gain: float = 1.0
    bias: float = 0.0
    gradient: float = 0.0

    def __post_init__(self):
        for name in ("noise_std", "blur_sigma"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"image effects: {name} must be >= 0, got {getattr(self, name)}")
        if not self.gain > 0.0:
            raise ValueError(f"image effects: gain must be > 0, got {self.gain}")

    @property
    def identity(self) -> bool:
        return self == ImageEffects()

    def apply(self, image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """The processed uint8 copy of an (H, W, 3) uint8 image."""
        out = image.astype(np.float32)
        if self.gain != 1.0 or self.bias != 0.0 or self.gradient != 0.0:
            ramp = self.gradient * 255.0 * (np.arange(out.shape[1], dtype=np.float32) / out.shape[1] - 0.5)
            out = self.gain * out + (self.bias + ramp)[None, :, None]
        if self.blur_sigma > 0.0:
            out = cv2.GaussianBlur(out, (0, 0), self.blur_sigma)
        if self.noise_std > 0.0:
            out += np.float32(self.noise_std) * rng.standard_normal(out.shape, dtype=np.float32)
        return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def projection_matrix(intr: CameraIntrinsics, near: float, far: float) -> np.ndarray:
    """OpenGL projection (4×4, row-major) of the pinhole intrinsics; see the module doc."""
    if not 0.0 < near < far:
        raise ValueError(f"camera clipping planes: need 0 < near < far, got near={near}, far={far}")
    w, h = float(intr.width), float(intr.height)
    cx, cy = intr.cx, intr.cy + 1.0  # TinyRenderer's sampling positions, see the module doc
    return np.array([
        [2.0 * intr.fx / w, 0.0, 1.0 - 2.0 * cx / w, 0.0],
        [0.0, 2.0 * intr.fy / h, 2.0 * cy / h - 1.0, 0.0],
        [0.0, 0.0, -(far + near) / (far - near), -2.0 * far * near / (far - near)],
        [0.0, 0.0, -1.0, 0.0],
    ])


def supersampled(intr: CameraIntrinsics, s: int) -> CameraIntrinsics:
    """The camera of an s× finer pixel grid whose s×s blocks average to `intr`'s pixels:
    f' = s·f, c' = s·(c + ½) − ½ (pixel centres at integers in both grids), size s·W × s·H."""
    return CameraIntrinsics(s * intr.fx, s * intr.fy, s * (intr.cx + 0.5) - 0.5, s * (intr.cy + 0.5) - 0.5,
                            s * intr.width, s * intr.height)


def _check_intrinsics(intr: CameraIntrinsics) -> CameraIntrinsics:
    if not isinstance(intr, CameraIntrinsics):
        raise ValueError(f"camera intrinsics: expected CameraIntrinsics, got {type(intr).__name__}")
    if intr.dist:
        raise ValueError(f"camera intrinsics: give the pinhole part only; lens distortion {intr.dist} "
                         f"goes in SimScene(distortion=...)")
    return intr


class _Distortion:
    """The pinhole canvas and the cv2.remap maps that turn its render into the distorted image."""

    MAX_CANVAS = 4  # canvas side at most this many times the image's

    def __init__(self, lens: CameraIntrinsics):
        w, h = lens.width, lens.height
        grid = np.stack(np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float)), axis=-1)
        xy = lens.normalize(grid)                              # undistorted rays of the output pixels
        uv = xy * (lens.fx, lens.fy) + (lens.cx, lens.cy)      # …as pinhole pixels
        back = lens.to_pixels(xy) if np.all(np.isfinite(xy)) else None
        if back is None or np.abs(back - grid).max() > 0.01:  # the model folds back within the image
            raise ValueError(f"lens distortion {lens.dist}: not invertible over the image (too strong)")
        lo = np.floor(uv.reshape(-1, 2).min(axis=0)) - 2
        hi = np.ceil(uv.reshape(-1, 2).max(axis=0)) + 2
        size = (hi - lo + 1).astype(int)
        if np.any(size > self.MAX_CANVAS * np.array([w, h])):
            raise ValueError(f"lens distortion {lens.dist}: too strong, the undistorted view would need a "
                             f"{size[0]}×{size[1]} px render for a {w}×{h} image")
        self.canvas = CameraIntrinsics(lens.fx, lens.fy, lens.cx - lo[0], lens.cy - lo[1], int(size[0]), int(size[1]))
        self.map_x = (uv[..., 0] - lo[0]).astype(np.float32)
        self.map_y = (uv[..., 1] - lo[1]).astype(np.float32)

    def apply(self, canvas_image: np.ndarray) -> np.ndarray:
        return cv2.remap(canvas_image, self.map_x, self.map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


@contextmanager
def _stdout_to_stderr():
    """File descriptor 1 sent to 2 meanwhile (C stdio flushed at both ends): what pybullet prints while it
    loads a file stays out of the standard output, which `--json` keeps for its object."""
    libc = ctypes.CDLL(None)
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        os.dup2(2, 1)
        yield
    finally:
        libc.fflush(None)
        os.dup2(saved, 1)
        os.close(saved)


def _pose(position, quaternion) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.reshape(p.getMatrixFromQuaternion(quaternion), (3, 3))
    T[:3, 3] = position
    return T


def _quaternion(R: np.ndarray) -> list[float]:
    """(x, y, z, w) quaternion of a proper rotation matrix, pybullet's order."""
    return Rotation.from_matrix(R).as_quat().tolist()


class SimScene:
    """A pybullet client holding the arm, a table, the target and optional distractors.

    DIRECT (headless) by default; `gui=True` opens the pybullet window.  The arm (default
    `load_arm("powercube")`) is loaded as the module doc says, base fixed at the world origin, the
    camera mounted by `hand_eye` (default the model's, `arm.hand_eye`), and put in configuration `q0`
    (default `arm.home`).  The target is at `target_pose` (default the model's `arm.target_pose`; for a
    model that states none, `CAMERA_HEIGHT` in front of the camera at home, facing it).  The table top is at z = −TARGET_THICKNESS
    so the default target plane is z = 0; the table collides but is drawn only if
    `table_color` is given (otherwise it is the white background, see the module doc).
    `distractors` boxes of random size and colour are strewn on the table (seeded) 10–25 cm
    from the target centre.  `distortion` (lens) and `board_image`/`board_size`/`board_pose`
    (a calibration board) are described in the module doc.
    """

    def __init__(self, intrinsics: CameraIntrinsics = DEFAULT_INTRINSICS, *, gui: bool = False,
                 arm: ArmModel | None = None, hand_eye=None,
                 target_size=(0.06, 0.04), target_pose=None, target_color=(0.05, 0.05, 0.05),
                 table_color=None, effects: ImageEffects | None = None, distractors: int = 0,
                 seed: int = 0, q0=None, near: float = 0.01, far: float = 3.0,
                 light_direction=(0.3, 0.2, 1.0), time_step: float = 1.0 / 240.0, gravity: bool = True,
                 distortion=(), board_image: np.ndarray | None = None, board_size=None, board_pose=None,
                 supersample: int = 1, scene_target: str = "rectangle", tag_size: float = 0.05,
                 exact_target: bool = False, clutter: bool = False):
        #: What rebuilds this scene's look elsewhere (`look_kwargs`): the constructor's arguments but the
        #: window and the effects, which a copy rendering for a camera process leaves out.
        self._look = {"intrinsics": intrinsics, "arm": arm, "hand_eye": hand_eye, "target_size": target_size,
                      "target_pose": target_pose, "target_color": target_color, "table_color": table_color,
                      "distractors": distractors, "seed": seed, "q0": q0, "near": near, "far": far,
                      "light_direction": light_direction, "time_step": time_step, "gravity": gravity,
                      "distortion": distortion, "board_image": board_image, "board_size": board_size,
                      "board_pose": board_pose, "supersample": supersample, "scene_target": scene_target,
                      "tag_size": tag_size, "exact_target": exact_target, "clutter": clutter}
        self._on_close: list = []
        self.arm = arm or load_arm("powercube")
        self.hand_eye = check_transform(self.arm.hand_eye if hand_eye is None else hand_eye,
                                        "hand-eye transform T_flange_camera")
        self.intrinsics = _check_intrinsics(intrinsics)
        self.true_intrinsics = replace(self.intrinsics, dist=tuple(distortion))
        self._distortion = _Distortion(self.true_intrinsics) if self.true_intrinsics.dist else None
        canvas = self.intrinsics if self._distortion is None else self._distortion.canvas
        if not (isinstance(supersample, int) and 1 <= supersample <= 4):
            raise ValueError(f"supersample must be an integer in 1..4, got {supersample!r}")
        self.supersample = supersample
        self._canvas_size = (canvas.width, canvas.height)
        self._proj = projection_matrix(supersampled(canvas, supersample), near, far).T.ravel().tolist()  # column-major
        self._light = [float(v) for v in light_direction]
        self.effects = effects or ImageEffects()
        self._rng = np.random.default_rng(seed)  # image noise
        if not time_step > 0:
            raise ValueError(f"time_step must be > 0, got {time_step}")
        self.time_step = float(time_step)
        size = np.asarray(target_size, dtype=float)
        if size.shape != (2,) or not np.all(size > 0):
            raise ValueError(f"target_size must be two positive lengths (m), got {target_size}")
        #: The target's look (`hal.sim.shapes.TargetLook`); `target_size` its bounding box.
        self.look: TargetLook = parse_scene_target(scene_target, size, tag_size)
        self.target_size = np.asarray(self.look.size, dtype=float)
        if exact_target and board_image is not None:
            raise ValueError("exact_target: not with a calibration board (the board lies over the target)")
        self.exact_target = bool(exact_target)
        self._near, self._far = float(near), float(far)
        self._target_rgba = [*map(float, target_color), 1.0] if self.look.texture is None else [1.0, 1.0, 1.0, 1.0]
        self._shading: tuple[bytes, np.ndarray, np.ndarray] | None = None  # (rotation, P, M) of `exact_target`
        self.clutter = bool(clutter)
        self.clutter_ids: list[int] = []
        self.distractor_outlines: list[np.ndarray] = []  # clutter distractors, target-frame metres
        w, h = self.intrinsics.width, self.intrinsics.height
        self.tool_outline = _clutter.TOOL * (w, h) - 0.5 if self.clutter else None  # image pixels
        self._tool = polygon_coverage([self.tool_outline], 0, 0, w, h)[..., None].astype(np.float32) if clutter else None

        self.client = p.connect(p.GUI if gui else p.DIRECT)
        if self.client < 0:
            raise OSError("pybullet: could not connect" + (" to a GUI (is a display available?)" if gui else ""))
        try:
            self._build(target_pose, target_color, table_color, int(distractors), seed, gravity)
            self.board_id = None
            if board_image is not None:
                self._board(board_image, board_size, board_pose)
            self.set_configuration(self.arm.home if q0 is None else q0)
        except Exception:
            self.close()
            raise

    # ------------------------------------------------------------------ building
    def _build(self, target_pose, target_color, table_color, distractors, seed, gravity):
        c = self.client
        p.setTimeStep(self.time_step, physicsClientId=c)
        p.setGravity(0.0, 0.0, -9.81 if gravity else 0.0, physicsClientId=c)
        self.robot_id = self._load_arm()
        self._map_arm()
        half = np.array(TABLE_SIZE) / 2
        self.table_id = self._static_box(half, (0.4, 0.0, -TARGET_THICKNESS - half[2]), (0, 0, 0, 1), table_color)
        for link in (-1, self._base_index, self.joint_indices[0]):  # the base and the first link stand on the table
            p.setCollisionFilterPair(self.robot_id, self.table_id, link, -1, 0, physicsClientId=c)
        half_t = (self.target_size[0] / 2, self.target_size[1] / 2, TARGET_THICKNESS / 2)
        if self.look.spec == "rectangle":
            self.target_id = self._static_box(half_t, (0, 0, 0), (0, 0, 0, 1), target_color)
        else:
            self.target_id = self._target_mesh(half_t, target_color)
        self.set_target_pose(self._default_target() if target_pose is None else target_pose)
        layout = np.random.default_rng((seed, 1))  # its own stream: image noise does not depend on it
        self.distractor_ids = [self._distractor(layout) for _ in range(distractors)]
        if self.clutter:
            self._build_clutter(np.random.default_rng((seed, 2)))

    def _load_arm(self) -> int:
        """The pybullet body of the arm: its URDF file, with that file's folder on the search path (meshes
        named relative to it, `package://` ones too), or the PowerCube's generated URDF."""
        flags, c = p.URDF_USE_INERTIA_FROM_FILE, self.client
        if self.arm.urdf_path is not None:
            path = Path(self.arm.urdf_path).resolve()
            p.setAdditionalSearchPath(str(path.parent), physicsClientId=c)
            with _stdout_to_stderr():  # the loader's warnings (e.g. an inertia it rejects) are printf'ed
                return p.loadURDF(str(path), useFixedBase=True, flags=flags, physicsClientId=c)
        fd, path = tempfile.mkstemp(suffix=".urdf", prefix="vservo-powercube-")
        try:
            with os.fdopen(fd, "w") as f:
                f.write(generate_urdf(self.arm, self.hand_eye))
            return p.loadURDF(path, useFixedBase=True, flags=flags, physicsClientId=c)
        finally:
            os.unlink(path)

    def _map_arm(self) -> None:
        """`joint_indices`: pybullet's joint of each model joint (by name; the generated URDF's names for a DH
        model); `_tip_index`, `_base_index`: the links of the tip and the base (−1 for the root); the camera:
        the generated URDF's camera link, else the tip link and the hand–eye mount (`_camera`: link, T); the
        body moved so that the base link's frame is the world's."""
        c, body, arm = self.client, self.robot_id, self.arm
        names, tip, base = ((arm.joint_names, arm.tip_link, arm.base_link) if arm.urdf_path is not None
                            else (JOINT_NAMES, LINK_NAMES[FLANGE_LINK], BASE_LINK))
        info = [p.getJointInfo(body, j, physicsClientId=c) for j in range(p.getNumJoints(body, physicsClientId=c))]
        joints = {i[1].decode(): i[0] for i in info}
        links = {i[12].decode(): i[0] for i in info}
        links[p.getBodyInfo(body, physicsClientId=c)[0].decode()] = -1
        missing = [name for name in (*names, tip, base) if name not in (links if name in (tip, base) else joints)]
        if missing:
            raise ValueError(f"simulator: arm {arm.name!r}: pybullet's model has no {', '.join(missing)}")
        self.joint_indices = [joints[name] for name in names]
        self._tip_index, self._base_index = links[tip], links[base]
        self._camera = (self._tip_index, self.hand_eye) if arm.urdf_path is not None else (CAMERA_LINK, np.eye(4))
        if self._base_index >= 0:
            T_world_root = _pose(*p.getBasePositionAndOrientation(body, physicsClientId=c))
            T = np.linalg.solve(self._link_pose(self._base_index), T_world_root)
            p.resetBasePositionAndOrientation(body, T[:3, 3].tolist(), _quaternion(T[:3, :3]), physicsClientId=c)

    def _default_target(self) -> np.ndarray:
        """The model's target pose, or (none stated) `CAMERA_HEIGHT` in front of the camera at home, facing it."""
        if self.arm.target_pose is not None:
            return self.arm.target_pose
        ahead = np.diag([1.0, -1.0, -1.0, 1.0])
        ahead[2, 3] = CAMERA_HEIGHT
        return self.arm.fk(self.arm.home) @ self.hand_eye @ ahead

    def _flat_mesh(self, outline: np.ndarray, z: float, rgba, uvs=None) -> int:
        """A visual-only convex polygon (target-frame outline (N, 2), counter-clockwise) at height z of the
        target frame as built (a fan from its first vertex, facing +z)."""
        n = len(outline)
        kw = {"uvs": uvs} if uvs is not None else {}
        vis = p.createVisualShape(p.GEOM_MESH, vertices=[[x, y, z] for x, y in outline],
                                  indices=[k for i in range(1, n - 1) for k in (0, i, i + 1)],
                                  normals=[[0, 0, 1]] * n, rgbaColor=list(rgba), physicsClientId=self.client, **kw)
        T = self._target_pose
        return p.createMultiBody(0.0, -1, vis, T[:3, 3].tolist(), _quaternion(T[:3, :3]), physicsClientId=self.client)

    def _build_clutter(self, rng: np.random.Generator) -> None:
        """The textured table patch and the distractors of `hal.sim.clutter`, visual only (no collision)."""
        half = _clutter.PATCH / 2
        patch = np.array([[-half, -half], [half, -half], [half, half], [-half, half]])
        self._patch_z, self._patch_pose = -TARGET_THICKNESS + 2e-4, self._target_pose.copy()
        self._patch_texture = _clutter.noise_texture(rng)
        table = self._flat_mesh(patch, self._patch_z, [1, 1, 1, 1], uvs=[[0, 0], [1, 0], [1, 1], [0, 1]])
        p.changeVisualShape(table, -1, textureUniqueId=self._texture(self._patch_texture, "vservo-table-"),
                            physicsClientId=self.client)
        self.clutter_ids = [table]
        # its shading (exact target: `_table_view`): a probe 2 cm in from a corner of the patch, far from the target
        x = y = -half + 0.02
        N = len(self._patch_texture)
        col, row = int((x + half) / _clutter.PATCH * N), int((1 - (y + half) / _clutter.PATCH) * N)
        point = self._patch_pose[:3, :3] @ [x, y, self._patch_z] + self._patch_pose[:3, 3]
        self._patch_shading = self._probe_point(point) / float(self._patch_texture[row, col])
        for d in _clutter.distractor_layout(rng, self.look.plate):
            self.clutter_ids.append(self._flat_mesh(d.outline, -TARGET_THICKNESS / 2, [d.grey] * 3 + [1.0]))
            self.distractor_outlines.append(d.outline)

    def occluded(self, uv, margin: float = 0.0) -> np.ndarray:
        """Whether each pixel of `uv` (N, 2) lies within `margin` px of the clutter's tool (`hal.sim.clutter`);
        all False without clutter."""
        uv = np.atleast_2d(np.asarray(uv, dtype=float))
        if self.tool_outline is None:
            return np.zeros(len(uv), bool)
        contour = self.tool_outline.astype(np.float32).reshape(-1, 1, 2)
        return np.array([cv2.pointPolygonTest(contour, (float(u), float(v)), True) >= -margin for u, v in uv])

    def _static_box(self, half_extents, position, quaternion, rgb) -> int:
        """A fixed box of colour rgb; rgb None: fully transparent, which TinyRenderer skips."""
        rgba = [1.0, 1.0, 1.0, 0.0] if rgb is None else [*map(float, rgb), 1.0]
        if len(rgba) != 4 or not all(0.0 <= v <= 1.0 for v in rgba):
            raise ValueError(f"colour must be three values in [0, 1], got {rgb}")
        c = self.client
        vis = p.createVisualShape(p.GEOM_BOX, halfExtents=list(half_extents), rgbaColor=rgba, physicsClientId=c)
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=list(half_extents), physicsClientId=c)
        return p.createMultiBody(0.0, col, vis, list(position), list(quaternion), physicsClientId=c)

    def _texture(self, image: np.ndarray, prefix: str) -> int:
        """A pybullet texture of a uint8 grey or RGB image."""
        fd, path = tempfile.mkstemp(suffix=".png", prefix=prefix)
        try:
            os.close(fd)
            cv2.imwrite(path, image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
            return p.loadTexture(path, physicsClientId=self.client)
        finally:
            os.unlink(path)

    def _target_mesh(self, half_box, rgb) -> int:
        """The arrow (a triangulated polygon) or the tag (a textured square) on the top face of a
        collision box `half_box`: what pybullet draws of a target that is not the rectangle."""
        c, top = self.client, TARGET_THICKNESS / 2
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=list(half_box), physicsClientId=c)
        if self.look.texture is None:  # the arrow: shaft (two triangles) and head, counter-clockwise from above
            v = self.look.plate
            vis = p.createVisualShape(p.GEOM_MESH, vertices=[[x, y, top] for x, y in v],
                                      indices=[4, 5, 2, 4, 2, 3, 6, 0, 1], normals=[[0, 0, 1]] * len(v),
                                      rgbaColor=self._target_rgba, physicsClientId=c)
            return p.createMultiBody(0.0, col, vis, [0, 0, 0], [0, 0, 0, 1], physicsClientId=c)
        hx, hy = self.target_size / 2
        vis = p.createVisualShape(p.GEOM_MESH, vertices=[[-hx, hy, top], [hx, hy, top], [hx, -hy, top], [-hx, -hy, top]],
                                  indices=[0, 2, 1, 0, 3, 2], uvs=[[0, 1], [1, 1], [1, 0], [0, 0]],
                                  normals=[[0, 0, 1]] * 4, physicsClientId=c)
        body = p.createMultiBody(0.0, col, vis, [0, 0, 0], [0, 0, 0, 1], physicsClientId=c)
        p.changeVisualShape(body, -1, textureUniqueId=self._texture(self.look.texture, "vservo-tag-"),
                            rgbaColor=self._target_rgba, physicsClientId=c)
        return body

    def _board(self, image, size, pose) -> None:
        """The calibration board: a textured quad (two triangles) of `size` metres (module doc).
        (TinyRenderer interpolates texture coordinates perspective-correctly: measured, splitting the
        quad into 16×16 cells changes no detected corner.)"""
        image = np.asarray(image)
        if image.dtype != np.uint8 or image.ndim not in (2, 3) or min(image.shape[:2]) < 2:
            raise ValueError(f"board_image must be a uint8 grey or RGB image, got {image.dtype} {image.shape}")
        size = np.asarray(size if size is not None else (np.nan, np.nan), dtype=float)
        if size.shape != (2,) or not np.all(size > 0):
            raise ValueError(f"board_size must be two positive lengths (m) with board_image, got {size.tolist()}")
        c = self.client
        texture = self._texture(image, "vservo-board-")
        hx, hy = size / 2
        # corners top-left, top-right, bottom-right, bottom-left of the image; texture v = 1 is its top row
        vis = p.createVisualShape(p.GEOM_MESH, vertices=[[-hx, hy, 0], [hx, hy, 0], [hx, -hy, 0], [-hx, -hy, 0]],
                                  indices=[0, 2, 1, 0, 3, 2], uvs=[[0, 1], [1, 1], [1, 0], [0, 0]],
                                  normals=[[0, 0, 1]] * 4, physicsClientId=c)  # both triangles face +z
        self.board_id = p.createMultiBody(0.0, -1, vis, [0, 0, 0], [0, 0, 0, 1], physicsClientId=c)
        p.changeVisualShape(self.board_id, -1, textureUniqueId=texture, rgbaColor=[1, 1, 1, 1], physicsClientId=c)
        self.board_size = size
        if pose is None:
            pose = self._target_pose.copy()
            pose[:3, 3] += BOARD_LIFT * pose[:3, 2]
        self.set_board_pose(pose)

    def _distractor(self, rng: np.random.Generator) -> int:
        """A box 1–3 cm, coloured, on the table 10–25 cm from the target centre."""
        r, phi = rng.uniform(0.10, 0.25), rng.uniform(0.0, 2 * math.pi)
        half = rng.uniform(0.005, 0.015, 3)
        centre = self._target_pose[:3, 3] + r * np.array([math.cos(phi), math.sin(phi), 0.0])
        centre[2] = -TARGET_THICKNESS + half[2]
        yaw = rng.uniform(0.0, math.pi)
        colour = rng.uniform(0.3, 1.0, 3) * (rng.permutation([1.0, 0.6, 0.2]))
        return self._static_box(half, centre, (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)), colour)

    # ----------------------------------------------------------------- the arm
    def configuration(self) -> np.ndarray:
        """Joint angles (n,), rad, in the model's order."""
        states = p.getJointStates(self.robot_id, self.joint_indices, physicsClientId=self.client)
        return np.array([s[0] for s in states])

    def joint_velocities(self) -> np.ndarray:
        states = p.getJointStates(self.robot_id, self.joint_indices, physicsClientId=self.client)
        return np.array([s[1] for s in states])

    def set_configuration(self, q) -> None:
        """Kinematic reset of the arm's n joints to q (zero velocity); ValueError if q is outside the limits."""
        q = np.asarray(q, dtype=float)
        if q.shape != (self.arm.n,) or not np.all(np.isfinite(q)):
            raise ValueError(f"configuration must be {self.arm.n} finite angles, got {q}")
        bad = np.flatnonzero(self.arm.limits.violations(q))
        if bad.size:
            j = bad[0]
            raise ValueError(f"configuration: joint {j + 1} at {q[j]:.6g} rad is outside "
                             f"[{self.arm.limits.lower[j]:.6g}, {self.arm.limits.upper[j]:.6g}]")
        for j, angle in zip(self.joint_indices, q, strict=True):
            p.resetJointState(self.robot_id, j, float(angle), 0.0, physicsClientId=self.client)

    def step(self, n: int = 1) -> None:
        """Advance the physics by n time steps."""
        for _ in range(n):
            p.stepSimulation(physicsClientId=self.client)

    def _link_pose(self, link: int) -> np.ndarray:
        s = p.getLinkState(self.robot_id, link, computeForwardKinematics=True, physicsClientId=self.client)
        return _pose(s[4], s[5])  # URDF link frame, not the inertial frame

    def flange_pose(self) -> np.ndarray:
        """T_base_tip (4×4) as simulated: the link frame of `arm.tip_link` (the PowerCube's flange)."""
        return self._link_pose(self._tip_index)

    def camera_pose(self) -> np.ndarray:
        """T_base_camera = T_base_tip · T_tip_camera (4×4) as simulated (OpenCV camera axes): the pose of the
        generated URDF's camera link, or of an arm's tip link times the mount."""
        link, mount = self._camera
        return self._link_pose(link) @ mount

    # ---------------------------------------------------------------- the target
    def target_pose(self) -> np.ndarray:
        """T_base_target: centre of the target's top face, z along its normal."""
        return self._target_pose.copy()

    def set_target_pose(self, T_base_target) -> None:
        """Move the target so that its top face centre and axes are T_base_target."""
        T = check_transform(T_base_target, "target pose")
        centre = T[:3, 3] - T[:3, 2] * (TARGET_THICKNESS / 2)  # box centre below the top face
        p.resetBasePositionAndOrientation(self.target_id, centre.tolist(), _quaternion(T[:3, :3]),
                                          physicsClientId=self.client)
        self._target_pose = T.copy()

    def board_pose(self) -> np.ndarray:
        """T_base_board of the calibration board (module doc); ValueError if the scene has none."""
        self._need_board()
        return self._board_pose.copy()

    def set_board_pose(self, T_base_board) -> None:
        """Move the calibration board so that its frame (module doc) is T_base_board."""
        self._need_board()
        T = check_transform(T_base_board, "board pose")
        p.resetBasePositionAndOrientation(self.board_id, T[:3, 3].tolist(), _quaternion(T[:3, :3]),
                                          physicsClientId=self.client)
        self._board_pose = T.copy()

    def _need_board(self) -> None:
        if self.board_id is None:
            raise ValueError("this scene has no calibration board (SimScene(board_image=..., board_size=...))")

    def _on_target(self, xy: np.ndarray) -> np.ndarray:
        """Base-frame points (N, 3) of target-plane points (N, 2) (target frame, metres)."""
        xy = np.asarray(xy, dtype=float)
        return xy @ self._target_pose[:3, :2].T + self._target_pose[:3, 3]

    def target_outline(self) -> np.ndarray:
        """The target's plate outline in the base frame (N, 3), counter-clockwise about the normal:
        the rectangle's 4 corners, the arrow's 7 vertices (tip first), a tag's white plate."""
        return self._on_target(self.look.plate)

    def tag_corners(self) -> np.ndarray:
        """A tag target's black-square corners in the base frame (4, 3), ArUco order (`hal.sim.shapes`);
        ValueError if the target is not a tag."""
        return self._on_target(self.look.tag_corners())

    def T_camera_target(self, camera_pose=None) -> np.ndarray:
        """The target's pose in the camera frame (4×4; for a tag, T_camera_tag in OpenCV's ArUco frame),
        from the eye-in-hand camera or `camera_pose` (T_base_camera)."""
        T = self.camera_pose() if camera_pose is None else check_transform(camera_pose, "camera pose")
        return np.linalg.inv(T) @ self._target_pose

    def target_corners(self) -> np.ndarray:
        """The four corners of the target's bounding box (its top face) in the base frame (4, 3),
        counter-clockwise about the normal."""
        sx, sy = self.target_size / 2
        local = np.array([[sx, sy, 0, 1], [-sx, sy, 0, 1], [-sx, -sy, 0, 1], [sx, -sy, 0, 1]])
        return (local @ self._target_pose.T)[:, :3]

    def camera_pose_above_target(self, height: float = 0.10, yaw: float = 0.0) -> np.ndarray:
        """T_base_camera `height` m above the target centre, optical axis along −normal.

        At yaw = 0 the camera x axis is the target x axis (so the target's first side is
        horizontal in the image, α = 0); yaw turns the camera about its optical axis:
        R = [x_t, −y_t, −z_t] · Rz(yaw).
        """
        if not height > 0:
            raise ValueError(f"height above target must be > 0, got {height}")
        T_t = self._target_pose
        c, s = math.cos(yaw), math.sin(yaw)
        T = np.eye(4)
        T[:3, :3] = T_t[:3, :3] @ np.diag([1.0, -1.0, -1.0]) @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        T[:3, 3] = T_t[:3, 3] + height * T_t[:3, 2]
        return T

    # ------------------------------------------------------------------ inverse kinematics
    def configuration_for_camera_pose(self, T_base_camera, q_seed=None, tol: float = 1e-9,
                                      max_iter: int = 300, damping: float = 1e-3) -> np.ndarray:
        """Joint angles (n,) putting the camera at T_base_camera (full 6-DOF pose), from q_seed (default
        `arm.home`): `ArmModel.inverse_kinematics` of the tip pose T_base_camera · T_tip_camera⁻¹.
        Raises ValueError if the pose is not reached to `tol` (m and rad) within the limits."""
        T_c = check_transform(T_base_camera, "camera pose")
        try:
            return self.arm.inverse_kinematics(T_c @ np.linalg.inv(self.hand_eye), q_seed, tol, max_iter, damping)
        except ValueError as exc:
            raise ValueError(f"camera {exc}") from None

    # ------------------------------------------------------------------ camera
    def view_matrix(self, T_base_camera=None) -> np.ndarray:
        """OpenGL view matrix (4×4, row-major) of the camera pose (default: the current one)."""
        T = self.camera_pose() if T_base_camera is None else T_base_camera
        return _FLIP @ np.linalg.inv(T)

    def project(self, points_base, camera_pose=None, *, distorted: bool = True) -> np.ndarray:
        """Predicted pixels (N, 2) of base-frame points (N, 3): u = f_x X/Z + c_x, v = f_y Y/Z + c_y,
        through the lens distortion if the scene has one and `distorted` (`true_intrinsics.to_pixels`;
        without it, where the undistorted image shows them); seen from the eye-in-hand camera, or from
        `camera_pose` (T_base_camera) if given."""
        pts = np.atleast_2d(np.asarray(points_base, dtype=float))
        T_cb = np.linalg.inv(self.camera_pose() if camera_pose is None else check_transform(camera_pose, "camera pose"))
        X = pts @ T_cb[:3, :3].T + T_cb[:3, 3]
        if self._distortion is not None and distorted:
            return self.true_intrinsics.to_pixels(X[:, :2] / X[:, 2:])
        k = self.intrinsics
        return np.column_stack([k.fx * X[:, 0] / X[:, 2] + k.cx, k.fy * X[:, 1] / X[:, 2] + k.cy])

    def _snapshot(self, width: int, height: int, view: np.ndarray, proj, *, segmentation: bool = False):
        """RGB uint8 (height, width, 3) rendered by TinyRenderer; matrices column-major.  With `segmentation`,
        (RGB, body ids (height, width), −1 where nothing is drawn)."""
        flags = 0 if segmentation else p.ER_NO_SEGMENTATION_MASK
        _, _, rgba, _, seg = p.getCameraImage(width, height, view, proj, shadow=0,
                                              lightDirection=self._light, renderer=p.ER_TINY_RENDERER,
                                              flags=flags, physicsClientId=self.client)
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[:, :, :3]
        return (rgb, np.asarray(seg).reshape(height, width)) if segmentation else rgb

    def render(self, camera_pose=None) -> np.ndarray:
        """uint8 RGB image (H, W, 3) from the eye-in-hand camera, lens distortion and effects applied;
        from `camera_pose` (T_base_camera) instead if given, wherever the arm is."""
        return self.apply_effects(self.render_optics(camera_pose))

    def render_optics(self, camera_pose=None) -> np.ndarray:
        """`render` without the effects: what the lens makes of the scene (pinhole, supersampling,
        distortion), the same whichever effects are set."""
        view = self.view_matrix(camera_pose).T.ravel().tolist()  # column-major for OpenGL
        w, h = self._canvas_size
        if self.exact_target:
            camera = self.camera_pose() if camera_pose is None else camera_pose
            table = self._table_view(camera) if self.clutter else None
            hidden = [self.target_id] + ([self.clutter_ids[0]] if table is not None else [])
            self._show(hidden, False)
            try:
                image, seg = self._snapshot(self.supersample * w, self.supersample * h, view, self._proj,
                                            segmentation=True)
            finally:
                self._show(hidden, True)
            if table is not None:  # the table patch where pybullet drew nothing
                image = np.where((seg < 0)[..., None], table, image)
        else:
            image = self._snapshot(self.supersample * w, self.supersample * h, view, self._proj)
        if self.supersample > 1:
            image = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)
        if self.exact_target:
            image = self._draw_target(image, self.camera_pose() if camera_pose is None else camera_pose)
        if self._distortion is not None:
            image = self._distortion.apply(image)
        if self._tool is not None:  # the tool in the camera's view, at exact coverage
            image = np.rint(image * (1.0 - self._tool) + _clutter.TOOL_GREY * self._tool).astype(np.uint8)
        return image

    # ------------------------------------------------------------------ exact target (module doc)
    def _show(self, bodies, shown: bool) -> None:
        """Show or hide (alpha 0: TinyRenderer skips it) the target or the clutter's table patch."""
        for body in bodies:
            rgba = self._target_rgba if body == self.target_id else [1.0, 1.0, 1.0, 1.0]
            p.changeVisualShape(body, -1, rgbaColor=rgba if shown else [*rgba[:3], 0.0], physicsClientId=self.client)

    def _table_view(self, camera_pose) -> np.ndarray | None:
        """The clutter's table patch as the snapshot would show it (module doc, exact target): its texture
        warped by the homography of its plane (bilinear), times its shading, white around it; None if the
        plane's horizon is in the view (a ray would meet the plane behind the camera)."""
        s, (w, h) = self.supersample, self._canvas_size
        k = supersampled(self.intrinsics if self._distortion is None else self._distortion.canvas, s)
        T = np.linalg.inv(check_transform(camera_pose, "camera pose")) @ self._patch_pose  # T_camera_patch
        n, d0 = T[:3, 2], float(T[:3, 2] @ T[:3, 3])   # the plane n·X = d0 in the camera frame
        K = np.array([[k.fx, 0.0, k.cx], [0.0, k.fy, k.cy], [0.0, 0.0, 1.0]])
        corners = np.array([[0, 0, 1], [s * w - 1, 0, 1], [0, s * h - 1, 1], [s * w - 1, s * h - 1, 1]], float)
        if not np.all(d0 / (np.linalg.solve(K, corners.T).T @ n) > 0):
            return None
        size, N, half = _clutter.PATCH, len(self._patch_texture), _clutter.PATCH / 2
        texel = np.array([[size / N, 0.0, 0.5 * size / N - half], [0.0, -size / N, half - 0.5 * size / N], [0, 0, 1]])
        plane = np.column_stack([T[:3, 0], T[:3, 1], T[:3, 3] + self._patch_z * T[:3, 2]])
        H = K @ plane @ texel
        grey = cv2.warpPerspective(self._patch_texture, H, (s * w, s * h), flags=cv2.INTER_LINEAR,
                                   borderMode=cv2.BORDER_CONSTANT, borderValue=255)
        shaded = grey[..., None].astype(np.float32) * self._patch_shading
        inside = cv2.warpPerspective(np.ones_like(self._patch_texture), H, (s * w, s * h), flags=cv2.INTER_NEAREST)
        return np.where(inside[..., None] > 0, np.clip(np.rint(shaded), 0, 255), 255).astype(np.uint8)

    def _probe(self, xy) -> np.ndarray:
        """The RGB (3,) TinyRenderer draws at target-plane point xy (`_probe_point`)."""
        return self._probe_point(self._on_target([xy])[0])

    def _probe_point(self, point) -> np.ndarray:
        """The RGB (3,) TinyRenderer draws at base-frame point `point`: the centre of a 3×3 render
        (f = 100 px) from 5 cm above it along the target's normal."""
        T = self.camera_pose_above_target(0.05)
        T[:3, 3] = np.asarray(point, dtype=float) + 0.05 * self._target_pose[:3, 2]
        probe = CameraIntrinsics(100.0, 100.0, 1.0, 1.0, 3, 3)
        proj = projection_matrix(probe, 0.01, 1.0).T.ravel().tolist()
        return self._snapshot(3, 3, self.view_matrix(T).T.ravel().tolist(), proj)[1, 1].astype(np.float32)

    def _target_shades(self) -> tuple[np.ndarray, np.ndarray]:
        """(P, M): the plate's and the marks' colours as rendered, probed once per target orientation."""
        key = self._target_pose[:3, :3].tobytes()
        if self._shading is None or self._shading[0] != key:
            look = self.look
            if look.tag is None:
                plate = self._probe((0.0, 0.0))  # inside the rectangle and the arrow's shaft
                marks = plate
            else:  # the quiet zone's middle, the black border's
                s, m = look.tag_size, look.module
                plate, marks = self._probe((0.0, s / 2 + QUIET_MODULES * m / 2)), self._probe((0.0, s / 2 - m / 2))
            self._shading = (key, plate, marks)
        return self._shading[1], self._shading[2]

    def _projected(self, polygon: np.ndarray, T_ct: np.ndarray, k: CameraIntrinsics) -> np.ndarray | None:
        """Pixels (N, 2) of a target-plane polygon seen with T_camera_target on canvas `k`, clipped to
        the part between the near and far planes as pybullet clips (Sutherland–Hodgman, plane by plane);
        None if nothing is left."""
        X = polygon @ T_ct[:3, :2].T + T_ct[:3, 3]
        for side, plane in ((1.0, self._near), (-1.0, self._far)):  # keep side·(z − plane) ≥ 0
            d = side * (X[:, 2] - plane)
            if np.all(d >= 0):
                continue
            kept = []
            for a, b, da, db in zip(X, np.roll(X, -1, axis=0), d, np.roll(d, -1), strict=True):
                if da >= 0:
                    kept.append(a)
                if (da >= 0) != (db >= 0):
                    kept.append(a + da / (da - db) * (b - a))
            if len(kept) < 3:
                return None
            X = np.array(kept)
        return np.column_stack([k.fx * X[:, 0] / X[:, 2] + k.cx, k.fy * X[:, 1] / X[:, 2] + k.cy])

    def _draw_target(self, image: np.ndarray, camera_pose) -> np.ndarray:
        """The canvas render `image` (target hidden) with the target drawn at exact coverage (module doc)."""
        k = self.intrinsics if self._distortion is None else self._distortion.canvas
        T_ct = np.linalg.inv(check_transform(camera_pose, "camera pose")) @ self._target_pose
        plate = self._projected(self.look.plate, T_ct, k)
        if plate is None:
            return image
        lo = np.maximum(np.floor(plate.min(axis=0)).astype(int) - 1, 0)
        hi = np.minimum(np.ceil(plate.max(axis=0)).astype(int) + 1, (k.width - 1, k.height - 1))
        if np.any(hi < lo):
            return image
        (x0, y0), (w, h) = lo, hi - lo + 1
        c_plate = polygon_coverage([plate], x0, y0, w, h)
        c_marks = np.zeros_like(c_plate)
        for mark in self.look.marks:  # each on its own box: the cost is the marks' area, not the tag's per mark
            uv = self._projected(mark, T_ct, k)
            if uv is None:
                continue
            a = np.maximum(np.floor(uv.min(axis=0)).astype(int) - 1, lo)
            b = np.minimum(np.ceil(uv.max(axis=0)).astype(int) + 1, hi)
            if np.all(b >= a):
                c_marks[a[1] - y0:b[1] - y0 + 1, a[0] - x0:b[0] - x0 + 1] += polygon_coverage(
                    [uv], a[0], a[1], b[0] - a[0] + 1, b[1] - a[1] + 1)
        c_marks = np.minimum(c_marks, c_plate)
        P, M = self._target_shades()
        out = image.copy()
        roi = out[y0:y0 + h, x0:x0 + w].astype(np.float32)
        cp, cm = c_plate[..., None].astype(np.float32), c_marks[..., None].astype(np.float32)
        roi = roi * (1.0 - cp) + P * (cp - cm) + M * cm
        out[y0:y0 + h, x0:x0 + w] = np.clip(np.rint(roi), 0, 255).astype(np.uint8)
        return out

    def apply_effects(self, image: np.ndarray) -> np.ndarray:
        """The scene's effects (`ImageEffects`, drawing noise from its generator) applied to an
        RGB image from `render_optics`."""
        return image if self.effects.identity else self.effects.apply(image, self._rng)

    def look_kwargs(self) -> dict:
        """Arguments that rebuild this scene, headless and without effects, for a render elsewhere
        (a camera's render process, `hal.sim.camera`): its arm, camera, target, board, distractors
        as constructed.  What changes afterwards (the joint angles, the target's and the board's
        poses) is not in them."""
        return dict(self._look)

    def on_close(self, callback) -> None:
        """Call `callback()` when the scene closes, before it disconnects (e.g. a camera's render process)."""
        self._on_close.append(callback)

    def third_person_view(self, width: int = 320, height: int = 240, *, look_at=(0.22, 0.0, 0.32),
                          distance: float = 1.0, yaw: float = 50.0, pitch: float = -20.0,
                          fov: float = 45.0) -> np.ndarray:
        """The arm seen by an outside pybullet camera, uint8 **BGR** (height, width, 3) (unlike
        `render`, ready for OpenCV and video).  The camera orbits `look_at` (base frame, m) at
        `distance` m, `yaw` degrees about the base z axis and `pitch` degrees of elevation; no effects."""
        view = p.computeViewMatrixFromYawPitchRoll(list(map(float, look_at)), float(distance), float(yaw),
                                                   float(pitch), 0.0, 2, physicsClientId=self.client)
        proj = p.computeProjectionMatrixFOV(float(fov), width / height, 0.05, 10.0, physicsClientId=self.client)
        return cv2.cvtColor(self._snapshot(int(width), int(height), view, proj), cv2.COLOR_RGB2BGR)

    def seed_noise(self, seed) -> None:
        """Restart the image-noise stream from `seed` (anything `numpy.random.default_rng` takes)."""
        self._rng = np.random.default_rng(seed)

    def set_effects(self, **changes) -> None:
        """Change image effects, e.g. `set_effects(gain=0.7, noise_std=4)` (see ImageEffects)."""
        self.effects = replace(self.effects, **changes)

    # ------------------------------------------------------------------ lifetime
    @property
    def connected(self) -> bool:
        return self.client is not None and p.isConnected(physicsClientId=self.client)

    def close(self) -> None:
        """Run the `on_close` callbacks, then disconnect the pybullet client (idempotent)."""
        while self._on_close:
            self._on_close.pop()()
        if self.connected:
            p.disconnect(physicsClientId=self.client)
        self.client = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False

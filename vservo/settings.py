"""The servo loop's settings, stated once: `ServoSettings`, shared by the CLI, the pipeline and recordings.

Everything that defines a servo pipeline besides the camera, s* and the desired depth:

    field        default        meaning (checked in __post_init__)
    gain         3.0            K, 1/s: a number, or 4 numbers [v_x, v_y, v_z, ω_z], in (0, 1000]
                                (K·dt = 0.3 of the feature error removed per iteration)
    dt           0.1            control period, s, in (0.001, 10]
    interaction  "desired"      interaction matrix L̂ at: desired, current, mean
    max_linear   0.2            camera speed limit, m/s, in (0, 10]
    max_angular  π/4            camera rotation rate limit, rad/s, in (0, 10]
    polarity     "dark"         the target is darker (dark) or lighter (light) than the background
    resolver     "critic"       joint resolver: critic, pinv, dls, lqr
    critic       None           the critic file (None: the shipped one for the task)
    task         "pose"         pose: the 6-D step on 7 joints; position: the paper's 3-D step + tool
                                roll (only with the features "paper", whose law has no ω_x, ω_y)
    hand_eye     None           T_flange_camera, a 4×4 rigid transform (None: the built-in mount)
    features     None           visual feature set: moments, paper, points (None: the target's default,
                                "points" for a tag — a square, whose s_x, s_y are undefined —, else "moments",
                                the default)
    target       None           what the front end looks for (`vservo.vision.targets.parse_target` spec): None is
                                today's untracked region of `polarity`, found anew in every frame
                                (`extract_features`); a spec ("region:dark", "dots:4", "apriltag:36h11:0", …)
                                is acquired once then tracked; a region/dots spec sets `polarity`
    roi          None           X, Y, W, H pixels: the part of the first frame the target is acquired in
                                (a region's ROI makes it tracked, "region:<polarity>")
    tag_size     None           the tag's black square side, m (tags only): gives the tag's pose and the
                                desired depth
    law          "ibvs"         ibvs: the image law on `features`; pbvs: position-based servoing on the
                                tag's pose (`vservo.vision.pbvs`; a tag target with `tag_size`)
    robot        "powercube"    the arm: a shipped name (`rigmodel.robots.SHIPPED`) or a URDF file
    base_link    None           the URDF link the chain starts at (None: its root; the shipped arm's own)
    tip_link     None           the URDF link the camera is mounted on (None: the end of the only chain)
    feedforward  False          feed the target's own motion forward in the image law (an estimate of ∂e/∂t,
                                low-pass filtered: `vservo.vision.control.FeedForward`); ibvs only
    secondary    "none"         the resolver's objective in the null space of the task: none, limits,
                                manipulability, posture (`vservo.resolution.secondary`; a recording that names
                                none was made without one)
    critic_step  None           how the critic forms its step: plain, steered
                                (`vservo.resolution.critic.CRITIC_STEPS`; None: what its file names); the critic's
                                only

`vservo servo`'s flags take their defaults (and their help's "default …") from `DEFAULTS`;
`vservo.loop.pipeline.build_pipeline` takes a `ServoSettings` (or a dict for `from_dict`); `vservo servo
--record` stores `to_dict()` in a sequence, and `vservo.loop.sequence` checks a recorded one with
`from_recording` (a recording that names no feature set was made with "paper"; one that names no
target, no law, was made with today's untracked region and the image law).

A refused value raises `SettingsError` (a ValueError) whose message names the field
(`<where>.<field> must be …, got …`); `field` and `problem` let the CLI name its flag instead.
This module imports nothing heavy: the hand-eye transform is checked (rigmodel.frames) and a target
spec parsed (`vservo.vision.targets`, OpenCV) only when one is given.
"""
from __future__ import annotations

import math
import numbers
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields

#: The choices of the named fields.  They are the keys of the modules that implement them
#: (`vservo.resolution.resolver.RESOLVERS`, `vservo.vision.features.POLARITIES`, `vservo.resolution.secondary.NAMES`,
#: `vservo.resolution.critic.CRITIC_STEPS`; tests/test_settings.py, tests/test_secondary.py and tests/test_costate.py
#: check).
FEATURE_SETS = ("moments", "paper", "points")
INTERACTIONS = ("desired", "current", "mean")
POLARITIES = ("dark", "light")
RESOLVERS = ("critic", "pinv", "dls", "lqr")
TASKS = ("pose", "position")
LAWS = ("ibvs", "pbvs")
SECONDARIES = ("none", "limits", "manipulability", "posture")
CRITIC_STEPS = ("plain", "steered")
CHOICES = {"interaction": INTERACTIONS, "polarity": POLARITIES, "resolver": RESOLVERS, "task": TASKS,
           "features": FEATURE_SETS, "law": LAWS, "secondary": SECONDARIES}
#: The target kinds that are fiducial tags (`vservo.vision.targets.TARGET_KINDS`).
TAG_KINDS = ("apriltag", "aruco")
#: A tag's default feature set: its 4 exact corners (a square has no moment axis, no s_x, s_y).
TAG_FEATURES = "points"
#: Numeric fields as (low, high]: the values accepted.
RANGES = {"gain": (0.0, 1e3), "dt": (1e-3, 10.0), "max_linear": (0.0, 10.0), "max_angular": (0.0, 10.0)}
GAIN_AXES = 4  # a per-axis gain: [v_x, v_y, v_z, ω_z]
#: The feature set of a recording that records none (made before feature sets existed).
RECORDED_FEATURES = "paper"


class SettingsError(ValueError):
    """A refused setting: `field`, what is wrong with it (`problem`), and where it came from."""

    def __init__(self, where: str, field: str, problem: str):
        self.where, self.field, self.problem = where, field, problem
        super().__init__(f"{where}.{field} {problem}")


def _number(value) -> float | None:
    """`value` as a finite float, or None if it is not a finite real number (bool included)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        return None
    try:
        value = float(value)
    except OverflowError:  # an integer too large for a float (a 5000-digit number in a JSON file)
        return None
    return value if math.isfinite(value) else None


def _shown(value) -> str:
    """`value` for a message: its repr, at most 80 characters (an integer too long to print by its size)."""
    try:
        text = repr(value)
    except ValueError:  # more digits than Python converts
        return f"an integer of {int(value.bit_length() * math.log10(2)) + 1} digits"
    return text if len(text) <= 80 else text[:77] + "..."


@dataclass(frozen=True)
class ServoSettings:
    """The servo loop's settings (module doc: fields, defaults, meaning); validated on construction."""

    gain: float | tuple[float, ...] = 3.0
    dt: float = 0.1
    interaction: str = "desired"
    max_linear: float = 0.2
    max_angular: float = math.pi / 4
    polarity: str = "dark"
    resolver: str = "critic"
    critic: str | None = None
    task: str = "pose"
    hand_eye: tuple[tuple[float, ...], ...] | None = None
    features: str | None = None
    target: str | None = None
    roi: tuple[int, int, int, int] | None = None
    tag_size: float | None = None
    law: str = "ibvs"
    robot: str = "powercube"
    base_link: str | None = None
    tip_link: str | None = None
    feedforward: bool = False
    secondary: str = "none"
    critic_step: str | None = None

    def __post_init__(self):
        self._check("ServoSettings")

    def _check(self, where: str) -> None:
        """Each field by its meaning (module doc), normalised: numbers as floats, gains and the hand-eye
        transform as tuples.  SettingsError naming the first field refused."""
        def refuse(field: str, problem: str):
            raise SettingsError(where, field, problem)

        for name, (low, high) in RANGES.items():
            value = getattr(self, name)
            many = name == "gain" and isinstance(value, (list, tuple)) and len(value) == GAIN_AXES
            values = [_number(v) for v in (value if many else [value])]
            if any(v is None or not low < v <= high for v in values):
                kind = f"a number or {GAIN_AXES} numbers" if name == "gain" else "a number"
                refuse(name, f"must be {kind} in ({low:g}, {high:g}], got {_shown(value)}")
            object.__setattr__(self, name, tuple(values) if many else values[0])
        self._check_target(refuse)
        for name, choices in CHOICES.items():
            value = getattr(self, name)
            if not isinstance(value, str) or value not in choices:
                refuse(name, f"must be one of {', '.join(choices)}, got {_shown(value)}")
        if self.critic is not None and (not isinstance(self.critic, str) or not self.critic or "\x00" in self.critic):
            refuse("critic", f"must be null or a file name, got {_shown(self.critic)}")
        if self.hand_eye is not None:
            object.__setattr__(self, "hand_eye", _transform(self.hand_eye, f"{where}.hand_eye", refuse))
        if self.task == "position" and self.features != "paper":
            refuse("task", f"position is the paper's 4-DOF law (its step cannot execute ω_x, ω_y): use it with "
                           f"features paper, not {self.features}")
        if self.law == "pbvs" and (not self.is_tag or self.tag_size is None):
            refuse("law", "pbvs servoes on the target's pose: it needs a tag target (apriltag:… or aruco:…) "
                          f"and its tag_size, got target {self.target or 'region:' + str(self.polarity)}"
                          + ("" if not self.is_tag else " without tag_size"))
        if self.critic_step is not None:
            if not isinstance(self.critic_step, str) or self.critic_step not in CRITIC_STEPS:
                refuse("critic_step", f"must be null or one of {', '.join(CRITIC_STEPS)}, got {_shown(self.critic_step)}")
            if self.resolver != "critic":
                refuse("critic_step", f"is the critic's: resolver {self.resolver} forms no critic step")
        if not isinstance(self.feedforward, bool):
            refuse("feedforward", f"must be true or false, got {_shown(self.feedforward)}")
        if self.feedforward and self.law == "pbvs":
            refuse("feedforward", "is the image law's (ibvs): pbvs has no feed-forward of the target's motion")
        if self.is_tag and self.features == "moments":
            refuse("features", "moments: s_x, s_y need an anisotropic target and a tag is a square: use points "
                               "(a tag's default, its 4 corners) or paper")
        self._check_robot(refuse)

    def _check_robot(self, refuse) -> None:
        """robot, base_link, tip_link: the model loads (`rigmodel.load_arm`: a shipped name, or a URDF file whose
        chain has 6 or more revolute joints) — loaded here only for another arm than the default."""
        if not isinstance(self.robot, str) or not self.robot or "\x00" in self.robot:
            refuse("robot", f"must be a shipped arm's name or a URDF file, got {_shown(self.robot)}")
        for name in ("base_link", "tip_link"):
            value = getattr(self, name)
            if value is not None and (not isinstance(value, str) or not value):
                refuse(name, f"must be null or a link name, got {_shown(value)}")
        if (self.robot, self.base_link, self.tip_link) != ("powercube", None, None):
            try:
                self.arm()
            except (OSError, ValueError) as exc:
                refuse("robot", f"{_shown(self.robot)}: {exc}")

    @property
    def is_tag(self) -> bool:
        """Whether the target is a fiducial tag (apriltag:… or aruco:…)."""
        return isinstance(self.target, str) and self.target.split(":")[0] in TAG_KINDS

    def _check_target(self, refuse) -> None:
        """target, roi, tag_size by `vservo.vision.targets.parse_target` (imported only for a spec or a ROI), the
        spec made canonical and a region/dots spec's polarity copied to `polarity`; then features None
        resolved to the target's default."""
        if self.roi is not None and self.target is None and self.polarity in POLARITIES:
            object.__setattr__(self, "target", f"region:{self.polarity}")  # a ROI acquires, then tracks
        if self.tag_size is not None:
            size = _number(self.tag_size)
            if size is None or not 0 < size <= 10:
                refuse("tag_size", f"must be null or the tag's side in metres, in (0, 10], got {_shown(self.tag_size)}")
            object.__setattr__(self, "tag_size", size)
        if self.target is not None:
            if not isinstance(self.target, str):
                refuse("target", f"must be null or a target spec (e.g. region:dark, apriltag:36h11:0), got "
                                 f"{_shown(self.target)}")
            from vservo.vision.targets import parse_roi, parse_target
            try:
                roi = None if self.roi is None else parse_roi(self.roi)
            except ValueError as exc:
                refuse("roi", f"{_shown(self.roi)}: {str(exc).removeprefix(f'ROI {self.roi!r}: ')}")
            if self.tag_size is not None and not self.is_tag:
                refuse("tag_size", f"applies to a tag target (apriltag:…, aruco:…), not {self.target}")
            try:
                target = parse_target(self.target, roi=roi, tag_size=self.tag_size)
            except ValueError as exc:
                problem = str(exc).removeprefix(f"target {self.target!r}: ")
                refuse("target", f"{_shown(self.target)}: {problem}")
            object.__setattr__(self, "target", target.spec)
            object.__setattr__(self, "roi", roi)
            if hasattr(target, "polarity"):
                object.__setattr__(self, "polarity", target.polarity)
        elif self.tag_size is not None:
            refuse("tag_size", "applies to a tag target (apriltag:…, aruco:…); no target is given")
        if self.features is None:
            object.__setattr__(self, "features", TAG_FEATURES if self.is_tag else "moments")

    # ------------------------------------------------------------------ conversions
    @classmethod
    def from_dict(cls, data, where: str = "servo settings") -> ServoSettings:
        """The settings of `data` (field → value, missing ones take the defaults); unknown fields and
        refused values raise SettingsError starting with `where`."""
        if not isinstance(data, Mapping):
            raise ValueError(f"{where} must be an object, got {type(data).__name__}")
        names = [f.name for f in fields(cls)]
        unknown = sorted(str(k) for k in set(data) - set(names))
        if unknown:
            raise ValueError(f"{where}: unknown field(s) {', '.join(unknown)} (known: {', '.join(names)})")
        settings = cls.__new__(cls)  # checked with `where` in the messages, not "ServoSettings"
        for f in fields(cls):
            object.__setattr__(settings, f.name, data.get(f.name, f.default))
        settings._check(where)
        return settings

    @classmethod
    def from_recording(cls, data, where: str = "servo settings") -> ServoSettings:
        """`from_dict` for a recorded sequence's "servo" settings: no "features" means "paper" (no target
        means today's untracked region, no law the image law: the defaults)."""
        if isinstance(data, Mapping) and "features" not in data:
            data = {**data, "features": RECORDED_FEATURES}
        return cls.from_dict(data, where)

    def to_dict(self) -> dict:
        """Every field as plain JSON values (gains and the hand-eye transform as lists; the built-in
        mount's transform when `hand_eye` is None), in field order: what a recording stores."""
        out = asdict(self)
        for name in ("gain", "roi"):
            if isinstance(getattr(self, name), tuple):
                out[name] = list(getattr(self, name))
        out["hand_eye"] = [list(row) for row in self.hand_eye_matrix().tolist()]
        return out

    def hand_eye_matrix(self):
        """T_tip_camera as a 4×4 array: `hand_eye`, or the arm's built-in mount (`ArmModel.hand_eye`)."""
        import numpy as np

        return self.arm().hand_eye.copy() if self.hand_eye is None else np.array(self.hand_eye, dtype=float)

    def arm(self):
        """The arm model (`rigmodel.load_arm(robot, base_link, tip_link)`), loaded once per settings object."""
        cached = self.__dict__.get("_arm")
        if cached is None:
            from rigmodel import load_arm
            cached = load_arm(self.robot, self.base_link, self.tip_link)
            object.__setattr__(self, "_arm", cached)
        return cached


def _transform(value, where: str, refuse) -> tuple[tuple[float, ...], ...]:
    """A 4×4 rigid transform (nested lists, tuples or an array) as a tuple of 4 tuples of floats."""
    rows = value.tolist() if hasattr(value, "tolist") else value
    if not (isinstance(rows, (list, tuple)) and len(rows) == 4
            and all(isinstance(r, (list, tuple)) and len(r) == 4 for r in rows)
            and all(_number(v) is not None for r in rows for v in r)):
        refuse("hand_eye", f"must be a 4×4 list of numbers (T_flange_camera), got {_shown(value)}")
    import numpy as np

    from rigmodel.frames import check_transform
    T = check_transform(np.array(rows, dtype=float), where)
    return tuple(tuple(float(v) for v in row) for row in T)


#: The defaults, as one object (the CLI's flags show them).
DEFAULTS = ServoSettings()

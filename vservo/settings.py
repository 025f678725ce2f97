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
    features     "moments"      visual feature set: moments, paper, points

`vservo servo`'s flags take their defaults (and their help's "default …") from `DEFAULTS`;
`vservo.pipeline.build_pipeline` takes a `ServoSettings` (or a dict for `from_dict`); `vservo servo
--record` stores `to_dict()` in a sequence, and `vservo.sequence` checks a recorded one with
`from_recording` (a recording that names no feature set was made with "paper").

A refused value raises `SettingsError` (a ValueError) whose message names the field
(`<where>.<field> must be …, got …`); `field` and `problem` let the CLI name its flag instead.
This module imports nothing heavy: the hand-eye transform is checked (rigmodel.frames) only when
one is given.
"""
from __future__ import annotations

import math
import numbers
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields

#: The choices of the named fields.  They are the keys of the modules that implement them
#: (`vservo.resolver.RESOLVERS`, `vservo.features.POLARITIES`; tests/test_settings.py checks).
FEATURE_SETS = ("moments", "paper", "points")
INTERACTIONS = ("desired", "current", "mean")
POLARITIES = ("dark", "light")
RESOLVERS = ("critic", "pinv", "dls", "lqr")
TASKS = ("pose", "position")
CHOICES = {"interaction": INTERACTIONS, "polarity": POLARITIES, "resolver": RESOLVERS, "task": TASKS,
           "features": FEATURE_SETS}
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
    features: str = "moments"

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
        """`from_dict` for a recorded sequence's "servo" settings: no "features" means "paper"."""
        if isinstance(data, Mapping) and "features" not in data:
            data = {**data, "features": RECORDED_FEATURES}
        return cls.from_dict(data, where)

    def to_dict(self) -> dict:
        """Every field as plain JSON values (gains and the hand-eye transform as lists; the built-in
        mount's transform when `hand_eye` is None), in field order: what a recording stores."""
        out = asdict(self)
        if isinstance(self.gain, tuple):
            out["gain"] = list(self.gain)
        out["hand_eye"] = [list(row) for row in self.hand_eye_matrix().tolist()]
        return out

    def hand_eye_matrix(self):
        """T_flange_camera as a 4×4 array: `hand_eye`, or the built-in mount."""
        import numpy as np

        from rigmodel.frames import DEFAULT_HAND_EYE
        return DEFAULT_HAND_EYE.copy() if self.hand_eye is None else np.array(self.hand_eye, dtype=float)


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

"""argparse types and checks for the vservo CLI: every input checked by its meaning before any work.

A type factory returns a callable for `add_argument(type=…)` that raises
`argparse.ArgumentTypeError` with a message saying what was expected and the bound, so
argparse reports it in the sub-command's usage (exit status 2) before `run` starts:

- `finite_float`; `bounded_float(low, high, open_low=…)`, `positive_float(high)`;
- `bounded_int(low, high)`: also accepts integral floats such as 1e5; `seed` = 0..2³²−1;
- `float_list(count, each)`: comma-separated numbers (e.g. zone radii);
- `vector3(bound)`: X,Y,Z with |each| ≤ bound;
- `output_path(suffixes)`: a file to write: the suffix, an existing writable parent folder
  (missing folders are an error, never created), not a directory.  Whether the file exists
  is checked after parsing by `check_outputs(parser, args)` (`vservo.cli.main` calls it),
  which refuses to overwrite one without `--force` (`add_force_flag`);
- `add_image_limit_argument(parser)` / `image_limits(args)`: `--max-image-pixels`;
- `check_intrinsics(intr, where)`: focal lengths and principal point within sane bounds.
"""
from __future__ import annotations

import argparse
import math
import os
import tempfile
from pathlib import Path

from vservo.safe_io import DEFAULT_IMAGE_LIMITS, ImageLimits

MAX_FOCAL_PX = 1e6
MIN_FOCAL_PX = 1.0


class HelpFormatter(argparse.HelpFormatter):
    """Appends "(default: X)" to a flag's help unless the help mentions the default or there is none."""

    def _get_help_string(self, action):
        text = action.help or ""
        if (action.default not in (None, False, argparse.SUPPRESS) and "default" not in text
                and action.option_strings and action.nargs != 0):
            default = action.default
            if isinstance(default, (list, tuple)):
                default = ",".join(f"{v:g}" if isinstance(v, float) else str(v) for v in default)
            text += f" (default: {default})"
        return text


def _number(text: str, what: str) -> float:
    try:
        value = float(str(text).replace("_", ""))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number ({what})") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number ({what})")
    return value


def finite_float(text: str) -> float:
    """A finite float (NaN and ±inf refused)."""
    return _number(text, "a finite number")


def bounded_float(low: float, high: float, *, open_low: bool = False, unit: str = ""):
    """A finite float in [low, high] ((low, high] with open_low)."""
    bracket = "(" if open_low else "["
    span = f"{bracket}{low:g}, {high:g}]{' ' + unit if unit else ''}"

    def parse(text: str) -> float:
        value = _number(text, f"expected a number in {span}")
        if (value <= low if open_low else value < low) or value > high:
            raise argparse.ArgumentTypeError(f"{text} is outside {span}")
        return value
    parse.__name__ = "number"
    return parse


def positive_float(high: float = 1e12, unit: str = ""):
    """A finite float in (0, high]."""
    return bounded_float(0.0, high, open_low=True, unit=unit)


def bounded_int(low: int, high: int):
    """An integer in [low, high]; "1e5" and "500_000" are accepted, "2.5" is not."""
    def parse(text: str) -> int:
        s = str(text).replace("_", "")
        try:
            value = int(s)
        except ValueError:
            try:
                f = float(s)
            except ValueError:
                raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
            if not (math.isfinite(f) and f == int(f)):
                raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
            value = int(f)
        if not low <= value <= high:
            raise argparse.ArgumentTypeError(f"{text} is outside {low:,}..{high:,}")
        return value
    parse.__name__ = "integer"
    return parse


seed = bounded_int(0, 2 ** 32 - 1)


def float_list(count: tuple[int, int], each):
    """Comma-separated numbers, between count[0] and count[1] of them, each parsed by `each`."""
    def parse(text: str) -> tuple[float, ...]:
        parts = [p for p in str(text).split(",") if p.strip()]
        if not count[0] <= len(parts) <= count[1]:
            raise argparse.ArgumentTypeError(f"{text!r}: expected {count[0]} to {count[1]} comma-separated numbers")
        return tuple(each(p.strip()) for p in parts)
    parse.__name__ = "list"
    return parse


def vector3(bound: float = 10.0, unit: str = "m"):
    """X,Y,Z: three finite numbers, each within ±bound."""
    def parse(text: str):
        import numpy as np
        parts = str(text).split(",")
        if len(parts) != 3:
            raise argparse.ArgumentTypeError(f"point {text!r}: expected three finite numbers X,Y,Z in {unit}")
        try:
            values = np.array([float(v) for v in parts])
        except ValueError:
            raise argparse.ArgumentTypeError(f"point {text!r}: expected three finite numbers X,Y,Z in {unit}") from None
        if not np.all(np.isfinite(values)):
            raise argparse.ArgumentTypeError(f"point {text!r}: expected three finite numbers X,Y,Z in {unit}")
        if np.abs(values).max() > bound:
            raise argparse.ArgumentTypeError(f"point {text!r}: each coordinate must lie within ±{bound:g} {unit}")
        return values
    parse.__name__ = "point"
    return parse


class output_path:  # noqa: N801 — used like the other type factories
    """A file to write: one of `suffixes` (any if empty), in an existing writable folder, not a
    directory.  Marks the action so that `check_outputs` can refuse an existing file without --force."""

    def __init__(self, suffixes: tuple[str, ...] = ()):
        self.suffixes = tuple(s.lower() for s in suffixes)
        self.__name__ = "output path"

    def __call__(self, text: str) -> Path:
        path = Path(text)
        if self.suffixes and path.suffix.lower() not in self.suffixes:
            raise argparse.ArgumentTypeError(f"{text}: the file name must end in {' or '.join(self.suffixes)}")
        parent = path.parent
        if not parent.is_dir():
            raise argparse.ArgumentTypeError(f"{text}: folder {parent} does not exist (it is not created)")
        if path.is_dir():
            raise argparse.ArgumentTypeError(f"{text}: is a directory, not a file")
        try:  # a real write test (permission bits say nothing for root, /proc or a read-only mount)
            if path.exists():
                with open(path, "ab"):
                    pass
            else:
                fd, probe = tempfile.mkstemp(dir=parent, prefix=".vservo-write-test-")
                os.close(fd)
                os.unlink(probe)
        except OSError as exc:
            where = f"folder {parent}" if not path.exists() else "the file"
            raise argparse.ArgumentTypeError(f"{text}: {where} is not writable ({exc.strerror})") from None
        return path


def add_force_flag(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--force", action="store_true", help="overwrite output files that exist")


def check_outputs(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """ValueError for an `output_path` argument naming an existing file when --force is not given."""
    for action in parser._actions:
        if isinstance(action.type, output_path):
            path = getattr(args, action.dest, None)
            if path is not None and Path(path).exists() and not getattr(args, "force", False):
                flag = action.option_strings[0] if action.option_strings else action.dest
                raise ValueError(f"{flag} {path}: the file exists (--force overwrites it)")


def add_image_limit_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--max-image-pixels", type=bounded_int(1, 2_000_000_000),
                        default=DEFAULT_IMAGE_LIMITS.max_pixels, metavar="N",
                        help=f"refuse images of more than N pixels, or (unless N exceeds the default) wider or "
                             f"taller than {DEFAULT_IMAGE_LIMITS.max_width} px; read from the file header "
                             "before decoding")


def image_limits(args: argparse.Namespace) -> ImageLimits:
    """The `ImageLimits` of `--max-image-pixels`."""
    n = getattr(args, "max_image_pixels", DEFAULT_IMAGE_LIMITS.max_pixels)
    if n <= DEFAULT_IMAGE_LIMITS.max_pixels:
        return ImageLimits(max_pixels=n)
    side = min(n, 1_000_000)  # raised: only the pixel count bounds the image
    return ImageLimits(max_width=side, max_height=side, max_pixels=n)


def check_intrinsics(intr, where: str = "intrinsics") -> None:
    """ValueError unless MIN_FOCAL_PX ≤ f_x, f_y ≤ MAX_FOCAL_PX and the principal point lies in
    the image (−½ ≤ c_x ≤ W − ½, −½ ≤ c_y ≤ H − ½, pixel centres at integers)."""
    for name in ("fx", "fy"):
        v = getattr(intr, name)
        if not MIN_FOCAL_PX <= v <= MAX_FOCAL_PX:
            raise ValueError(f"{where}: {name} = {v:g} px is outside [{MIN_FOCAL_PX:g}, {MAX_FOCAL_PX:g}] px")
    for name, size in (("cx", intr.width), ("cy", intr.height)):
        v = getattr(intr, name)
        if not -0.5 <= v <= size - 0.5:
            raise ValueError(f"{where}: {name} = {v:g} px lies outside the {intr.width}×{intr.height} image "
                             f"([-0.5, {size - 0.5:g}])")

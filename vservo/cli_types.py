"""argparse types and checks for the vservo CLI: every input checked by its meaning before any work.

A type factory returns a callable for `add_argument(type=…)` that raises
`argparse.ArgumentTypeError` with a message saying what was expected and the bound, so
argparse reports it in the sub-command's usage (exit status 2) before `run` starts:

- `finite_float`; `bounded_float(low, high, open_low=…)`, `positive_float(high)`;
- `bounded_int(low, high)`: also accepts integral floats such as 1e5; `seed` = 0..2³²−1;
- `float_list(count, each)`: comma-separated numbers (e.g. zone radii);
- `choice_list(choices)`: comma-separated names, each known and given once (`--resolvers`);
- `vector3(bound)`: X,Y,Z with |each| ≤ bound;
- `output_path(suffixes)`: a file to write: the suffix, an existing parent folder where files can
  be created (missing folders are an error, never created), not a folder or a device;
  `output_path(PLOT_SUFFIXES)` for every `--plot`;
- `output_folder()`: a folder to write (`--record DIR`): to create, or an existing writable one.
  After parsing, `check_outputs(parser, args)` (`vservo.cli.main` calls it) refuses an existing
  file or a non-empty folder without `--force` (`add_force_flag`); `output_snapshot` before the
  run and `remove_new_outputs` after a failure or a stop signal remove what the run left half
  written (a file it created or changed, a folder it created, the entries of a folder that was
  empty; never anything in a folder that held files before), so no partial output is left;
- `add_image_limit_argument(parser)` / `image_limits(args)`: `--max-image-pixels`;
"""
from __future__ import annotations

import argparse
import errno
import math
import os
import shutil
import tempfile
from pathlib import Path

from vservo.outputs.safe_io import DEFAULT_IMAGE_LIMITS, ImageLimits


class HelpFormatter(argparse.HelpFormatter):
    """Appends "(default: X)" to a flag's help unless the help mentions the default or there is none."""

    def _get_help_string(self, action):
        text = action.help or ""
        default = action.default  # compared by identity: an array default has no truth value
        if (not any(default is v for v in (None, False, argparse.SUPPRESS)) and "default" not in text
                and action.option_strings and action.nargs != 0):
            if hasattr(default, "tolist"):  # a numpy array or scalar
                default = default.tolist()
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


def choice_list(choices: tuple[str, ...]):
    """Comma-separated names, each one of `choices` and given once, in the order given; an empty
    entry ("pinv,,dls"), a name given twice ("critic,critic") or an unknown one is refused, named."""
    expected = f"a comma-separated subset of {', '.join(choices)}, each once"

    def parse(text: str) -> tuple[str, ...]:
        names = [n.strip() for n in str(text).split(",")]
        for i, name in enumerate(names):
            if not name:
                raise argparse.ArgumentTypeError(f"{text!r}: entry {i + 1} is empty (expected {expected})")
            if name not in choices:
                raise argparse.ArgumentTypeError(f"{text!r}: unknown name {name!r} (expected {expected})")
            if name in names[:i]:
                raise argparse.ArgumentTypeError(f"{text!r}: {name!r} is given twice (expected {expected})")
        return tuple(names)
    parse.__name__ = "list"
    return parse


def vector3(bound: float = 10.0, unit: str = "m"):
    """X,Y,Z: three finite numbers, each within ±bound, as a numpy array (numpy is imported only for
    a value that passes, so a refusal imports none)."""
    def parse(text: str):
        expected = f"point {text!r}: expected three finite numbers X,Y,Z in {unit}"
        parts = str(text).split(",")
        if len(parts) != 3:
            raise argparse.ArgumentTypeError(expected)
        try:
            values = [float(v) for v in parts]
        except ValueError:
            raise argparse.ArgumentTypeError(expected) from None
        if not all(math.isfinite(v) for v in values):
            raise argparse.ArgumentTypeError(expected)
        if max(abs(v) for v in values) > bound:
            raise argparse.ArgumentTypeError(f"point {text!r}: each coordinate must lie within ±{bound:g} {unit}")
        import numpy as np
        return np.array(values)
    parse.__name__ = "point"
    return parse


#: The names of `vservo.resolution.resolver.RESOLVERS`, here so that a parser's choices need no numpy (tests check
#: that the two agree).
RESOLVER_NAMES = ("critic", "pinv", "dls", "lqr")
#: The names of `vservo.resolution.secondary.NAMES` (the null-space objectives), here for the same reason.
SECONDARY_NAMES = ("none", "limits", "manipulability", "posture")
SECONDARY_HELP = ("the resolver's objective in the null space of the task: none (default), limits (away from the "
                  "joint limits), manipulability (toward a larger √det(JJᵀ)), posture (toward the arm's home)")


def add_secondary_argument(parser) -> None:
    """--secondary none|limits|manipulability|posture (`vservo.resolution.secondary`), default none."""
    parser.add_argument("--secondary", choices=SECONDARY_NAMES, default="none", help=SECONDARY_HELP)

#: The file types `--plot` writes: those matplotlib's savefig supports (tests check the list).
PLOT_SUFFIXES = (".png", ".pdf", ".svg", ".svgz", ".eps", ".ps", ".jpg", ".jpeg", ".tif", ".tiff", ".webp",
                 ".gif", ".avif", ".pgf", ".raw", ".rgba")


def _check_writable(folder: Path, text: str, what: str) -> None:
    """ArgumentTypeError unless a file can be created in `folder` (a real test: permission bits say
    nothing for root, /proc or a read-only mount)."""
    try:
        fd, probe = tempfile.mkstemp(dir=folder, prefix=".vservo-write-test-")
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:  # /proc answers ENOENT
        reason = "it takes no new files" if exc.errno == errno.ENOENT else exc.strerror
        raise argparse.ArgumentTypeError(f"{text}: {what} {folder} is not writable ({reason})") from None


class output_path:  # noqa: N801 — used like the other type factories
    """A file to write: one of `suffixes` (any if empty), in an existing folder where files can be
    created; not a folder, not a device or other non-regular file (`/dev/full`).  Marks the action so
    that `check_outputs` refuses an existing file without --force and `output_snapshot` /
    `remove_new_outputs` remove it if the run fails.  `output_path(PLOT_SUFFIXES)` is the type of
    every `--plot`."""

    def __init__(self, suffixes: tuple[str, ...] = ()):
        self.suffixes = tuple(s.lower() for s in suffixes)
        self.__name__ = "output path"

    def __call__(self, text: str) -> Path:
        if not str(text).strip():
            raise argparse.ArgumentTypeError("an empty file name")
        path = Path(text)
        if path.is_dir():
            raise argparse.ArgumentTypeError(f"{text}: is a folder, not a file")
        if path.exists() and not path.is_file():
            raise argparse.ArgumentTypeError(f"{text}: is not a regular file (a device, a pipe or a socket)")
        if self.suffixes and path.suffix.lower() not in self.suffixes:
            raise argparse.ArgumentTypeError(f"{text}: the file name must end in {', '.join(self.suffixes)}")
        parent = path.parent
        if not parent.is_dir():
            raise argparse.ArgumentTypeError(f"{text}: folder {parent} does not exist (it is not created)")
        if path.exists():
            if not os.access(path, os.W_OK):
                raise argparse.ArgumentTypeError(f"{text}: the file is not writable")
        else:
            _check_writable(parent, text, "folder")
        return path


class output_folder:  # noqa: N801 — used like the other type factories
    """A folder to write (e.g. `--record DIR`): one to create, in an existing folder where it can be
    created, or an existing folder where files can be created; not a file or a device.  An existing
    folder that is not empty is refused by `check_outputs` without --force; if the run fails,
    `remove_new_outputs` removes the folder it created, or the entries of a folder that was empty
    (a folder that held files is left as it is).  Usage: `p.add_argument("--record", type=output_folder(), metavar="DIR")`."""

    def __init__(self):
        self.__name__ = "output folder"

    def __call__(self, text: str) -> Path:
        if not str(text).strip():
            raise argparse.ArgumentTypeError("an empty folder name")
        path = Path(text)
        if path.exists() and not path.is_dir():
            kind = "a file" if path.is_file() else "a device, a pipe or a socket"
            raise argparse.ArgumentTypeError(f"{text}: is {kind}, not a folder")
        if path.is_dir():
            _check_writable(path, text, "folder")
            return path
        parent = path.parent
        if not parent.is_dir():
            raise argparse.ArgumentTypeError(f"{text}: folder {parent} does not exist (it is not created)")
        _check_writable(parent, text, "folder")
        return path


def add_force_flag(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--force", action="store_true", help="overwrite output files that exist")


def _output_actions(parser: argparse.ArgumentParser, args: argparse.Namespace):
    """(flag, path, type) of each output argument given in `args`, also in the sub-command chosen."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            chosen = action.choices.get(getattr(args, action.dest, None) or "")
            if chosen is not None:
                yield from _output_actions(chosen, args)
        elif isinstance(action.type, (output_path, output_folder)):
            path = getattr(args, action.dest, None)
            if path is not None:
                flag = action.option_strings[0] if action.option_strings else action.dest
                yield flag, Path(path), action.type


def check_outputs(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """ValueError, without --force, for an `output_path` naming an existing file or an `output_folder`
    naming a folder that is not empty."""
    if getattr(args, "force", False):
        return
    for flag, path, kind in _output_actions(parser, args):
        if isinstance(kind, output_folder):
            if path.is_dir() and any(path.iterdir()):
                raise ValueError(f"{flag} {path}: the folder exists and is not empty (--force overwrites it)")
        elif path.exists():
            raise ValueError(f"{flag} {path}: the file exists (--force overwrites it)")


def _signature(path: Path):
    """What tells a changed entry: (inode, size, mtime in ns), None if it does not exist."""
    try:
        st = path.lstat()
    except OSError:
        return None
    return st.st_ino, st.st_size, st.st_mtime_ns


def output_snapshot(parser: argparse.ArgumentParser, args: argparse.Namespace) -> list[tuple[Path, object]]:
    """The state of every output the arguments name, before the run: per path its signature
    (`_signature`); for an existing empty folder the set of its entries (empty).  An existing folder
    that holds anything (written into with --force) is left out: what the run wrote there cannot be
    told from what others write there meanwhile, so nothing in it is ever removed."""
    snapshot = []
    for _, path, kind in _output_actions(parser, args):
        if isinstance(kind, output_folder) and path.is_dir():
            if not path.is_symlink() and not any(path.iterdir()):
                snapshot.append((path, set()))
        else:
            snapshot.append((path, _signature(path)))
    return snapshot


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    else:
        path.unlink()


def remove_new_outputs(snapshot: list[tuple[Path, object]]) -> list[Path]:
    """Remove what the run created or changed since `output_snapshot`: a file or folder that did not
    exist, or a file whose signature changed; inside a folder that existed empty, its entries (never
    the folder itself).  Returns the paths removed; one that cannot be removed is left (and not
    returned)."""
    removed = []
    for path, before in snapshot:
        if isinstance(before, set):
            candidates = [e for e in path.iterdir() if e.name not in before] if path.is_dir() else []
        else:
            candidates = [path] if _signature(path) not in (None, before) else []
        for entry in candidates:
            try:
                _remove(entry)
            except OSError:
                continue
            removed.append(entry)
    return removed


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


#: The target specs `vservo.vision.targets.parse_target` takes, for the help of --target.
TARGET_SPECS = "region[:dark|light], dots:N[:dark|light], apriltag:FAMILY[:ID], aruco:DICT[:ID]"


def add_target_arguments(group, *, absent: str, default: str | None = None) -> None:
    """--target SPEC (`TARGET_SPECS`; `default`, described as `absent` in the help), --roi X,Y,W,H (pixels of the
    first frame) and --tag-size M (a tag's black square side, metres, in (0, 10]); the spec and the ROI are
    checked by meaning where they are used (`vservo.vision.targets.parse_target`), so a parser stays light."""
    group.add_argument("--target", default=default, metavar="SPEC",
                       help=f"what to look for, acquired once then tracked: {TARGET_SPECS} (default: {absent})")
    group.add_argument("--roi", metavar="X,Y,W,H",
                       help="acquire the target in this part of the first frame (pixels: X, Y ≥ 0, W, H ≥ 1, inside "
                            "the image)")
    group.add_argument("--tag-size", type=positive_float(10.0, "m"), metavar="M",
                       help="a tag's black square side, m: its pose T_camera_tag (and a servo's desired depth, "
                            "instead of --depth)")


def add_robot_arguments(group) -> None:
    """--robot NAME|FILE.urdf (default powercube, the paper's arm), --base-link and --tip-link (a URDF's chain);
    the model is loaded and checked where it is used (`ServoSettings.arm`, `rigmodel.load_arm`)."""
    from rigmodel import DEFAULT_ARM, SHIPPED_ARMS

    group.add_argument("--robot", default=DEFAULT_ARM, metavar="NAME|FILE.urdf",
                       help=f"the arm: {', '.join(SHIPPED_ARMS)} or a URDF file (default {DEFAULT_ARM})")
    group.add_argument("--base-link", metavar="LINK", help="the URDF link the arm's chain starts at (default: its root)")
    group.add_argument("--tip-link", metavar="LINK",
                       help="the URDF link the camera is mounted on (default: the end of the only serial chain)")

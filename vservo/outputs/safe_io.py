"""Defensive file reading: bounded JSON, image headers checked before decoding, .npz headers
checked before loading, and paths confined to a folder.

Nothing is decoded or loaded whose size has not been checked first from the file's own
header: a file is a regular file (never a FIFO or device that could block or never end), at
most a stated number of bytes (read with a bounded read, so a sparse or growing file is never
read whole); an image's width × height comes from its header (PNG IHDR, JPEG SOFn, BMP
info header, PNM header, WebP VP8/VP8L/VP8X) and must lie within `ImageLimits`, and the file
may hold at most what such an image can need (`ImageLimits.max_file_bytes`); an .npz
member's shape and dtype come from its .npy header (numpy format 1.0–3.0) and its size is
bounded before one byte of data is read, object (pickled) arrays are refused; a JSON
document is bounded in bytes and in nesting depth.  Every refusal is a ValueError naming
the file (and the field, where the caller gives one) in our own words.
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import stat
import struct
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # imported where used: `vservo --help` loads this module and needs no numpy
    import numpy as np

MAX_JSON_BYTES = 32 * 1024 * 1024
MAX_JSON_DEPTH = 32
#: Characters of one JSON number at most (a double needs 24): longer ones ("1000…0", 5000 digits) are
#: refused, as are numbers that overflow a double (1e999).
MAX_JSON_NUMBER_CHARS = 100
MAX_NPZ_BYTES = 64 * 1024 * 1024
MAX_ARRAY_BYTES = 64 * 1024 * 1024
_IMAGE_SLACK_BYTES = 1024 * 1024  # metadata, colour profiles, container overhead


@dataclass(frozen=True)
class ImageLimits:
    """The largest image read: width and height each, and width × height (pixels).

    Decoding needs about width × height × channels bytes; the defaults (8192 per side,
    40 Mpixel) keep one decoded image under 120 MB (BGR) whatever the file claims."""

    max_width: int = 8192
    max_height: int = 8192
    max_pixels: int = 40_000_000

    def __post_init__(self):
        for name in ("max_width", "max_height", "max_pixels"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"image limits: {name} must be a positive integer, got {v!r}")

    def max_file_bytes(self, width: int, height: int) -> int:
        """Bytes a width×height file may hold: 16-bit RGBA uncompressed (8 B/pixel, more than any
        PNG/BMP/PNM/JPEG of it needs, zlib's worst case included) plus 1 MiB of metadata."""
        return 8 * width * height + _IMAGE_SLACK_BYTES

    def check(self, width: int, height: int, where: str) -> None:
        if width < 1 or height < 1:
            raise ValueError(f"{where}: image header gives an empty size {width}×{height}")
        if width > self.max_width or height > self.max_height or width * height > self.max_pixels:
            raise ValueError(f"{where}: image is {width}×{height} px, beyond the limit of {self.max_width}×"
                             f"{self.max_height} px and {self.max_pixels:,} pixels (raise it with "
                             f"--max-image-pixels if the image is genuine)")


DEFAULT_IMAGE_LIMITS = ImageLimits()


# ---------------------------------------------------------------------------- files
def open_regular(path, what: str = "file", max_bytes: int | None = None):
    """(binary file object, size) of `path`, a regular file (symlinks followed) of at most max_bytes;
    ValueError if missing, not a regular file or too large.  Opened non-blocking and checked on the
    open descriptor, so a FIFO or device never blocks and cannot be swapped in after the check."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise ValueError(f"{path}: {what} is missing") from None
    except OSError as exc:
        raise ValueError(f"{path}: {what} cannot be read ({exc.strerror})") from None
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode):
        os.close(fd)
        raise ValueError(f"{path}: {what} is not a regular file")
    if max_bytes is not None and st.st_size > max_bytes:
        os.close(fd)
        raise ValueError(f"{path}: {what} is {st.st_size:,} bytes, more than the {max_bytes:,} allowed")
    os.set_blocking(fd, True)
    return os.fdopen(fd, "rb"), st.st_size


def read_bytes(path, max_bytes: int, what: str = "file") -> bytes:
    """The whole file, refused unread if larger than max_bytes (and read with a bounded read)."""
    fh, _ = open_regular(path, what, max_bytes)
    try:
        with fh:
            data = fh.read(max_bytes + 1)
    except OSError as exc:
        raise ValueError(f"{path}: {what} cannot be read ({exc.strerror})") from None
    if len(data) > max_bytes:
        raise ValueError(f"{path}: {what} grew past the {max_bytes:,} bytes allowed while being read")
    return data


def inside_folder(root, name, where: str) -> Path:
    """root/name if it resolves (symlinks followed) inside `root`; ValueError otherwise.

    Absolute names, `..` and symlinks leading out are refused before anything is looked up,
    with one message whatever lies outside, so the refusal says nothing about other files."""
    root_real = Path(root).resolve()
    text = str(name)
    refusal = ValueError(f"{where} = {text!r} does not name a file inside {root} "
                         f"(absolute paths, '..' and links leading out are refused)")
    if not text or "\x00" in text or Path(text).is_absolute() or ".." in Path(text).parts:
        raise refusal
    candidate = (root_real / text).resolve()
    if not candidate.is_relative_to(root_real) or candidate == root_real:
        raise refusal
    return candidate


# ---------------------------------------------------------------------------- JSON
def _depth(doc) -> int:
    """Nesting depth of a parsed JSON value (a scalar is 0), without recursion."""
    deepest, stack = 0, [(doc, 0)]
    while stack:
        value, level = stack.pop()
        if isinstance(value, dict):
            value = value.values()
        elif not isinstance(value, list):
            continue
        level += 1
        deepest = max(deepest, level)
        stack.extend((v, level) for v in value)
    return deepest


class _Refused(str):
    """A JSON number token refused by `_json_number` (kept as text until its field is known)."""


def _json_number(kind):
    """json.loads' parse_int/parse_float: the value, or `_Refused` for a token longer than
    MAX_JSON_NUMBER_CHARS or a float that overflows to ±inf."""
    def parse(token: str):
        if len(token) > MAX_JSON_NUMBER_CHARS:
            return _Refused(token)
        value = kind(token)
        return value if kind is int or math.isfinite(value) else _Refused(token)
    return parse


def _refused_number(doc):
    """(field path, token) of the first refused number in a parsed document, None if there is none;
    the path as `a.b[3]`."""
    stack = [(doc, "")]
    while stack:
        value, path = stack.pop()
        if isinstance(value, _Refused):
            return path or "(the document)", str(value)
        if isinstance(value, dict):
            stack.extend((v, f"{path}.{k}" if path else str(k)) for k, v in reversed(value.items()))
        elif isinstance(value, list):
            stack.extend((v, f"{path}[{i}]") for i, v in reversed(list(enumerate(value))))
    return None


def loads_json(text: str, where: str, max_depth: int = MAX_JSON_DEPTH):
    """Parse JSON text nested at most max_depth deep, each number at most MAX_JSON_NUMBER_CHARS
    characters and finite as a double; ValueError starting with `where` (and naming the field)."""
    try:
        doc = json.loads(text, parse_int=_json_number(int), parse_float=_json_number(float))
    except RecursionError:
        raise ValueError(f"{where}: JSON nested deeper than {max_depth} levels") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{where}: not valid JSON ({exc})") from None
    if _depth(doc) > max_depth:
        raise ValueError(f"{where}: JSON nested deeper than {max_depth} levels")
    refused = _refused_number(doc)
    if refused is not None:
        field, token = refused
        shown = token if len(token) <= 24 else f"{token[:12]}…{token[-6:]}"
        why = (f"{len(token):,} characters, more than the {MAX_JSON_NUMBER_CHARS} a number may have"
               if len(token) > MAX_JSON_NUMBER_CHARS else "too large for a double")
        raise ValueError(f"{where}: field {field!r}: the number {shown} is refused ({why})")
    return doc


def load_json(path, *, max_bytes: int = MAX_JSON_BYTES, max_depth: int = MAX_JSON_DEPTH, what: str = "file"):
    """Parse a JSON file of at most max_bytes, nested at most max_depth deep."""
    data = read_bytes(path, max_bytes, what)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON (not UTF-8 text at byte {exc.start})") from None
    return loads_json(text, str(path), max_depth)


# ---------------------------------------------------------------------------- images
def _png_size(head: bytes):
    if head[12:16] != b"IHDR" or len(head) < 24:
        raise ValueError("PNG without an IHDR header chunk")
    return struct.unpack(">II", head[16:24])


def _jpeg_size(fh, size: int):
    """(width, height) from the first SOFn marker, skipping the segments before it."""
    pos = 2
    while pos + 4 <= size:
        fh.seek(pos)
        marker = fh.read(4)
        if len(marker) < 4 or marker[0] != 0xFF:
            break
        kind = marker[1]
        if kind == 0xFF:  # fill byte
            pos += 1
            continue
        if kind in (0x01, *range(0xD0, 0xD8)):  # markers without a length
            pos += 2
            continue
        length = struct.unpack(">H", marker[2:4])[0]
        if kind in (0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF):
            sof = fh.read(5)
            if len(sof) == 5:
                height, width = struct.unpack(">HH", sof[1:5])
                return width, height
            break
        if kind == 0xDA or length < 2:  # start of scan before any frame header
            break
        pos += 2 + length
    raise ValueError("JPEG without a frame header (SOF)")


def _bmp_size(head: bytes):
    if len(head) < 26:
        raise ValueError("truncated BMP header")
    header = struct.unpack("<I", head[14:18])[0]
    if header == 12:
        width, height = struct.unpack("<HH", head[18:22])
        return width, height
    width, height = struct.unpack("<ii", head[18:26])
    return width, abs(height)


def _pnm_size(head: bytes):
    tokens, i = [], 2
    while len(tokens) < 2 and i < len(head):
        c = head[i:i + 1]
        if c == b"#":
            while i < len(head) and head[i:i + 1] not in (b"\n", b"\r"):
                i += 1
        elif c.isdigit():
            j = i
            while j < len(head) and head[j:j + 1].isdigit():
                j += 1
            tokens.append(int(head[i:j]))
            i = j
            continue
        elif not c.isspace():
            break
        i += 1
    if len(tokens) < 2:
        raise ValueError("PNM header without width and height")
    return tokens[0], tokens[1]


def _webp_size(head: bytes):
    chunk = head[12:16]
    if chunk == b"VP8 " and len(head) >= 30:
        w, h = struct.unpack("<HH", head[26:30])
        return w & 0x3FFF, h & 0x3FFF
    if chunk == b"VP8L" and len(head) >= 25:
        bits = int.from_bytes(head[21:25], "little")
        return (bits & 0x3FFF) + 1, ((bits >> 14) & 0x3FFF) + 1
    if chunk == b"VP8X" and len(head) >= 30:
        return int.from_bytes(head[24:27], "little") + 1, int.from_bytes(head[27:30], "little") + 1
    raise ValueError("WebP without a VP8/VP8L/VP8X header")


IMAGE_FORMATS = ("PNG", "JPEG", "BMP", "PNM", "WebP")


@dataclass(frozen=True)
class ImageHeader:
    format: str
    width: int
    height: int
    file_bytes: int


def image_header(path, limits: ImageLimits = DEFAULT_IMAGE_LIMITS, what: str = "image",
                 formats: tuple[str, ...] | None = None) -> ImageHeader:
    """Format and size of an image file from its header alone, checked against `limits` and
    the file's byte count (`ImageLimits.max_file_bytes`).  Formats: PNG, JPEG, BMP, PNM, WebP
    (or only those in `formats`)."""
    fh, size = open_regular(path, what)
    with fh:
        return _header(fh, size, path, limits, what, formats)


def _header(fh, size: int, path, limits: ImageLimits, what: str, formats) -> ImageHeader:
    """`image_header` on an open file (left open, position moved)."""
    try:
        head = fh.read(64)
        if head.startswith(b"\x89PNG\r\n\x1a\n"):
            fmt, (w, h) = "PNG", _png_size(head)
        elif head.startswith(b"\xff\xd8"):
            fmt, (w, h) = "JPEG", _jpeg_size(fh, size)
        elif head.startswith(b"BM"):
            fmt, (w, h) = "BMP", _bmp_size(head)
        elif head[:1] == b"P" and head[1:2] in b"123456" and len(head) > 2 and head[2:3].isspace():
            fmt, (w, h) = "PNM", _pnm_size(head)
        elif head.startswith(b"RIFF") and head[8:12] == b"WEBP":
            fmt, (w, h) = "WebP", _webp_size(head)
        else:
            fmt = None
    except OSError as exc:
        raise ValueError(f"{path}: {what} cannot be read ({exc.strerror})") from None
    except (ValueError, struct.error) as exc:
        raise ValueError(f"{path}: {what} has an unreadable header: {exc}") from None
    allowed_formats = formats or IMAGE_FORMATS
    if fmt not in allowed_formats:
        raise ValueError(f"{path}: not a {' or '.join(allowed_formats)} {what} "
                         f"({'a ' + fmt + ' file' if fmt else 'unknown signature'})")
    limits.check(w, h, f"{path}")
    allowed = limits.max_file_bytes(w, h)
    if size > allowed:
        raise ValueError(f"{path}: {what} file is {size:,} bytes, more than a {w}×{h} {fmt} image can need "
                         f"({allowed:,}): refused unread")
    return ImageHeader(fmt, w, h, size)


@contextlib.contextmanager
def quiet_opencv():
    """OpenCV's own log (e.g. '[ WARN] … imread_ …') silenced for the block: our messages say it."""
    import cv2
    previous = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    try:
        yield
    finally:
        cv2.utils.logging.setLogLevel(previous)


def read_image(path, limits: ImageLimits = DEFAULT_IMAGE_LIMITS, *, flags: int | None = None,
               what: str = "image", formats: tuple[str, ...] | None = None) -> np.ndarray:
    """Decode an image file after `image_header` has passed it (cv2.IMREAD_UNCHANGED unless
    `flags`): the array has the header's size, in OpenCV's order (grey, BGR or BGRA)."""
    import cv2
    import numpy as np
    fh, size = open_regular(path, what)
    with fh:  # the header checked and the bytes decoded come from one open file
        header = _header(fh, size, path, limits, what, formats)
        fh.seek(0)
        try:
            data = fh.read(header.file_bytes + 1)
        except OSError as exc:
            raise ValueError(f"{path}: {what} cannot be read ({exc.strerror})") from None
    if len(data) != header.file_bytes:
        raise ValueError(f"{path}: {what} changed size while being read")
    with quiet_opencv():
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED if flags is None else flags)
    if image is None:
        raise ValueError(f"{path}: corrupt {header.format} {what} (the header is fine, the data does not decode)")
    if image.shape[:2] != (header.height, header.width):
        raise ValueError(f"{path}: {what} decodes to {image.shape[1]}×{image.shape[0]} px, "
                         f"its header says {header.width}×{header.height}")
    return image


def read_bgr(path, limits: ImageLimits = DEFAULT_IMAGE_LIMITS, what: str = "image",
             formats: tuple[str, ...] | None = None) -> np.ndarray:
    """A uint8 image, grey (H, W) or BGR (H, W, 3) — the project's colour convention; alpha
    is dropped, 16-bit samples are refused (ValueError naming the file)."""
    import cv2
    import numpy as np
    image = read_image(path, limits, what=what, formats=formats)
    if image.dtype != np.uint8:
        raise ValueError(f"{path}: {what} has {image.dtype} samples; 8-bit grey or colour images are expected")
    if image.ndim == 3 and image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    elif image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    return image


# ---------------------------------------------------------------------------- .npz
def _npy_header(fp, name: str, where: str):
    """(shape, dtype) of one .npy member, from its header only."""
    import numpy as np
    try:
        version = np.lib.format.read_magic(fp)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(fp)
        elif version in ((2, 0), (3, 0)):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(fp)
        else:
            raise ValueError(f"unknown .npy version {version}")
    except ValueError as exc:
        raise ValueError(f"{where}: array {name!r} has no valid .npy header ({exc})") from None
    if dtype.hasobject:
        raise ValueError(f"{where}: array {name!r} holds Python objects (pickled data), which is refused")
    return shape, dtype


def load_npz(path, *, max_file_bytes: int = MAX_NPZ_BYTES, max_array_bytes: int = MAX_ARRAY_BYTES,
             what: str = "file", expected: str = "an .npz archive of arrays") -> dict[str, np.ndarray]:
    """The arrays of an .npz file, each size-checked from its .npy header before it is read.

    Refused: a file that is not a zip archive of .npy members ("`expected`" says what it
    should be), a member whose header says more than max_array_bytes, object arrays."""
    import numpy as np
    fh, _ = open_regular(path, what, max_file_bytes)
    try:
        archive = zipfile.ZipFile(fh)
    except (zipfile.BadZipFile, OSError):
        fh.close()
        raise ValueError(f"{path}: not {expected} (the file is not a zip archive of .npy arrays)") from None
    out = {}
    with fh, archive:
        for info in archive.infolist():
            if not info.filename.endswith(".npy"):
                raise ValueError(f"{path}: member {info.filename!r} is not an .npy array; expected {expected}")
            name = info.filename[:-4]
            try:
                with archive.open(info) as fp:
                    shape, dtype = _npy_header(fp, name, str(path))
                nbytes = math.prod(shape) * dtype.itemsize
                if nbytes > max_array_bytes:
                    raise ValueError(f"{path}: array {name!r} is {'×'.join(map(str, shape)) or 'scalar'} {dtype} = "
                                     f"{nbytes:,} bytes, more than the {max_array_bytes:,} allowed")
            except (zipfile.BadZipFile, OSError, EOFError, NotImplementedError, RuntimeError) as exc:
                raise ValueError(f"{path}: array {name!r} cannot be read ({exc})") from None
            try:
                with archive.open(info) as fp:
                    out[name] = np.lib.format.read_array(fp, allow_pickle=False)
            except (zipfile.BadZipFile, OSError, EOFError, NotImplementedError, RuntimeError, ValueError) as exc:
                raise ValueError(f"{path}: array {name!r} cannot be read ({exc})") from None
    return out

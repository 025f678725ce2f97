"""vservo.outputs.safe_io: sizes checked from headers before anything is decoded or loaded; paths kept inside."""
import io
import json
import os
import struct
import zipfile
import zlib

import cv2
import numpy as np
import pytest

from vservo.outputs import safe_io
from vservo.outputs.safe_io import ImageLimits, image_header, inside_folder, load_json, load_npz, read_bgr, read_image
from vservo.resolution.critic import FuzzyCritic


def png_header(width, height, extra=b""):
    """Signature + a genuine IHDR chunk (8-bit grey) + optional bytes: enough for a header check."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    chunk = struct.pack(">I", len(ihdr)) + b"IHDR" + ihdr + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))
    return b"\x89PNG\r\n\x1a\n" + chunk + extra


def image(tmp_path, name, array, params=()):
    path = tmp_path / name
    assert cv2.imwrite(str(path), array, list(params))
    return path


# ---------------------------------------------------------------------------- images
def test_dimensions_are_checked_from_the_header(tmp_path):
    bomb = tmp_path / "bomb.png"
    bomb.write_bytes(png_header(30_000, 30_000, b"\0" * 1000))
    with pytest.raises(ValueError, match=r"bomb\.png: image is 30000×30000 px, beyond the limit of 8192×8192 px "
                                         r"and 40,000,000 pixels.*--max-image-pixels"):
        read_image(bomb)
    wide = tmp_path / "wide.png"
    wide.write_bytes(png_header(9000, 10))
    with pytest.raises(ValueError, match="beyond the limit"):
        image_header(wide)
    assert image_header(wide, ImageLimits(max_width=10_000)).width == 9000  # the limit can be raised


def test_a_file_larger_than_its_image_can_need_is_refused_unread(tmp_path):
    path = image(tmp_path, "small.png", np.zeros((48, 64), np.uint8))
    with open(path, "r+b") as fh:
        fh.truncate(2 * 1024 ** 3)  # a 2 GiB sparse tail
    with pytest.raises(ValueError, match=r"small\.png: image file is 2,147,483,648 bytes, more than a 64×48 PNG "
                                         r"image can need"):
        read_image(path)


@pytest.mark.parametrize("suffix, params", [(".png", ()), (".jpg", (cv2.IMWRITE_JPEG_QUALITY, 90)), (".bmp", ()),
                                            (".pgm", ()), (".ppm", ()), (".webp", (cv2.IMWRITE_WEBP_QUALITY, 80)),
                                            (".webp", (cv2.IMWRITE_WEBP_QUALITY, 101))])
def test_header_sizes_agree_with_the_decoder(tmp_path, suffix, params):
    rng = np.random.default_rng(0)
    grey = suffix == ".pgm"
    array = rng.integers(0, 255, (37, 53) if grey else (37, 53, 3), dtype=np.uint8)
    path = image(tmp_path, f"x{suffix}", array, params)
    header = image_header(path)
    assert (header.width, header.height) == (53, 37)
    assert read_image(path).shape[:2] == (37, 53)


def test_colour_stays_in_opencv_order_and_alpha_is_dropped(tmp_path):
    bgr = np.zeros((8, 10, 3), np.uint8)
    bgr[..., 0], bgr[..., 1], bgr[..., 2] = 10, 20, 30
    np.testing.assert_array_equal(read_bgr(image(tmp_path, "c.png", bgr)), bgr)
    bgra = np.dstack([bgr, np.full((8, 10), 7, np.uint8)])
    np.testing.assert_array_equal(read_bgr(image(tmp_path, "a.png", bgra)), bgr)
    with pytest.raises(ValueError, match="uint16 samples"):
        read_bgr(image(tmp_path, "deep.png", np.zeros((8, 10), np.uint16)))


def test_unknown_corrupt_and_special_files(tmp_path):
    (tmp_path / "t.gif").write_bytes(b"GIF89a" + bytes(100))
    with pytest.raises(ValueError, match=r"t\.gif: not a PNG or JPEG or BMP or PNM or WebP image \(unknown "):
        read_image(tmp_path / "t.gif")
    path = image(tmp_path, "c.png", np.zeros((20, 20), np.uint8) + 100)
    data = path.read_bytes()
    path.write_bytes(data[:33] + bytes(len(data) - 33))
    with pytest.raises(ValueError, match=r"c\.png: corrupt PNG image \(the header is fine"):
        read_image(path)
    os.mkfifo(tmp_path / "fifo.png")  # would block a plain open/read
    with pytest.raises(ValueError, match="not a regular file"):
        read_image(tmp_path / "fifo.png")
    with pytest.raises(ValueError, match="is missing"):
        read_image(tmp_path / "none.png")
    jpeg = tmp_path / "bad.jpg"
    jpeg.write_bytes(b"\xff\xd8\xff\xe0\x00\x10JFIF" + bytes(8) + b"\xff\xda\x00\x02")
    with pytest.raises(ValueError, match="JPEG without a frame header"):
        image_header(jpeg)


def test_opencv_prints_nothing_of_its_own(tmp_path, capfd):
    (tmp_path / "x.png").write_bytes(png_header(10, 10, b"garbage"))
    with pytest.raises(ValueError, match="corrupt PNG"):
        read_image(tmp_path / "x.png")
    assert capfd.readouterr().err == ""


@pytest.mark.parametrize("head", [b"\x89PNG\r\n\x1a\n", b"\x89PNG\r\n\x1a\n\0\0\0\rIHDR\0\0", b"\xff\xd8",
                                  b"\xff\xd8\xff\xc0\x00\x11\x08", b"\xff\xd8\xff\xe0\x00", b"BM\0\0",
                                  b"RIFF\0\0\0\0WEBPVP8 ", b"P5 12"])
def test_a_truncated_header_is_named_never_a_struct_error(tmp_path, head):
    path = tmp_path / "frame.png"
    path.write_bytes(head)
    with pytest.raises(ValueError) as refused:
        read_image(path)
    assert str(refused.value).startswith(f"{path}: image has an unreadable header: ")
    assert "unpack" not in str(refused.value) and "buffer" not in str(refused.value)


# ---------------------------------------------------------------------------- JSON
def test_json_depth_and_size_are_bounded(tmp_path):
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(ValueError, match=r"deep\.json: JSON nested deeper than 32 levels"):
        load_json(deep)
    just = tmp_path / "just.json"
    just.write_text(json.dumps({"a": [[{"b": 1}]]}))
    assert load_json(just, max_depth=4) == {"a": [[{"b": 1}]]}
    with pytest.raises(ValueError, match="deeper than 3"):
        load_json(just, max_depth=3)
    with pytest.raises(ValueError, match=r"just\.json: index is 19 bytes, more than the 10 allowed"):
        load_json(just, max_bytes=10, what="index")
    (tmp_path / "latin.json").write_bytes(b'{"a": "\xe9"}')
    with pytest.raises(ValueError, match="not UTF-8"):
        load_json(tmp_path / "latin.json")


def test_json_numbers_too_long_or_too_large_are_refused_naming_file_and_field(tmp_path):
    doc = tmp_path / "poses.json"
    doc.write_text('{"T_base_flange": [[1, 0.5, 1' + "0" * 5000 + '], [2]]}')  # past Python's int limit
    with pytest.raises(ValueError) as refused:
        load_json(doc)
    text = str(refused.value)
    assert text.startswith(f"{doc}: field 'T_base_flange[0][2]': the number 100000000000…000000 is refused")
    assert "5,001 characters, more than the 100 a number may have" in text and "sys.set_int_max_str_digits" not in text
    doc.write_text('{"servo": {"gain": 1e999}}')
    with pytest.raises(ValueError, match=r"field 'servo\.gain': the number 1e999 is refused \(too large for a double\)"):
        load_json(doc)
    doc.write_text('{"a": [-12345678901234567890, 0.1234567890123456789, 1e308]}')
    assert load_json(doc) == {"a": [-12345678901234567890, 0.1234567890123456789, 1e308]}


# ---------------------------------------------------------------------------- .npz
def npz_with_header(path, shape, dtype="<f8", payload=b""):
    """An .npz whose member claims `shape` in its .npy header but holds only `payload`."""
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": dtype, "fortran_order": False, "shape": shape})
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("weights.npy", b"\x93NUMPY\x01\x00" + header.getvalue()[8:] + payload)


def test_npz_arrays_are_size_checked_from_their_headers(tmp_path):
    path = tmp_path / "bomb.npz"
    npz_with_header(path, (2 ** 27,))
    with pytest.raises(ValueError, match=r"bomb\.npz: array 'weights' is 134217728 float64 = 1,073,741,824 bytes, "
                                         r"more than the 67,108,864 allowed"):
        load_npz(path)
    with pytest.raises(ValueError, match="bomb.npz: array 'weights' is"):
        FuzzyCritic.load(path)


def test_npz_objects_truncation_and_non_zip(tmp_path):
    np.savez(tmp_path / "obj.npz", a=np.array([{"x": 1}], dtype=object))
    with pytest.raises(ValueError, match="holds Python objects"):
        load_npz(tmp_path / "obj.npz")
    npz_with_header(tmp_path / "short.npz", (100,), payload=bytes(80))
    with pytest.raises(ValueError, match=r"short\.npz: array 'weights' cannot be read"):
        load_npz(tmp_path / "short.npz")
    (tmp_path / "text.npz").write_text("not a critic at all\n")
    with pytest.raises(ValueError) as exc:
        FuzzyCritic.load(tmp_path / "text.npz")
    message = str(exc.value)
    assert "text.npz: not a vservo critic file (.npz written by `vservo train`)" in message
    assert "pickle" not in message.lower()
    np.savez(tmp_path / "ok.npz", a=np.arange(3))
    assert load_npz(tmp_path / "ok.npz")["a"].tolist() == [0, 1, 2]


# ---------------------------------------------------------------------------- paths
def test_names_must_stay_inside_the_folder(tmp_path):
    root = tmp_path / "seq"
    root.mkdir()
    (tmp_path / "secret.png").write_bytes(b"x")
    (root / "in.png").write_bytes(b"x")
    assert inside_folder(root, "in.png", "f") == (root / "in.png").resolve()
    os.symlink(tmp_path / "secret.png", root / "out_existing.png")
    os.symlink(tmp_path / "no_such.png", root / "out_missing.png")
    messages = []
    for name in ("../secret.png", "../no_such.png", str(tmp_path / "secret.png"), "out_existing.png",
                 "out_missing.png", "a/../../secret.png", "", "."):
        with pytest.raises(ValueError, match="does not name a file inside") as exc:
            inside_folder(root, name, "field 'frames[0].file'")
        messages.append(str(exc.value).replace(repr(name), "NAME"))
    assert len(set(messages)) == 1  # the same words whether or not the outside file exists


def test_limits_are_validated():
    with pytest.raises(ValueError, match="max_pixels must be a positive integer"):
        ImageLimits(max_pixels=0)
    assert safe_io.DEFAULT_IMAGE_LIMITS.max_file_bytes(640, 480) == 8 * 640 * 480 + 1024 * 1024

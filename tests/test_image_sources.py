"""Image sequences as cameras (hal.image_sequence): a folder in natural order, a printf pattern, the
bounded reader, and the errors naming the file."""
import functools
import logging

import cv2
import numpy as np
import pytest

import hal
from hal.errors import CameraEnded, CameraLost
from hal.image_sequence import ImageSequenceCamera, is_image_source, is_pattern, natural_key, open_image_sequence
from hal.opencv_camera import OpenCVCamera
from rigmodel.calibration_files import intrinsics_arg
from rigmodel.camera import CameraIntrinsics
from vservo.outputs.safe_io import ImageLimits, read_bgr

W, H = 64, 48


def numbered(k: int) -> np.ndarray:
    """A BGR image whose mean grey level encodes k (10·k + 5)."""
    return np.full((H, W, 3), 10 * k + 5, np.uint8)


def number_of(image: np.ndarray) -> int:
    return int(round((float(image.mean()) - 5) / 10))


def write(path, k: int) -> None:
    assert cv2.imwrite(str(path), numbered(k))


def play(cam) -> list[int]:
    """The numbers of every frame until the end (CameraEnded, which is an EOFError as offline runs expect)."""
    out = []
    with pytest.raises(CameraEnded, match=f"ended after {len(cam)} frames"):
        while True:
            frame = cam.grab()
            assert frame.index == len(out)
            out.append(number_of(frame.image))
    assert issubclass(CameraEnded, EOFError)
    return out


def test_natural_key_orders_numbers_as_numbers():
    names = ["img10.png", "img2.png", "IMG1.png", "img2b.png", "a.png", "img02.png"]
    assert sorted(names, key=natural_key) == ["a.png", "IMG1.png", "img02.png", "img2.png", "img2b.png", "img10.png"]


def test_a_folder_plays_its_images_in_natural_order(tmp_path):
    for k, name in [(1, "img1.png"), (2, "img2.jpg"), (3, "IMG10.PNG"), (4, "img11.bmp")]:
        write(tmp_path / name, k)
    (tmp_path / "notes.txt").write_text("not an image")
    (tmp_path / "._img3.png").write_bytes(b"\x00\x05\x16\x07 AppleDouble")  # a macOS resource fork
    (tmp_path / "sub.png").mkdir()
    with hal.open_camera(str(tmp_path)) as cam:            # the registry's fallback hands folders over
        assert isinstance(cam, ImageSequenceCamera)
        assert [p.name for p in cam.files] == ["img1.png", "img2.jpg", "IMG10.PNG", "img11.bmp"]
        assert play(cam) == [1, 2, 3, 4]
        assert cam.file_of(2).name == "IMG10.PNG"
    with pytest.raises(CameraLost, match="closed"):
        cam.grab()


def test_a_pattern_plays_every_index_present_in_order(tmp_path, caplog):
    for k in (1, 2, 3, 5, 12):
        write(tmp_path / f"image.{k:04d}.png", k)
    write(tmp_path / "image.00007.png", 7)                 # not what %04d prints for 7: left out
    write(tmp_path / "image.0004.jpg", 4)                  # another suffix: left out
    pattern = str(tmp_path / "image.%04d.png")
    assert is_pattern(pattern) and not is_pattern(tmp_path / "image.0001.png") and is_image_source(pattern)
    with caplog.at_level(logging.WARNING), hal.open_camera(pattern) as cam:
        assert isinstance(cam, ImageSequenceCamera)
        assert play(cam) == [1, 2, 3, 5, 12]
    assert "missing 4, 6–11" in caplog.text


def test_a_contiguous_pattern_gives_what_opencv_cap_images_gives(tmp_path):
    for k in range(4):
        write(tmp_path / f"f_{k:03d}.png", k)
    pattern = str(tmp_path / "f_%03d.png")
    with OpenCVCamera(pattern) as theirs, open_image_sequence(pattern) as ours:
        for _ in range(4):
            assert np.array_equal(theirs.grab().image, ours.grab().image)


def test_frames_go_through_the_reader_given(tmp_path):
    write(tmp_path / "a1.png", 1)
    write(tmp_path / "a2.png", 2)
    seen = []

    def reader(path):
        seen.append(path.name)
        return read_bgr(path)
    with hal.open_camera(str(tmp_path), read=reader) as cam:
        assert play(cam) == [1, 2]
    assert seen == ["a1.png", "a2.png"]
    bounded = functools.partial(read_bgr, limits=ImageLimits(max_pixels=W * H - 1))
    with pytest.raises(ValueError, match=r"a1\.png: image is 64×48 px, beyond the limit.*frame 0 of images"):
        ImageSequenceCamera(tmp_path, read=bounded)


@pytest.mark.parametrize("read", [None, read_bgr], ids=["opencv", "bounded"])
def test_a_corrupt_frame_is_an_error_naming_the_file(tmp_path, read):
    write(tmp_path / "f1.png", 1)
    write(tmp_path / "f2.png", 2)
    good = (tmp_path / "f2.png").read_bytes()
    (tmp_path / "f2.png").write_bytes(good[:40] + b"\x00" * (len(good) - 40))  # header kept, data broken
    with ImageSequenceCamera(tmp_path, read=read) as cam:
        assert number_of(cam.grab().image) == 1
        with pytest.raises(ValueError, match=r"f2\.png.*frame 1 of images"):
            cam.grab()


def test_a_frame_of_another_size_is_refused(tmp_path):
    write(tmp_path / "f1.png", 1)
    cv2.imwrite(str(tmp_path / "f2.png"), np.zeros((H, W + 2, 3), np.uint8))
    with ImageSequenceCamera(tmp_path) as cam:
        cam.grab()
        with pytest.raises(ValueError, match=r"frame 1 \(.*f2\.png\) is 66×48, the sequence's first frame 64×48"):
            cam.grab()


def test_intrinsics_given_checked_guessed_or_from_a_function(tmp_path, caplog):
    write(tmp_path / "f1.png", 1)
    with pytest.raises(ValueError, match="intrinsics are for 640×480 images, but the files are 64×48"):
        ImageSequenceCamera(tmp_path, CameraIntrinsics.from_fov(640, 480, 60.0))
    with caplog.at_level(logging.WARNING), ImageSequenceCamera(tmp_path) as cam:
        assert cam.intrinsics == CameraIntrinsics.from_fov(W, H, 60.0)
    assert "60° horizontal field of view" in caplog.text
    with hal.open_camera(str(tmp_path), intrinsics=functools.partial(intrinsics_arg, "80,80,31.5,23.5")) as cam:
        assert cam.intrinsics == CameraIntrinsics(80.0, 80.0, 31.5, 23.5, W, H)


def test_empty_or_missing_sources_and_bad_options(tmp_path):
    with pytest.raises(CameraLost, match="no images in the folder"):
        hal.open_camera(str(tmp_path))
    with pytest.raises(CameraLost, match="no file matches the pattern"):
        hal.open_camera(str(tmp_path / "x_%d.png"))
    with pytest.raises(CameraLost, match="no such folder"):
        hal.open_camera(str(tmp_path / "missing" / "x_%d.png"))
    write(tmp_path / "f1.png", 1)
    with pytest.raises(ValueError, match="realtime=True .* plays every frame in order"):
        hal.open_camera(str(tmp_path), realtime=True)
    with pytest.raises(ValueError, match="a folder, not a video"):
        OpenCVCamera(tmp_path)
    with hal.open_camera(str(tmp_path), timeout=0.5, open_timeout=1.0) as cam:   # a live source's options
        assert len(cam) == 1


def test_the_image_sources_import_nothing_from_vservo():
    import subprocess
    import sys
    code = "import sys, hal.image_sequence, hal.opencv_camera; print(' '.join(sys.modules))"
    loaded = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert not [m for m in loaded if m == "vservo" or m.startswith("vservo.")]


def test_one_image_file_is_a_sequence_of_one_frame(tmp_path):
    write(tmp_path / "shot_007.png", 7)
    write(tmp_path / "shot_008.png", 8)           # CAP_IMAGES would take the name for a pattern's start
    with hal.open_camera(str(tmp_path / "shot_007.png"), read=read_bgr) as cam:
        assert isinstance(cam, ImageSequenceCamera) and cam.kind == "image"
        assert play(cam) == [7]


def test_the_end_of_a_video_file_is_no_warning(tmp_path, caplog):
    path = tmp_path / "v.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (W, H))
    writer.write(numbered(1))
    writer.release()
    with caplog.at_level(logging.INFO), OpenCVCamera(path) as cam:
        cam.grab()
        with pytest.raises(CameraEnded):
            cam.grab()
    ended = [r for r in caplog.records if "video ended" in r.getMessage()]
    assert ended and all(r.levelno == logging.INFO for r in ended)

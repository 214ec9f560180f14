"""Frame sources: timestamps from the container, seeks, decode failures, folders and arrays.

Every test frame carries its own number as a binary code of white blocks, so a test can tell
which frame it was handed without trusting the reader under test.
"""

from __future__ import annotations

import io
import subprocess
import sys

import cv2
import numpy as np
import pytest

from tracking.frames import FrameSourceError, open_frames

H, W, BITS = 64, 128, 7


def coded(i: int, rng: np.random.Generator | None = None) -> np.ndarray:
    image = np.zeros((H, W, 3), np.uint8)
    if rng is not None:  # texture makes JPEG payloads large enough to corrupt one safely
        image[40:] = rng.integers(0, 256, (H - 40, W, 3), dtype=np.uint8)
    for b in range(BITS):
        if (i >> b) & 1:
            image[:32, b * 16:(b + 1) * 16] = 255
    return image


def code_of(image: np.ndarray) -> int:
    grey = image if image.ndim == 2 else image.mean(axis=2)
    return sum(int(grey[:32, b * 16:(b + 1) * 16].mean() > 128) << b for b in range(BITS))


def ffmpeg() -> str:
    imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg")
    return imageio_ffmpeg.get_ffmpeg_exe()


@pytest.fixture(scope="module")
def vfr_clips(tmp_path_factory) -> dict:
    """Variable-frame-rate H.264 (B-frames, short GOP) in mp4, mkv and MPEG-TS.

    Drawn at 60 fps, then thinned: every frame up to 19, every 2nd to 50, every 3rd after, so
    source frame n is at n / 60 s and the frame intervals are 1/60, 1/30 and 1/20 s.
    """
    exe = ffmpeg()
    tmp = tmp_path_factory.mktemp("vfr")
    raw = b"".join(coded(i).tobytes() for i in range(80))
    keep = "lt(n,20)+between(n,20,50)*not(mod(n,2))+gt(n,50)*not(mod(n,3))"
    mp4 = tmp / "vfr.mp4"
    subprocess.run([exe, "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "bgr24",
                    "-s", f"{W}x{H}", "-r", "60", "-i", "-", "-vf", f"select='{keep}'",
                    "-fps_mode", "vfr", "-c:v", "libx264", "-pix_fmt", "yuv420p", "-bf", "2",
                    "-g", "12", str(mp4)], input=raw, check=True)
    clips = {"mp4": mp4}
    # a container whose first timestamp is not zero, and one whose seeks are poor
    for ext, extra in (("mkv", ["-output_ts_offset", "10"]), ("ts", [])):
        clips[ext] = tmp / f"vfr.{ext}"
        subprocess.run([exe, "-y", "-loglevel", "error", "-i", str(mp4), "-c", "copy", *extra,
                        str(clips[ext])], check=True)
    kept = [n for n in range(80) if n < 20 or (n <= 50 and n % 2 == 0) or (n > 50 and n % 3 == 0)]
    clips["codes"] = kept
    return clips


@pytest.mark.parametrize("ext", ["mp4", "mkv", "ts"])
def test_vfr_times_are_the_containers(vfr_clips, ext):
    source = open_frames(vfr_clips[ext])
    codes = vfr_clips["codes"]
    frames = list(source)
    assert len(source) == len(codes) == len(frames)
    assert [f.index for f in frames] == list(range(len(codes)))
    assert [code_of(f.image) for f in frames] == codes
    t = np.array([f.t_s for f in frames])
    truth = np.array(codes) / 60.0
    # mkv stores milliseconds
    np.testing.assert_allclose(t, truth, atol=1e-3 if ext == "mkv" else 1e-6)
    assert t[0] == 0.0
    assert source.skipped == []


@pytest.mark.parametrize("ext", ["mp4", "ts"])
def test_seeks_give_the_asked_frame_and_its_time(vfr_clips, ext):
    source = open_frames(vfr_clips[ext])
    codes = vfr_clips["codes"]
    for k in (0, 5, 17, 30, len(codes) - 1):
        frame = source.read(k)
        assert frame.index == k and code_of(frame.image) == codes[k]
        assert frame.t_s == pytest.approx(codes[k] / 60.0, abs=1e-6)
    frames = list(source.iter_range(30, 33))
    assert [code_of(f.image) for f in frames] == codes[30:33]
    assert [f.index for f in frames] == [30, 31, 32]
    with pytest.raises(FrameSourceError, match="out of range"):
        source.read(len(codes))


def test_fps_overrides_container_times(vfr_clips):
    source = open_frames(vfr_clips["mp4"], fps=25.0)
    t = np.array([f.t_s for f in source])
    np.testing.assert_allclose(t, np.arange(len(t)) / 25.0)
    assert source.fps == 25.0


@pytest.fixture(scope="module")
def broken_avi(tmp_path_factory):
    """MJPG AVI of 30 frames at 25 fps whose frame 12 has its JPEG data wiped."""
    tmp = tmp_path_factory.mktemp("avi")
    path = tmp / "broken.avi"
    rng = np.random.default_rng(1)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25, (W, H))
    for i in range(30):
        writer.write(coded(i, rng))
    writer.release()
    data = bytearray(path.read_bytes())
    starts = [i for i in range(len(data) - 3) if data[i:i + 3] == b"\xff\xd8\xff"]
    assert len(starts) == 30
    assert starts[13] - starts[12] > 1000  # the wipe stays inside frame 12's payload
    data[starts[12]:starts[12] + 600] = bytes(600)
    path.write_bytes(bytes(data))
    return path


def test_frame_that_fails_to_decode_is_skipped_and_named(broken_avi):
    source = open_frames(broken_avi)
    frames = list(source)
    assert len(source) == 30
    assert source.skipped == [12]
    assert [f.index for f in frames] == [i for i in range(30) if i != 12]
    assert all(code_of(f.image) == f.index for f in frames)
    np.testing.assert_allclose([f.t_s for f in frames], [f.index / 25 for f in frames])
    with pytest.raises(FrameSourceError, match="frame 12"):
        source.read(12)
    assert code_of(source.read(13).image) == 13


def test_missing_and_unreadable_sources_name_the_file(tmp_path):
    with pytest.raises(FrameSourceError, match="nothere.mp4"):
        open_frames(tmp_path / "nothere.mp4")
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"this is not a video" * 100)
    with pytest.raises(FrameSourceError, match="junk.mp4"):
        open_frames(junk)
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "notes.txt").write_text("no images here")
    with pytest.raises(FrameSourceError, match="empty"):
        open_frames(empty)
    bad_png = tmp_path / "bad.png"
    bad_png.write_bytes(b"not a png")
    with pytest.raises(FrameSourceError, match="bad.png"):
        open_frames(bad_png)
    with pytest.raises(ValueError):
        open_frames(np.zeros((3, 8, 8), np.float64))
    with pytest.raises(FrameSourceError, match="fps"):
        open_frames(np.zeros((3, 8, 8), np.uint8), fps=0)


def test_image_folder_natural_order_depths_and_broken_files(tmp_path):
    for i in (0, 1, 2, 3, 10, 11):
        image = coded(i)
        if i == 3:
            grey16 = (image[..., 0].astype(np.uint16) * 257)
            cv2.imwrite(str(tmp_path / f"frame_{i}.tif"), grey16)
        elif i == 10:
            (tmp_path / f"frame_{i}.JPG").write_bytes(b"broken")
        else:
            cv2.imwrite(str(tmp_path / f"frame_{i}.png"), image)
    (tmp_path / "readme.txt").write_text("ignored")
    source = open_frames(tmp_path)
    frames = list(source)
    assert len(source) == 6
    assert [f.index for f in frames] == [0, 1, 2, 3, 5]
    assert [code_of(f.image) for f in frames] == [0, 1, 2, 3, 11]
    assert source.skipped == [4]
    tif = frames[3].image
    assert tif.dtype == np.uint8 and tif.ndim == 2 and tif.max() == 255
    assert all(np.isnan(f.t_s) for f in frames)  # images carry no clock
    timed = open_frames(tmp_path, fps=10.0)
    np.testing.assert_allclose([f.t_s for f in timed], [0.0, 0.1, 0.2, 0.3, 0.5])


def test_a_numbered_sequence_keeps_its_numbers_where_images_are_missing(tmp_path):
    """A camera that dropped frames under load: images 3 and 4 of frame_0001..0008 missing.
    Counted one after another, every later image came a frame or two early (snaps 1.8 to 2.9
    frames early on a lab-look strip); by number they are frames that fail to read."""
    for n in (1, 2, 5, 6, 7, 8):
        cv2.imwrite(str(tmp_path / f"frame_{n:04d}.png"), coded(n))
    source = open_frames(tmp_path, fps=10.0)
    frames = list(source)
    assert len(source) == 8 and source.skipped == [2, 3]
    assert [f.index for f in frames] == [0, 1, 4, 5, 6, 7]
    assert [code_of(f.image) for f in frames] == [1, 2, 5, 6, 7, 8]
    np.testing.assert_allclose([f.t_s for f in frames], [0.0, 0.1, 0.4, 0.5, 0.6, 0.7])
    assert [code_of(f.image) for f in source.iter_range(4, 6)] == [5, 6]


def test_sequences_that_do_not_count_frames_follow_one_another(tmp_path):
    """Every other frame saved (step 2) counts in steps; numbers that are not frame counters
    (time stamps, mostly missing), or names of two patterns, keep the plain order."""
    for n in (10, 12, 16):
        cv2.imwrite(str(tmp_path / f"f{n}.png"), coded(n))
    source = open_frames(tmp_path)
    assert len(source) == 4 and [f.index for f in source] == [0, 1, 3]
    stamps = tmp_path / "stamps"
    stamps.mkdir()
    for n in (1700000000123, 1700000000157, 1700000000190):
        cv2.imwrite(str(stamps / f"img_{n}.png"), coded(n % 100))
    assert [code_of(f.image) for f in open_frames(stamps)] == [23, 57, 90]
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    for name, n in (("a_1.png", 1), ("b_5.png", 5)):
        cv2.imwrite(str(mixed / name), coded(n))
    assert len(open_frames(mixed)) == 2


def test_hidden_files_in_an_image_folder_are_not_frames(tmp_path):
    """A folder copied from a Mac to a foreign disk: "._frame_0001.png" beside each image
    (its metadata, with the image's suffix) made frame 0 unreadable, and the strip tracker
    stopped with "the reference frame failed to decode"."""
    for n in range(3):
        cv2.imwrite(str(tmp_path / f"frame_{n:04d}.png"), coded(n))
        (tmp_path / f"._frame_{n:04d}.png").write_bytes(b"\x00\x05\x16\x07" + bytes(400))
    (tmp_path / ".DS_Store").write_bytes(bytes(100))
    source = open_frames(tmp_path)
    assert len(source) == 3 and [code_of(f.image) for f in source] == [0, 1, 2]
    assert source.skipped == []


@pytest.mark.parametrize("kind", ["12-bit in 16", "float"])
def test_high_depth_images_keep_their_contrast(tmp_path, kind):
    """A scientific camera's 12-bit samples in the low bits of 16-bit TIFFs (OpenCV alone would
    leave 16 grey levels), or float TIFFs in [0, 1]: full 8-bit scale, one gain for all."""
    rng = np.random.default_rng(3)
    images = [coded(i, rng)[..., 0] for i in range(4)]
    for i, image in enumerate(images):
        stored = (image.astype(np.uint16) * 16 if kind == "12-bit in 16"
                  else image.astype(np.float32) / 255.0)
        cv2.imwrite(str(tmp_path / f"f{i}.tif"), stored)
    source = open_frames(tmp_path, fps=10.0)
    for frame, image in zip(source, images, strict=True):
        assert frame.image.dtype == np.uint8
        assert np.abs(frame.image.astype(int) - image).max() <= 1
    later = open_frames(tmp_path, fps=10.0)  # a seek past the first image: the same gain
    third = next(iter(later.iter_range(2, 3)))
    assert np.abs(third.image.astype(int) - images[2]).max() <= 1


@pytest.mark.parametrize("ext", ["mp4", "mkv", "ts"])
def test_keyframes_are_the_intra_coded_frames(tmp_path, ext):
    """H.264 with B-frames, a keyframe every 8 frames and no scene-cut keyframes: flags in
    presentation order, whatever the container."""
    exe = ffmpeg()
    raw = b"".join(coded(i).tobytes() for i in range(40))
    clip = tmp_path / f"gop8.{ext}"
    subprocess.run([exe, "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "bgr24",
                    "-s", f"{W}x{H}", "-r", "25", "-i", "-", "-c:v", "libx264", "-pix_fmt",
                    "yuv420p", "-bf", "3", "-g", "8", "-sc_threshold", "0", str(clip)],
                   input=raw, check=True)
    source = open_frames(clip)
    assert len(source) == 40
    assert np.flatnonzero(source.keyframes).tolist() == list(range(0, 40, 8))


@pytest.mark.parametrize("ext", ["mp4", "mov"])
def test_a_clip_cut_without_reencoding_shows_the_edit_only(tmp_path, ext):
    """``ffmpeg -ss 3.3 -c copy`` (or a phone's trim) keeps the packets from the keyframe at
    2.0 s and an edit list that hides the 13 frames before the cut. Counted from the packets,
    frame k took packet k's keyframe flag (the codec-lag measurement read its jumps at frames
    0, 20, 40, 60 where the keyframes are 7, 27, 47) and 13 frames at the end were reported as
    failing to decode."""
    exe = ffmpeg()
    raw = b"".join(coded(i).tobytes() for i in range(100))
    full = tmp_path / "full.mp4"
    subprocess.run([exe, "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "bgr24",
                    "-s", f"{W}x{H}", "-r", "10", "-i", "-", "-c:v", "libx264", "-pix_fmt",
                    "yuv420p", "-bf", "3", "-g", "20", "-sc_threshold", "0", str(full)],
                   input=raw, check=True)
    cut = tmp_path / f"cut.{ext}"
    subprocess.run([exe, "-y", "-loglevel", "error", "-ss", "3.3", "-i", str(full), "-c", "copy",
                    str(cut)], check=True)
    source = open_frames(cut)
    frames = list(source)
    assert len(source) == 67 and source.skipped == []
    assert [code_of(f.image) for f in frames] == list(range(33, 100))
    np.testing.assert_allclose([f.t_s for f in frames], np.arange(67) / 10.0, atol=1e-6)
    assert np.flatnonzero(source.keyframes).tolist() == [7, 27, 47]
    assert len(open_frames(full)) == 100  # no edit hides a frame: nothing measured


def test_a_view_starting_later_keeps_numbers_times_and_length(tmp_path):
    for i in range(6):
        cv2.imwrite(str(tmp_path / f"f{i}.png"), coded(i))
    (tmp_path / "f4.png").write_bytes(b"broken")
    source = open_frames(tmp_path, fps=10.0)
    view = source.starting_at(2)
    frames = list(view)
    assert len(view) == 6 and [f.index for f in frames] == [2, 3, 5]
    assert [code_of(f.image) for f in frames] == [2, 3, 5] and view.skipped == [4]
    np.testing.assert_allclose([f.t_s for f in frames], [0.2, 0.3, 0.5])
    assert [f.index for f in view.iter_range(0, 3)] == [2]
    assert [f.index for f in source] == [0, 1, 2, 3, 5]  # the source itself unchanged


@pytest.mark.parametrize("fmt, codec, keys", [("h264", "libx264", [0, 20, 40]),
                                               ("mjpeg", "mjpeg", list(range(60)))])
def test_a_raw_stream_has_every_frame_in_order_and_no_clock(tmp_path, fmt, codec, keys):
    """A Raspberry Pi camera's .h264 or .mjpeg (a bare stream, no container) carries no
    clock: read by its stamps the .h264 was one frame long (a strip clip: exit 0, one frame,
    "no cell snapped"), and the .mjpeg ran at FFmpeg's guess of 25 fps."""
    exe = ffmpeg()
    raw = b"".join(coded(i).tobytes() for i in range(60))
    clip = tmp_path / f"pi.{fmt}"
    options = (["-pix_fmt", "yuvj420p", "-q:v", "3"] if fmt == "mjpeg" else
               ["-pix_fmt", "yuv420p", "-bf", "3", "-g", "20", "-sc_threshold", "0"])
    subprocess.run([exe, "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "bgr24",
                    "-s", f"{W}x{H}", "-r", "30", "-i", "-", "-c:v", codec, *options,
                    "-f", fmt, str(clip)], input=raw, check=True)
    source = open_frames(clip)
    assert len(source) == 60 and source.fps is None and np.isnan(source.times_s).all()
    assert [code_of(f.image) for f in source] == list(range(60)) and source.skipped == []
    assert np.flatnonzero(source.keyframes).tolist() == keys
    timed = open_frames(clip, fps=30.0)
    assert [(f.index, code_of(f.image)) for f in timed.iter_range(37, 39)] == [(37, 37), (38, 38)]
    assert timed.read(45).t_s == pytest.approx(1.5)


def test_images_and_arrays_are_all_keyframes(tmp_path):
    grey = np.stack([coded(i)[..., 0] for i in range(4)])
    assert open_frames(grey).keyframes.tolist() == [True] * 4
    for i in range(3):
        cv2.imwrite(str(tmp_path / f"f{i}.png"), coded(i))
    assert open_frames(tmp_path).keyframes.tolist() == [True] * 3


def test_numpy_frames_grey_and_colour():
    grey = np.stack([coded(i)[..., 0] for i in range(5)])
    source = open_frames(grey, fps=50.0)
    frames = list(source)
    assert len(source) == 5 and [code_of(f.image) for f in frames] == list(range(5))
    assert frames[4].t_s == pytest.approx(0.08)
    colour = np.stack([coded(i) for i in range(3)])
    assert [code_of(f.image) for f in open_frames(colour)] == [0, 1, 2]


def test_progress_bar_only_on_a_terminal(monkeypatch):
    frames = np.zeros((4, 8, 8), np.uint8)

    class Terminal(io.StringIO):
        def __init__(self, tty: bool):
            super().__init__()
            self.tty = tty

        def isatty(self) -> bool:
            return self.tty

    for tty, expect in ((True, True), (False, False)):
        err = Terminal(tty)
        monkeypatch.setattr(sys, "stderr", err)
        assert len(list(open_frames(frames, progress=True))) == 4
        assert ("/4 " in err.getvalue()) is expect
    err = Terminal(True)
    monkeypatch.setattr(sys, "stderr", err)
    list(open_frames(frames, progress=False))
    assert err.getvalue() == ""


def test_intra_only_codecs_are_all_keyframes(tmp_path):
    """FFV1 marks a "keyframe" every few frames (an entropy-context reset) but codes every frame
    on its own: no frame of it is predicted from another."""
    path = tmp_path / "lossless.mkv"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), 10.0, (W, H), True)
    if not writer.isOpened():
        pytest.skip("OpenCV cannot write FFV1 here")
    for i in range(30):
        writer.write(coded(i))
    writer.release()
    assert open_frames(path).keyframes.all()


def _colour_coded(i: int) -> np.ndarray:
    """coded(i) over smooth colour ramps that move from frame to frame."""
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    ramps = np.stack([128 + 90 * np.sin(xx / 17 + i / 3), 128 + 80 * np.cos(yy / 11),
                      120 + 60 * np.sin((xx + yy) / 23 - i / 5)], axis=-1)
    image = np.clip(ramps, 0, 255).astype(np.uint8)
    image[:32] = coded(i)[:32]
    return image


@pytest.mark.parametrize("pix_fmt, luma", [("yuv420p", True), ("yuvj420p", True),
                                           ("yuv444p", True), ("yuv420p10le", False)])
def test_grey_frames_are_the_colour_decode_converted(tmp_path, pix_fmt, luma):
    """A grey pass gives cv2's grey of the colour decode: from the luma plane alone for 8-bit
    YUV in either range (a fraction of a level on average), converted (exactly) where
    OpenCV's unconverted plane is something else (10-bit); later passes and seeks take the
    measured path."""
    exe = ffmpeg()
    raw = b"".join(_colour_coded(i).tobytes() for i in range(16))
    clip = tmp_path / f"{pix_fmt}.mp4"
    subprocess.run([exe, "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "bgr24",
                    "-s", f"{W}x{H}", "-r", "25", "-i", "-", "-c:v", "libx264", "-pix_fmt",
                    pix_fmt, "-bf", "2", "-g", "6", str(clip)], input=raw, check=True)
    source = open_frames(clip)
    colour = [cv2.cvtColor(f.image, cv2.COLOR_BGR2GRAY) for f in source]
    grey = list(source.iter_range(grey=True))
    assert (source._luma[0] is not None) is luma  # the fast path is taken where it holds
    assert [f.index for f in grey] == list(range(16))
    assert all(f.image.shape == (H, W) and f.image.dtype == np.uint8 for f in grey)
    assert [code_of(f.image) for f in grey] == list(range(16))
    err = np.stack([np.abs(f.image.astype(int) - c) for f, c in zip(grey, colour, strict=True)])
    if luma:  # a few levels at most where the colour conversion clips saturated colours
        assert err.mean() < 0.3 and np.percentile(err, 99.9) <= 2 and err.max() <= 4
    else:
        assert err.max() == 0
    np.testing.assert_allclose([f.t_s for f in grey], np.arange(16) / 25)
    again = list(source.iter_range(9, 13, grey=True))
    assert [f.index for f in again] == [9, 10, 11, 12]
    assert all(np.array_equal(f.image, grey[f.index].image) for f in again)
    # the luma plane itself, for a caller that maps only what it uses
    planes = list(source.iter_range(grey=True, luma=True))
    assert all((f.levels is not None) is luma for f in planes)
    # (the first grey pass took its frame 0 from the colour decode, in which it measured)
    assert all(np.array_equal(f.grey(), grey[f.index].image) for f in planes[1:])
    assert all(f.levels is None for f in source.iter_range(0, 3, luma=True))  # colour asked


def test_grey_frames_of_arrays_and_images(tmp_path):
    colour = np.stack([_colour_coded(i) for i in range(3)])
    for i in range(3):
        cv2.imwrite(str(tmp_path / f"f{i}.png"), colour[i])
    for source in (open_frames(colour), open_frames(tmp_path)):
        grey = list(source.iter_range(grey=True))
        assert all(np.array_equal(f.image, cv2.cvtColor(colour[f.index], cv2.COLOR_BGR2GRAY))
                   for f in grey) and len(grey) == 3


def test_phone_rotation_metadata_turns_colour_and_luma_alike(tmp_path):
    """A phone's portrait clip carries a display rotation: every pass (colour, grey, the luma
    plane) gives the frames as a player shows them, so the cells are numbered on the image
    the user sees."""
    exe = ffmpeg()
    raw = b"".join(_colour_coded(i).tobytes() for i in range(8))
    flat, clip = tmp_path / "flat.mp4", tmp_path / "turned.mp4"
    subprocess.run([exe, "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "bgr24",
                    "-s", f"{W}x{H}", "-r", "25", "-i", "-", "-c:v", "libx264", "-pix_fmt",
                    "yuv420p", str(flat)], input=raw, check=True)
    subprocess.run([exe, "-y", "-loglevel", "error", "-display_rotation", "90", "-i",
                    str(flat), "-c", "copy", str(clip)], check=True)
    upright = [f.image for f in open_frames(flat)]
    source = open_frames(clip)
    colour = [f.image for f in source]
    grey = list(source.iter_range(grey=True))
    planes = list(source.iter_range(grey=True, luma=True))
    assert all(c.shape == (W, H, 3) for c in colour)
    for c, u in zip(colour, upright, strict=True):  # counter-clockwise, as players show it
        assert np.array_equal(c, np.rot90(u))
    assert all(f.image.shape == (W, H) for f in grey + planes)
    err = np.abs(grey[3].image.astype(int) - cv2.cvtColor(colour[3], cv2.COLOR_BGR2GRAY))
    assert err.mean() < 0.3
    assert np.array_equal(planes[3].grey(), grey[3].image)


def _box(kind: bytes, payload: bytes) -> bytes:
    return (8 + len(payload)).to_bytes(4, "big") + kind + payload


def test_a_slow_motion_clip_names_its_capture_rate(tmp_path):
    """A phone's slow-motion clip films at 120 or 240 fps and stamps its frames at 30 (the
    key Android writes, here through ffmpeg's metadata tags): its times stay the container's
    (DESIGN section 4), and ``capture_fps`` says at what rate it was filmed (the pipeline asks
    for the scene's fps). Without the key (or in another container) capture_fps is None."""
    exe = ffmpeg()
    raw = b"".join(coded(i).tobytes() for i in range(12))
    plain = tmp_path / "plain.mp4"
    subprocess.run([exe, "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "bgr24",
                    "-s", f"{W}x{H}", "-r", "30", "-i", "-", "-c:v", "libx264", "-pix_fmt",
                    "yuv420p", str(plain)], input=raw, check=True)
    tagged = tmp_path / "slomo.mp4"
    subprocess.run([exe, "-y", "-loglevel", "error", "-i", str(plain), "-c", "copy",
                    "-movflags", "use_metadata_tags", "-metadata",
                    "com.android.capture.fps=240.000000", str(tagged)], check=True)
    source = open_frames(tagged)
    assert source.capture_fps == 240.0 and source.fps == pytest.approx(30.0)
    np.testing.assert_allclose(source.times_s, np.arange(12) / 30.0, atol=1e-6)
    assert open_frames(plain).capture_fps is None
    assert open_frames(np.zeros((2, 8, 8), np.uint8), fps=10.0).capture_fps is None


def test_capture_rate_as_android_writes_it():
    """Android's muxer: ``moov/meta`` (no full-box header) with the rate as a big-endian
    float32 (data type 23); a key of another name is not the capture rate."""
    import struct

    from tracking.frames import _capture_fps

    def moov(name: bytes, value: bytes, code: int) -> bytes:
        keys = _box(b"keys", b"\0\0\0\0" + (2).to_bytes(4, "big")
                    + _box(b"mdta", b"com.android.version") + _box(b"mdta", name))
        item = _box((2).to_bytes(4, "big"), _box(b"data", code.to_bytes(4, "big")
                                                  + b"\0\0\0\0" + value))
        meta = _box(b"meta", _box(b"hdlr", bytes(24) + b"\0") + keys + _box(b"ilst", item))
        return _box(b"moov", _box(b"mvhd", bytes(100)) + meta)

    assert _capture_fps(moov(b"com.android.capture.fps", struct.pack(">f", 120.0), 23)) == 120.0
    assert _capture_fps(moov(b"com.android.capture.fps", b"59.94", 1)) == 59.94
    assert _capture_fps(moov(b"com.android.other", struct.pack(">f", 120.0), 23)) is None
    assert _capture_fps(None) is None


def test_ctrl_c_while_a_read_closes_its_capture_is_not_lost(monkeypatch):
    """``read`` left its frame generator to the garbage collector, which drops what the
    generator's clean-up raises ("Exception ignored in generator"): a Ctrl-C landing while
    the capture was released was lost, and `slowkinks analyze` ran on to exit status 0."""
    source = open_frames(np.zeros((3, 8, 8), np.uint8), fps=10.0)
    plain = source._frames

    def frames(start, stop, grey=False, luma=False):
        try:
            yield from plain(start, stop, grey, luma)
        finally:
            raise KeyboardInterrupt  # the signal, as the capture is released

    monkeypatch.setattr(source, "_frames", frames)
    with pytest.raises(KeyboardInterrupt):
        source.read(1)
    frames_of = iter(source)  # an iteration closed by its caller closes its frames too
    next(frames_of)
    with pytest.raises(KeyboardInterrupt):
        frames_of.close()

"""match.py --video: a reference matched against every frame, written as a video."""
import csv
import re
import time

import cv2
import numpy as np
import pytest

import match

FAST = ["--method", "ssn", "--max_keypoints", "300"]


def run_cli(*args):
    return match.main([str(a) for a in args])


def _frames(photo):
    """Five 256x256 frames of a slow turn of the photo."""
    h, w = photo.shape[:2]
    out = []
    for k in range(5):
        R = cv2.getRotationMatrix2D((w / 2, h / 2), 4.0 * k, 1.0 + 0.03 * k)
        out.append(cv2.resize(cv2.warpAffine(photo, R, (w, h)), (256, 256)))
    return out


@pytest.fixture
def frame_dir(tmp_path, photo_bgr):
    folder = tmp_path / "frames"
    folder.mkdir()
    for k, frame in enumerate(_frames(photo_bgr)):
        cv2.imwrite(str(folder / f"f{k:03d}.png"), frame)
    return folder


def _read_video(path):
    capture = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, frame = capture.read()
        if not ok:
            return frames
        frames.append(frame)


def test_a_frame_folder_becomes_a_video_of_its_matches_and_a_csv(tmp_path, frame_dir, capsys):
    out = tmp_path / "out" / "matches.mp4"
    assert run_cli("--video", frame_dir, "--output_video", out, *FAST) == 0
    frames = _read_video(out)
    assert len(frames) == 5 and frames[0].shape == (256, 256 + 10 + 256, 3)
    with open(tmp_path / "out" / "matches_frames.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["frame"]) for r in rows] == [0, 1, 2, 3, 4]
    assert int(rows[0]["inliers"]) > 100            # the first frame is the reference itself
    assert all(r["homography"] == "True" for r in rows)
    z = np.load(tmp_path / "out" / "matches_frames.npz")
    assert z["frames"].tolist() == [0, 1, 2, 3, 4] and z["homographies"].shape == (5, 3, 3)
    assert np.allclose(z["homographies"][0] / z["homographies"][0][2, 2], np.eye(3), atol=1e-2)
    assert z["inliers"].tolist() == [int(r["inliers"]) for r in rows]
    assert "5 frames matched, 5 with a homography" in capsys.readouterr().out


def test_a_video_file_with_a_reference_every_and_max_frames(tmp_path, photo_bgr):
    source = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(source), cv2.VideoWriter_fourcc(*"MJPG"), 10, (256, 256))
    for frame in _frames(photo_bgr):
        writer.write(frame)
    writer.release()
    reference = tmp_path / "ref.png"
    cv2.imwrite(str(reference), cv2.resize(photo_bgr, (200, 200)))
    out = tmp_path / "m.avi"
    assert run_cli("--video", source, "--image0", reference, "--output_video", out,
                   "--every", 2, "--max_frames", 2, "--viz_by", "confidence", *FAST) == 0
    frames = _read_video(out)
    assert len(frames) == 2 and frames[0].shape == (256, 200 + 10 + 256, 3)
    with open(tmp_path / "m_frames.csv", newline="") as f:
        assert [int(r["frame"]) for r in csv.DictReader(f)] == [0, 2]


def test_a_broken_frame_is_skipped_and_listed_and_the_run_exits_2(tmp_path, frame_dir, capsys):
    (frame_dir / "f002.png").write_bytes(b"not a png")
    out = tmp_path / "m.mp4"
    assert run_cli("--video", frame_dir, "--output_video", out, *FAST) == 2
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert len(err) == 1 and "1 frame(s) could not be read" in err[0] and "frame 2" in err[0]
    assert "frame 2: error: cannot decode" in captured.out and "f002.png" in captured.out
    assert len(_read_video(out)) == 4
    with open(tmp_path / "m_frames.csv", newline="") as f:
        assert [int(r["frame"]) for r in csv.DictReader(f)] == [0, 1, 3, 4]


def test_frames_that_every_skips_are_not_read(tmp_path, frame_dir):
    (frame_dir / "f001.png").write_bytes(b"not a png")
    assert run_cli("--video", frame_dir, "--output_video", tmp_path / "m.mp4", "--every", 2,
                   *FAST) == 0
    assert len(_read_video(tmp_path / "m.mp4")) == 3


def test_a_folder_of_unreadable_frames_is_one_line_and_leaves_no_output(tmp_path, frame_dir,
                                                                         capsys):
    for path in frame_dir.iterdir():
        path.write_bytes(b"not a png")
    assert run_cli("--video", frame_dir, "--output_video", tmp_path / "m.mp4", *FAST) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "none of the chosen frames could be read" in err[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["frames"]   # no video, csv or temporary


@pytest.mark.parametrize("make, message", [
    (lambda d: d / "absent.mp4", "video not found"),
    (lambda d: (d / "empty").mkdir() or d / "empty", "no images"),
    (lambda d: (d / "bad.mp4").write_bytes(b"\0" * 100) and d / "bad.mp4", "bad.mp4"),
])
def test_unusable_sources_are_one_line_errors(tmp_path, capsys, make, message):
    source = make(tmp_path)
    assert run_cli("--video", source, "--output_video", tmp_path / "o.mp4", *FAST) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]
    assert not (tmp_path / "o.mp4").exists()


@pytest.mark.parametrize("args", [
    ["--video", "v.mp4"],                                        # no --output_video
    ["--video", "v.mp4", "--output_video", "o.gif"],
    ["--video", "v.mp4", "--output_video", "o.mp4", "--image1", "b.png"],
    ["--video", "v.mp4", "--output_video", "o.mp4", "--every", "0"],
    ["--output_video", "o.mp4"],                                 # no --video
    ["--image0", "a.png", "--image1", "b.png", "--every", "2"],
])
def test_bad_video_flags_exit_with_usage_error(args):
    with pytest.raises(SystemExit) as exc:
        match.parse_args(args)
    assert exc.value.code == 2


def test_an_empty_video_file_is_one_line_without_ffmpegs_own(tmp_path):
    """In a fresh process (FFmpeg's log level is read at its first use): not FFmpeg's
    'moov atom not found' line before this project's one."""
    import subprocess
    import sys
    (tmp_path / "empty.mp4").write_bytes(b"")
    proc = subprocess.run([sys.executable, "match.py", "--video", str(tmp_path / "empty.mp4"),
                           "--output_video", str(tmp_path / "o.mp4"), *FAST],
                          capture_output=True, text=True, cwd=match.__file__.rsplit("/", 1)[0])
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "cannot open" in proc.stderr, proc.stderr


def test_an_interrupt_while_writing_the_tables_leaves_no_video(tmp_path, frame_dir, monkeypatch):
    """The video, its CSV and its .npz appear together: an interrupt as the last of them is
    written leaves none of them (a video without its tables, or with the last run's)."""
    import matching.video as video

    def interrupted(**arrays):
        def write(tmp):
            raise KeyboardInterrupt
        return write
    monkeypatch.setattr(video, "npz_writer", interrupted)
    assert run_cli("--video", frame_dir, "--output_video", tmp_path / "m.mp4", *FAST) == 130
    assert sorted(p.name for p in tmp_path.iterdir()) == ["frames"]


def _true_H(photo, k):
    """Frame 0 -> frame k of _frames: the 4k-degree turn about the photo's centre, in the
    frames' 256x256 pixels (frame 0 is the photo itself, resized)."""
    h, w = photo.shape[:2]
    S = np.diag([256 / w, 256 / h, 1.0])
    R = np.vstack([cv2.getRotationMatrix2D((w / 2, h / 2), 4.0 * k, 1.0 + 0.03 * k), [0, 0, 1]])
    return S @ R @ np.linalg.inv(S)


def _corner_error(H, H_true):
    corners = np.array([[0, 0], [255, 0], [255, 255], [0, 255]], np.float64).reshape(-1, 1, 2)
    warp = lambda M: cv2.perspectiveTransform(corners, M).reshape(-1, 2)   # noqa: E731
    return float(np.linalg.norm(warp(H) - warp(H_true), axis=1).mean())


def test_each_frames_homography_maps_the_reference_onto_it(tmp_path, frame_dir, photo_bgr):
    """The .npz's H is reference -> frame (not its inverse), for every frame; a blank frame
    gets no H (NaN), no keypoints and no matches, and the video keeps one frame per row."""
    blank = np.full((256, 256, 3), 128, np.uint8)
    cv2.imwrite(str(frame_dir / "f005.png"), blank)
    out = tmp_path / "m.mp4"
    assert run_cli("--video", frame_dir, "--output_video", out, *FAST) == 0
    z = np.load(tmp_path / "m_frames.npz")
    for k in range(1, 5):
        assert _corner_error(z["homographies"][k], _true_H(photo_bgr, k)) < 2.0, k
    assert np.isnan(z["homographies"][5]).all()
    with open(tmp_path / "m_frames.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [r["source"] for r in rows] == [f"f{k:03d}.png" for k in range(6)]
    assert rows[5]["homography"] == "False" and rows[5]["keypoints"] == rows[5]["matches"] == "0"
    assert all(r["homography"] == "True" for r in rows[:5])
    assert any(int(r["matches"]) > int(r["inliers"]) for r in rows)
    assert len(_read_video(out)) == 6


def test_the_reference_is_image0_not_the_first_frame(tmp_path, frame_dir, photo_bgr):
    """With --image0 the frames are matched to it: here frame 2 itself, so frame 2's H is
    the identity and frame 0's is the inverse of frame 2's turn."""
    out = tmp_path / "m.mp4"
    assert run_cli("--video", frame_dir, "--image0", frame_dir / "f002.png",
                   "--output_video", out, *FAST) == 0
    H = np.load(tmp_path / "m_frames.npz")["homographies"]
    assert _corner_error(H[2], np.eye(3)) < 0.5
    assert _corner_error(H[0], np.linalg.inv(_true_H(photo_bgr, 2))) < 2.0


def test_a_folder_is_read_in_natural_order_without_hidden_files(tmp_path, photo_bgr):
    folder = tmp_path / "seq"
    folder.mkdir()
    frames = _frames(photo_bgr)
    for k, name in enumerate(["frame1.png", "frame2.png", "frame10.png"]):
        cv2.imwrite(str(folder / name), frames[k])
    (folder / "._frame1.png").write_bytes(b"macOS resource fork")
    assert run_cli("--video", folder, "--output_video", tmp_path / "m.mp4", *FAST) == 0
    with open(tmp_path / "m_frames.csv", newline="") as f:
        assert [r["source"] for r in csv.DictReader(f)] == ["frame1.png", "frame2.png",
                                                             "frame10.png"]


def test_max_frames_counts_the_frames_matched_and_the_rate_follows_every(tmp_path, frame_dir):
    (frame_dir / "f001.png").write_bytes(b"not a png")
    out = tmp_path / "m.avi"
    assert run_cli("--video", frame_dir, "--output_video", out, "--max_frames", 3, *FAST) == 2
    with open(tmp_path / "m_frames.csv", newline="") as f:
        assert [int(r["frame"]) for r in csv.DictReader(f)] == [0, 2, 3]
    out2 = tmp_path / "e.avi"
    assert run_cli("--video", frame_dir, "--output_video", out2, "--every", 2, *FAST) == 0
    assert cv2.VideoCapture(str(out2)).get(cv2.CAP_PROP_FPS) == pytest.approx(5.0)


def test_viz_by_changes_the_pictures(tmp_path, frame_dir):
    pictures = {}
    for style in ("inliers", "confidence"):
        out = tmp_path / f"{style}.avi"
        assert run_cli("--video", frame_dir, "--output_video", out, "--max_frames", 2,
                       "--viz_by", style, *FAST) == 0
        pictures[style] = _read_video(out)[1].astype(int)
    assert np.abs(pictures["inliers"] - pictures["confidence"]).mean() > 1.0


def test_odd_sized_frames_keep_every_pixel_row_and_other_sizes_are_resized(tmp_path, photo_bgr):
    folder = tmp_path / "odd"
    folder.mkdir()
    frames = [cv2.resize(f, (161, 121)) for f in _frames(photo_bgr)[:3]]
    frames[2] = cv2.resize(frames[2], (200, 150))         # another size: resized to the first
    for k, frame in enumerate(frames):
        cv2.imwrite(str(folder / f"f{k}.png"), frame)
    out = tmp_path / "m.avi"
    assert run_cli("--video", folder, "--output_video", out, *FAST) == 0
    video = _read_video(out)
    assert len(video) == 3 and video[0].shape == (121 + 1, 161 + 10 + 161, 3)


@pytest.mark.parametrize("taken", ["m_frames.csv", "m_frames.npz"])
def test_a_table_name_taken_by_a_folder_is_refused_before_any_work(tmp_path, taken, capsys):
    (tmp_path / taken).mkdir()
    (tmp_path / "m.mp4").write_bytes(b"an earlier video")
    with pytest.raises(SystemExit) as exc:
        match.parse_args(["--video", "v.mp4", "--output_video", str(tmp_path / "m.mp4")])
    assert exc.value.code == 2 and f"{taken} is a folder" in capsys.readouterr().err
    assert (tmp_path / "m.mp4").read_bytes() == b"an earlier video"


def test_files_written_together_are_not_split_by_a_folder_in_the_way(tmp_path):
    from common.atomic_files import atomic_write_together
    (tmp_path / "b").mkdir()
    (tmp_path / "a").write_text("old")
    with pytest.raises(OSError, match="it is a folder"):
        atomic_write_together([(tmp_path / "a", lambda t: open(t, "w").write("new")),
                               (tmp_path / "b", lambda t: open(t, "w").write("new"))])
    assert (tmp_path / "a").read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "b"]


_REAL_CAPTURE = cv2.VideoCapture


class _FakeCamera:
    """cv2.VideoCapture for camera 0 only: the turning photo's frames, up to ``MAX_READS`` of
    them (a stream that missed its Ctrl-C then ends, and the test fails instead of writing
    frames without end); on the read numbered ``interrupt_at`` this process gets a SIGINT (a
    user's Ctrl-C). A file (the test reading the video written) opens in the real class."""
    frames, interrupt_at, opened, read_seconds = [], None, [], 0.0
    MAX_READS = 20

    def __new__(cls, source):
        return super().__new__(cls) if isinstance(source, int) else _REAL_CAPTURE(source)

    def __init__(self, index):
        self.index, self.reads = index, 0
        _FakeCamera.opened.append(index)

    def isOpened(self):
        return self.index == 0

    def get(self, prop):
        return 30.0 if prop == cv2.CAP_PROP_FPS else -1.0     # a camera lists no frame count

    def read(self):
        if self.reads >= self.MAX_READS:
            return False, None
        if self.reads == _FakeCamera.interrupt_at:
            import os
            import signal
            os.kill(os.getpid(), signal.SIGINT)
        time.sleep(_FakeCamera.read_seconds)            # a slow network stream
        frame = _FakeCamera.frames[self.reads % len(_FakeCamera.frames)]
        self.reads += 1
        return True, frame

    def grab(self):
        self.reads += 1
        return self.reads <= self.MAX_READS

    def release(self):
        pass


@pytest.fixture
def camera(monkeypatch, photo_bgr, python_sigint):
    import matching.video as video
    monkeypatch.setattr(_FakeCamera, "frames", _frames(photo_bgr))
    monkeypatch.setattr(_FakeCamera, "interrupt_at", None)
    monkeypatch.setattr(_FakeCamera, "opened", [])
    monkeypatch.setattr(_FakeCamera, "read_seconds", 0.0)
    monkeypatch.setattr(video.cv2, "VideoCapture", _FakeCamera)
    return _FakeCamera


def test_live_sources_are_cameras_numbers_and_urls_never_an_existing_file(tmp_path,
                                                                            monkeypatch):
    from matching.video import live_source
    monkeypatch.chdir(tmp_path)
    assert live_source("0") == 0 and live_source("12") == 12
    assert live_source("rtsp://192.168.1.9:554/live") == "rtsp://192.168.1.9:554/live"
    assert live_source("clip.mp4") is None and live_source(tmp_path) is None
    (tmp_path / "0").mkdir()                                   # a folder of frames named 0
    assert live_source("0") is None


def test_a_camera_stops_at_max_frames(tmp_path, camera, capsys):
    out = tmp_path / "cam.mp4"
    assert run_cli("--video", "0", "--output_video", out, "--max_frames", 3, *FAST) == 0
    assert camera.opened == [0] and len(_read_video(out)) == 3
    z = np.load(tmp_path / "cam_frames.npz")
    assert z["frames"].tolist() == [0, 1, 2]
    assert "3 frames matched" in capsys.readouterr().out


def test_a_live_video_plays_at_the_rate_its_frames_were_matched(tmp_path, camera, capsys):
    """A camera lists 30 frames/s; played at that rate, frames matched 5 a second made a
    video 6x too fast. Six frames: the first five set the rate, the sixth is written at it."""
    camera.read_seconds = 0.2
    out = tmp_path / "cam.avi"
    assert run_cli("--video", "0", "--output_video", out, "--max_frames", 6, *FAST) == 0
    assert len(_read_video(out)) == 6
    fps = cv2.VideoCapture(str(out)).get(cv2.CAP_PROP_FPS)
    assert 1.0 <= fps <= 5.0
    said = re.search(r"the video plays at ([0-9.]+) frames/s", capsys.readouterr().out)
    assert float(said.group(1)) == pytest.approx(fps, abs=0.06)


def test_a_live_rate_is_timed_from_the_first_picture_not_from_the_start(tmp_path,
                                                                         monkeypatch):
    """The camera's start and the reference's description come before the first picture:
    counted in, 5 pictures matched 2 a second after a 10 s start would play at 0.4
    frames/s. A clock that gives the pictures 0.5 s apart says 2.0."""
    import matching.video as video
    now = [0.0]
    monkeypatch.setattr(video.time, "perf_counter", lambda: now[0])
    said = []
    out = tmp_path / "live.avi"
    writer = video._VideoOut(str(out), out, fps=30.0, live=True, log=said.append)
    for k in range(video.LIVE_RATE_FRAMES):                # made at 0 s, pictures from 10 s
        now[0] = 10.0 + 0.5 * k
        writer.add(np.zeros((48, 64, 3), np.uint8))
    writer.release()
    assert said == ["note: the video plays at 2.0 frames/s, the rate the stream's first "
                    "5 frames were matched"]
    assert cv2.VideoCapture(str(out)).get(cv2.CAP_PROP_FPS) == pytest.approx(2.0)


def test_ctrl_c_ends_a_camera_stream_and_writes_the_frames_matched(tmp_path, camera, capsys):
    """A camera has no end: Ctrl-C is how it stops, and it kept nothing (every output is
    written whole or not at all, and an interrupt discarded them)."""
    camera.interrupt_at = 2                  # during the third read, after two frames matched
    out = tmp_path / "cam.avi"
    assert run_cli("--video", "0", "--output_video", out, "--every", 1, *FAST) == 0
    captured = capsys.readouterr()
    assert "interrupted: the stream ends here" in captured.out
    assert len(_read_video(out)) == 2
    with open(tmp_path / "cam_frames.csv", newline="") as f:
        assert [int(r["frame"]) for r in csv.DictReader(f)] == [0, 1]


def test_a_camera_that_does_not_open_is_one_line(tmp_path, camera, capsys):
    assert run_cli("--video", "7", "--output_video", tmp_path / "o.mp4", *FAST) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["error: cannot open camera 7"] and not (tmp_path / "o.mp4").exists()


def test_a_camera_that_is_absent_is_one_line_without_opencvs_own(tmp_path):
    """In a fresh process, with the real OpenCV: not its 'can't open camera by index' lines
    before this project's one."""
    import subprocess
    import sys
    proc = subprocess.run([sys.executable, "match.py", "--video", "63",
                           "--output_video", str(tmp_path / "o.mp4"), *FAST],
                          capture_output=True, text=True, cwd=match.__file__.rsplit("/", 1)[0])
    assert proc.returncode == 2 and not (tmp_path / "o.mp4").exists()
    assert proc.stderr == "error: cannot open camera 63\n", proc.stderr

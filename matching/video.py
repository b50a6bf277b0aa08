"""Match a reference image against every frame of a video or an image sequence, and write the
matches as a video (SuperGlue's demo_superglue.py, offline: a file in, a file out).

    python match.py --video clip.mp4 --output_video out.mp4 [--image0 ref.png] [--every 2]

The reference is ``--image0``, or else the first frame. It is described once; each frame then
gets SIFT, descriptors (and a graph), matching against the reference and RANSAC, and its
picture (``matching.viz.draw_result``) becomes one frame of the output. A folder is read as a
sequence of its images in natural name order (frame2 before frame10; hidden files such as
macOS's ``._`` companions left out; only those ``--every`` keeps are read; one that cannot be
read is skipped and listed, and the run exits 2); a frame of another size than the first is
resized to it, since a video's frames share one size. ``<output stem>_frames.csv`` lists every
frame's counts (and, for a folder, its file), and ``<output stem>_frames.npz`` holds ``frames`` (F,), ``homographies`` (F,3,3; reference ->
frame in their pixels, a resized frame's after resizing; NaN where RANSAC found none) and
``inliers`` (F,), for stabilising or fusing. The three files are written whole and together,
or not at all: an error or Ctrl-C leaves none of them changed.

A live source, a camera's number (``--video 0``) or a stream's URL (``rtsp://...``), has no
end: it stops at ``--max_frames``, or at Ctrl-C after the frame being matched, and either way
the frames matched so far are written (a second Ctrl-C stops at once and writes nothing).
Its video plays at the rate the frames were matched (``_VideoOut``), not at the camera's.
"""
from __future__ import annotations

import os
import re
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from common.atomic_files import atomic_write_together, csv_writer, npz_writer
from common.interrupt import StopRequest
from matching.io import ImageError, load_image, to_bgr_uint8
from matching.viz import draw_result

# Output containers and the codecs OpenCV's FFmpeg build writes into them.
VIDEO_CODECS = {".mp4": "mp4v", ".avi": "MJPG"}
FRAME_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm")
FOLDER_FPS = 10.0          # an image sequence has no rate of its own
MIN_FPS = 1.0              # a large --every: encoders refuse a rate near 0
LIVE_RATE_FRAMES = 5       # a live source's video plays at the rate these first frames took
CSV_FIELDS = ("frame", "source", "keypoints", "matches", "inliers", "homography", "time_s")


@dataclass
class VideoSummary:
    frames: int = 0                          # frames matched and written
    with_homography: int = 0
    rows: list = field(default_factory=list)
    homographies: list = field(default_factory=list)   # (3,3) reference -> frame, NaN if none
    unreadable: list = field(default_factory=list)     # numbers of a folder's frames skipped
    csv_path: Path | None = None
    npz_path: Path | None = None


def video_outputs(path: str | Path) -> tuple[Path, Path, Path]:
    """The video and its two tables beside it: <stem>_frames.csv and <stem>_frames.npz."""
    path = Path(path)
    return path, path.with_name(f"{path.stem}_frames.csv"), path.with_name(f"{path.stem}_frames.npz")


def check_video_output(path: str | Path) -> None:
    """A one-line ValueError unless ``path`` names a container VIDEO_CODECS can write and
    none of the three outputs' names is taken by a folder (found before any frame is matched,
    not when the files are moved into place)."""
    if Path(path).suffix.lower() not in VIDEO_CODECS:
        raise ValueError(f"--output_video {path}: must end in one of {', '.join(VIDEO_CODECS)}")
    for output in video_outputs(path):
        if output.is_dir():
            raise ValueError(f"--output_video {path}: {output} is a folder; give another name")


def check_sampling(every: int, max_frames: int) -> None:
    if every < 1:
        raise ValueError(f"--every must be >= 1, got {every}")
    if max_frames < 0:
        raise ValueError(f"--max_frames must be >= 0 (0: all), got {max_frames}")


def frame_files(folder: Path) -> list[Path]:
    """A folder's images in natural name order (frame2 before frame10), hidden files (macOS's
    ``._`` companions, say) left out."""
    def natural(path: Path):
        parts = re.split(r"(\d+)", path.name)            # text, number, text, ...
        return [int(p) if i % 2 else p for i, p in enumerate(parts)], path.name
    return sorted((p for p in folder.iterdir()
                   if p.suffix.lower() in FRAME_SUFFIXES and not p.name.startswith(".")),
                  key=natural)


def live_source(source: str | Path) -> int | str | None:
    """What cv2.VideoCapture opens for a live ``source``: a camera's number for a string of
    digits that names no file or folder, the URL itself for ``scheme://...``; None for a
    video file or a folder of frames."""
    text = str(source)
    if text.isdigit() and not Path(text).exists():
        return int(text)
    if re.match(r"^[a-z][a-z0-9+.-]*://", text, re.IGNORECASE):
        return text
    return None


@contextmanager
def _opencv_silent():
    """OpenCV's log off inside (0: LOG_LEVEL_SILENT), back to its level after."""
    level = cv2.getLogLevel()
    cv2.setLogLevel(0)
    try:
        yield
    finally:
        cv2.setLogLevel(level)


def _describe_live(live: int | str) -> str:
    return f"camera {live}" if isinstance(live, int) else f"stream {live}"


def open_frames(source: str | Path, every: int = 1, max_frames: int = 0, log=print
                ) -> tuple[Iterator[tuple[int, np.ndarray | ImageError, str]], float]:
    """(iterator of (frame number, BGR uint8 frame, file name or "" in a video), output frame
    rate): every ``every``-th frame of a video file, an image folder or a live source
    (``live_source``), at most ``max_frames`` of them (0: all); a folder's unreadable image
    comes as its ImageError and does not count."""
    check_sampling(every, max_frames)
    live = live_source(source)
    if live is not None:
        name = _describe_live(live)
        return _capture_frames(live, name, f"cannot open {name}", every, max_frames, log)
    source = Path(source)
    if source.is_dir():
        files = frame_files(source)
        if not files:
            raise ImageError(f"{source}: no images ({', '.join(FRAME_SUFFIXES)}) in the folder")
        chosen = [(n, path) for n, path in enumerate(files) if n % every == 0]
        return _folder_frames(chosen, max_frames), max(FOLDER_FPS / every, MIN_FPS)
    elif source.is_file():
        return _capture_frames(str(source), source, f"cannot open {source} as a video", every,
                               max_frames, log)
    raise ImageError(f"video not found: {source}")


def _capture_frames(target: int | str, name, failure: str, every: int, max_frames: int,
                    log=print) -> tuple[Iterator[tuple[int, np.ndarray, str]], float]:
    """open_frames' result for what cv2.VideoCapture opens (a file's path, a camera's number,
    a stream's URL); ``name`` is how notes call it, ``failure`` the one-line error when it
    does not open."""
    # FFmpeg and OpenCV print their own lines ("moov atom not found", "can't open camera by
    # index", "Connection refused") before the one-line error below says the same. OpenCV
    # reads FFmpeg's level once, at its first use of FFmpeg; a user's own setting wins.
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")    # AV_LOG_QUIET
    with _opencv_silent():
        capture = cv2.VideoCapture(target)
    if not capture.isOpened():
        raise ImageError(failure)
    fps = capture.get(cv2.CAP_PROP_FPS) or FOLDER_FPS
    return _video_frames(capture, name, every, max_frames, log), max(fps / every, MIN_FPS)


def _folder_frames(chosen, max_frames: int
                   ) -> Iterator[tuple[int, np.ndarray | ImageError, str]]:
    """The chosen (number, path) frames decoded in turn, until ``max_frames`` (0: all) were
    read; one that cannot be read comes as its ImageError, so that the caller skips that frame
    and keeps the others."""
    kept = 0
    for n, path in chosen:
        if max_frames and kept >= max_frames:
            return
        try:
            frame = load_image(path)
        except ImageError as exc:
            yield n, exc, path.name
            continue
        kept += 1
        yield n, frame, path.name


def _video_frames(capture, source, every: int, max_frames: int, log=print
                  ) -> Iterator[tuple[int, np.ndarray, str]]:
    """Every ``every``-th frame of an opened capture, at most ``max_frames`` (0: all); the
    frames between are grabbed, not converted to pictures. Frames are numbered as decoded:
    a stretch the decoder loses shifts the later numbers, and a file that ends early (fewer
    frames than its header lists) is said in a note."""
    n = kept = 0
    listed = int(capture.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
    try:
        while not (max_frames and kept >= max_frames):
            if n % every:
                ok, frame = capture.grab(), None
            else:
                ok, frame = capture.read()
            if not ok:
                if 0 < n < listed:
                    log(f"note: {source}: decoded {n} of the {listed} frames its header "
                        f"lists; the rest could not be read")
                break
            if frame is not None:
                yield n, to_bgr_uint8(frame, f"{source} frame {n}"), ""
                kept += 1
            n += 1
    finally:
        capture.release()
    if n == 0:
        raise ImageError(f"{source}: no frame could be decoded")


def match_video(matcher, source: str | Path, output: str | Path, reference: np.ndarray | None = None,
                every: int = 1, max_frames: int = 0, style: str = "inliers",
                log=print) -> VideoSummary:
    """Match ``reference`` (BGR, or None: the first frame) against the frames of ``source``
    with ``matcher`` (a matching.pipeline.Matcher); write the pictures to ``output`` and the
    counts and homographies to ``<output stem>_frames.csv`` / ``.npz``."""
    output = Path(output)
    check_video_output(output)
    frames, fps = open_frames(source, every, max_frames, log)
    live = live_source(source) is not None
    summary = VideoSummary()

    def write_video(tmp: str) -> None:
        nonlocal reference
        video = _VideoOut(tmp, output, fps, live, log)
        ref_features, size = None, None                  # size: (W, H) of the first frame
        # A live source's first Ctrl-C ends the stream after the frame being matched; a
        # second one stops at once, and nothing is written
        try:
            with StopRequest(enabled=live, announce=False) as stop:
                for n, frame, name in frames:
                    if stop.requested:
                        log("interrupted: the stream ends here; writing the frames matched "
                            "so far")
                        break
                    if isinstance(frame, ImageError):      # a folder's unreadable image
                        summary.unreadable.append(n)
                        log(f"frame {n}: error: {frame}; skipped")
                        continue
                    if size is None:
                        size = (frame.shape[1], frame.shape[0])
                        reference = frame if reference is None else reference
                        ref_features = matcher.features(reference, name="reference")
                        if not len(ref_features.kpts):
                            log("note: the reference has no keypoints: no frame can match it")
                    elif (frame.shape[1], frame.shape[0]) != size:
                        frame = cv2.resize(frame, size, interpolation=cv2.INTER_AREA)
                    picture, row, H = _match_frame(matcher, ref_features, reference, frame, n,
                                                   style)
                    video.add(picture)
                    _add_row(summary, name, row, H)
                    log(f"frame {n}: {row['matches']} matches, {row['inliers']} inliers, "
                        f"{row['time_s']} s")
                video.finish()               # a live stream shorter than LIVE_RATE_FRAMES
        finally:
            frames.close()                             # a capture is released
            video.release()
        if not summary.frames:
            raise ImageError(f"{source}: none of the chosen frames could be read")

    def write_table(tmp: str) -> None:     # runs after write_video: summary.rows is full
        csv_writer(CSV_FIELDS, summary.rows)(tmp)

    def write_homographies(tmp: str) -> None:
        npz_writer(frames=np.array([r["frame"] for r in summary.rows], np.int64),
                   homographies=np.array(summary.homographies, np.float64).reshape(-1, 3, 3),
                   inliers=np.array([r["inliers"] for r in summary.rows], np.int64))(tmp)

    _, summary.csv_path, summary.npz_path = video_outputs(output)
    # the video and its two tables appear together, or none of them changes
    atomic_write_together([(output, write_video), (summary.csv_path, write_table),
                           (summary.npz_path, write_homographies)])
    return summary


def _add_row(summary: VideoSummary, name: str, row: dict, H: np.ndarray) -> None:
    """One matched frame's row and H in the summary."""
    row["source"] = name
    summary.frames += 1
    summary.with_homography += row["homography"]
    summary.homographies.append(H)
    summary.rows.append(row)


class _VideoOut:
    """The output video in ``tmp``, opened at its first picture's size. A file or a folder
    plays at its own rate (``fps``). A live source has no rate that describes the pictures:
    a camera delivers 30 frames a second and the matching keeps a few, so its video plays at
    the rate they were matched, measured between the first LIVE_RATE_FRAMES pictures (at most
    ``fps``), and lasts about as long as the stream did. The clock starts at the first
    picture, not before it: the camera's start and the reference's description come once,
    before any frame, and would make the rate read low."""

    def __init__(self, tmp: str, output: Path, fps: float, live: bool, log=print):
        self.tmp, self.output, self.fps, self.live, self.log = tmp, output, fps, live, log
        self.writer, self.pending, self.added_at = None, [], []

    def add(self, picture: np.ndarray) -> None:
        picture = _even_size(picture)
        if self.writer is None and self.live:
            self.pending.append(picture)
            self.added_at.append(time.perf_counter())
            if len(self.pending) >= LIVE_RATE_FRAMES:
                self.finish()
            return
        if self.writer is None:
            self._open(self.fps, picture)
        self.writer.write(picture)

    def finish(self) -> None:
        """Open a live source's video at the rate its pictures so far were matched and write
        them: at the LIVE_RATE_FRAMES-th picture, or at the end of a shorter stream."""
        if self.writer is not None or not self.pending:
            return
        rate = min(max(self._matched_rate(), MIN_FPS), self.fps)
        self.log(f"note: the video plays at {rate:.1f} frames/s, the rate the stream's first "
                 f"{len(self.pending)} frames were matched")
        self._open(rate, self.pending[0])
        for picture in self.pending:
            self.writer.write(picture)
        self.pending = []

    def _matched_rate(self) -> float:
        """Pictures a second between the first pending picture and the last; a stream of one
        picture has no interval, and plays at the source's rate (a single still)."""
        if len(self.added_at) < 2:
            return self.fps
        return (len(self.added_at) - 1) / max(self.added_at[-1] - self.added_at[0], 1e-6)

    def release(self) -> None:
        if self.writer is not None:
            self.writer.release()

    def _open(self, fps: float, picture: np.ndarray) -> None:
        self.writer = _open_writer(self.tmp, self.output, fps, picture)


def _match_frame(matcher, ref_features, reference: np.ndarray, frame: np.ndarray, n: int,
                 style: str) -> tuple[np.ndarray, dict, np.ndarray]:
    """(picture, csv row, (3,3) H reference -> frame or NaN) of frame ``n``."""
    t0 = time.perf_counter()
    result = matcher.match_features(ref_features, matcher.features(frame, name=f"frame {n}"))
    seconds = time.perf_counter() - t0
    label = [f"{result.method.upper()} frame {n}: {result.num_inliers} inliers / "
             f"{result.num_matches} matches", f"{1000 * seconds:.0f} ms"]
    row = dict(frame=n, keypoints=len(result.keypoints1), matches=result.num_matches,
               inliers=result.num_inliers, homography=result.H is not None,
               time_s=f"{seconds:.3f}")
    H = np.full((3, 3), np.nan) if result.H is None else np.asarray(result.H, np.float64)
    return draw_result(result, reference, frame, label, style), row, H


def _even_size(picture: np.ndarray) -> np.ndarray:
    """The picture with a black row / column added where its height / width is odd: the
    encoders crop odd sizes to even ones, which would cut off the last row or column."""
    h, w = picture.shape[:2]
    if h % 2 == 0 and w % 2 == 0:
        return picture
    return cv2.copyMakeBorder(picture, 0, h % 2, 0, w % 2, cv2.BORDER_CONSTANT, value=0)


def _open_writer(tmp: str, output: Path, fps: float, picture: np.ndarray):
    """cv2.VideoWriter into ``tmp`` at the first picture's size, with ``output``'s codec."""
    codec = VIDEO_CODECS[output.suffix.lower()]
    writer = cv2.VideoWriter(tmp, cv2.VideoWriter_fourcc(*codec), fps,
                             (picture.shape[1], picture.shape[0]))
    if not writer.isOpened():
        raise OSError(f"cannot write {output}: OpenCV has no {codec} encoder here")
    return writer

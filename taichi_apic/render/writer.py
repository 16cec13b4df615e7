"""Frame output: numbered PNGs written atomically, assembled into an MP4 or GIF at the end.

Every file appears under its final name only when it is complete: it is written to a
temporary name in the same folder and moved into place with ``os.replace``, so a run
that is killed leaves no half-written frame or video behind (at most a stray
``.*.tmp`` file from the very moment of the kill).
"""
from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Dict, Optional

import numpy as np

from taichi_apic import atomic

VIDEO_KINDS = ("mp4", "gif", "none")
_FRAME_NAME = re.compile(r"(\d{5,})\.png")


def _check_image(image) -> np.ndarray:
    img = np.asarray(image)
    if img.dtype != np.uint8:
        raise ValueError(f"image must be uint8, got dtype {img.dtype}")
    if img.ndim != 3 or img.shape[2] not in (3, 4) or img.shape[0] < 1 or img.shape[1] < 1:
        raise ValueError(f"image must have shape (height, width, 3 or 4), got {img.shape}")
    return np.ascontiguousarray(img)


def write_png_atomic(path, image: np.ndarray) -> Path:
    """Write a (height, width, 3|4) uint8 image as PNG at ``path``, atomically.

    The data goes to a temporary file in the same folder first, then ``os.replace``
    moves it onto ``path``; on any error the temporary file is removed.
    """
    import imageio.v3 as iio

    img = _check_image(image)
    path = Path(path)
    # encoded in memory, written with a plain write: a full disk fails that write alone (an
    # imageio plugin left open on a failed file reports it again, as a traceback, when collected)
    data = iio.imwrite("<bytes>", img, extension=".png")
    with atomic.atomic_target(path, ".png.tmp") as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
    return path


def ffmpeg_exe() -> str:
    """Path of the ffmpeg binary imageio will use; RuntimeError saying why if there is none."""
    try:
        import imageio_ffmpeg
    except ImportError as exc:
        raise RuntimeError("MP4 output needs ffmpeg, but the imageio-ffmpeg package is not "
                           "installed (pip install imageio-ffmpeg), or use video = 'gif' "
                           "or 'none'") from exc
    try:
        return imageio_ffmpeg.get_ffmpeg_exe()
    except Exception as exc:
        raise RuntimeError(f"MP4 output needs ffmpeg, but none was found ({exc}); install "
                           "imageio-ffmpeg with its bundled binary, set IMAGEIO_FFMPEG_EXE "
                           "to an ffmpeg executable, or use video = 'gif' or 'none'") from exc


def mp4_complete(path) -> bool:
    """Whether an MP4 file's top-level boxes are whole and include ``moov`` and ``mdat``."""
    try:
        size = os.path.getsize(path)
        seen, off = set(), 0
        with open(path, "rb") as f:
            while off < size:
                f.seek(off)
                head = f.read(8)
                if len(head) < 8:
                    return False
                n = int.from_bytes(head[:4], "big")
                if n == 1:
                    n = int.from_bytes(f.read(8), "big")
                elif n == 0:
                    n = size - off
                if n < 8 or off + n > size:
                    return False
                seen.add(head[4:8])
                off += n
    except OSError:
        return False
    return {b"moov", b"mdat"} <= seen


def _pad_even(img: np.ndarray, height: int, width: int) -> np.ndarray:
    """Crop or edge-pad an RGB frame to exactly (height, width) (both even for yuv420p)."""
    img = img[:height, :width, :3]
    ph, pw = height - img.shape[0], width - img.shape[1]
    if ph or pw:
        img = np.pad(img, ((0, ph), (0, pw), (0, 0)), mode="edge")
    return np.ascontiguousarray(img)


class FrameWriter:
    """Write ``out_dir/frames/NNNNN.png`` per frame; ``close()`` makes ``out_dir/{name}.mp4|gif``.

    ``video`` is ``"mp4"`` (libx264, yuv420p, needs ffmpeg: checked here, so a run
    fails before it starts rather than at its end), ``"gif"`` (loops forever, 1/fps
    seconds a frame) or ``"none"``.  The video holds the frames this writer wrote, in
    frame-index order; with ``include_existing=True`` also the numbered PNGs already in
    ``frames/`` (a resumed run).
    """

    def __init__(self, out_dir, video: str = "mp4", fps: float = 30.0, name: str = "video",
                 include_existing: bool = False):
        if video not in VIDEO_KINDS:
            raise ValueError(f"video must be one of {', '.join(VIDEO_KINDS)}, got {video!r}")
        fps = float(fps)
        if not (np.isfinite(fps) and fps > 0):
            raise ValueError(f"fps must be a positive number, got {fps!r}")
        if not name or os.sep in name or (os.altsep and os.altsep in name):
            raise ValueError(f"video name must be a plain file name, got {name!r}")
        if video == "mp4":
            ffmpeg_exe()
        self.out_dir = Path(out_dir)
        self.frames_dir = self.out_dir / "frames"
        with atomic.reporting(self.frames_dir):
            self.frames_dir.mkdir(parents=True, exist_ok=True)
        self.video, self.fps, self.name = video, fps, name
        self._frames: Dict[int, Path] = {}
        if include_existing:
            for entry in self.frames_dir.iterdir():
                m = _FRAME_NAME.fullmatch(entry.name)
                if m and entry.is_file():
                    self._frames[int(m.group(1))] = entry
        self._closed = False
        self._result: Optional[Path] = None

    def frame_path(self, frame_index: int) -> Path:
        return self.frames_dir / f"{int(frame_index):05d}.png"

    def write(self, frame_index: int, image: np.ndarray) -> Path:
        """Write frame ``frame_index`` (>= 0) as a PNG, atomically; returns its path."""
        if self._closed:
            raise RuntimeError("FrameWriter.write after close()")
        if isinstance(frame_index, bool) or int(frame_index) != frame_index or frame_index < 0:
            raise ValueError(f"frame_index must be a non-negative integer, got {frame_index!r}")
        path = write_png_atomic(self.frame_path(frame_index), image)
        self._frames[int(frame_index)] = path
        return path

    @property
    def frame_count(self) -> int:
        return len(self._frames)

    def close(self) -> Optional[Path]:
        """Assemble the video from the PNGs (atomically); its path, or None for video='none'
        or when no frame was written.  Closing twice returns the first result."""
        if self._closed:
            return self._result
        self._closed = True
        if self.video == "none" or not self._frames:
            return None
        paths = [self._frames[k] for k in sorted(self._frames)]
        target = self.out_dir / f"{self.name}.{self.video}"
        try:
            with atomic.atomic_target(target, f".tmp.{self.video}") as tmp:
                if self.video == "mp4":
                    self._write_mp4(Path(tmp), paths)
                else:
                    self._write_gif(Path(tmp), paths)
        except atomic.OutputError as e:
            raise self._video_error(target, e) from None
        self._result = target
        return target

    def discard(self) -> None:
        """Close without making the video (the frames stay): after a failed write."""
        self._closed = True

    def _video_error(self, target: Path, e: "atomic.OutputError") -> "atomic.OutputError":
        """One line for a failed video: imageio-ffmpeg reports a full disk as a broken pipe
        (an IOError holding the whole ffmpeg command line), so look at the disk itself."""
        import errno
        import shutil
        if e.errno is None or e.errno == errno.EPIPE:
            try:
                free = shutil.disk_usage(self.out_dir).free
            except OSError:
                free = None
            if free is not None and free < 4 * 1024 * 1024:
                return atomic.OutputError(target, OSError(errno.ENOSPC, os.strerror(errno.ENOSPC)))
            first = (e.strerror or "").split(" FFMPEG COMMAND:")[0].strip() or "the video encoder failed"
            return atomic.OutputError(target, OSError(e.errno, first[:300]))
        return e

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.close()
        else:
            self._closed = True     # keep the frames, skip the video

    # ------------------------------------------------------------------ encoders
    def _write_mp4(self, tmp: Path, paths) -> None:
        """H.264 (libx264, yuv420p, imageio quality 7) through imageio's ffmpeg plugin,
        frames streamed one at a time, cropped/padded to the first frame's even size.

        imageio does not pass on ffmpeg's exit status (a full disk while ffmpeg writes the
        MP4's index goes unreported), so the finished file is checked: OSError unless its
        top-level boxes are whole and hold the index (``moov``) and the data (``mdat``).
        ffmpeg itself is kept quiet; a failure is reported here, in one line."""
        import imageio.v2 as iio2
        import imageio.v3 as iio

        ffmpeg_exe()
        first = iio.imread(paths[0])
        height, width = first.shape[0] + first.shape[0] % 2, first.shape[1] + first.shape[1] % 2
        writer = iio2.get_writer(tmp, format="FFMPEG", mode="I", fps=self.fps, codec="libx264",
                                 pixelformat="yuv420p", quality=7, macro_block_size=1,
                                 ffmpeg_log_level="quiet")
        try:
            writer.append_data(_pad_even(first, height, width))
            for p in paths[1:]:
                writer.append_data(_pad_even(iio.imread(p), height, width))
        finally:
            writer.close()
        if not mp4_complete(tmp):
            raise OSError("ffmpeg did not finish the MP4 (its index is missing)")

    def _write_gif(self, tmp: Path, paths) -> None:
        """Animated GIF through imageio (Pillow): 1000/fps ms a frame, loop = 0 (forever).
        Every frame is held in memory until the file is written: meant for short clips."""
        import imageio.v3 as iio

        frames = [iio.imread(p)[..., :3] for p in paths]
        h, w = frames[0].shape[:2]
        frames = [_pad_even(f, h, w) if f.shape[:2] != (h, w) else f for f in frames]
        data = iio.imwrite("<bytes>", np.stack(frames), extension=".gif", duration=1000.0 / self.fps, loop=0)
        with open(tmp, "wb") as f:      # encoded in memory (see write_png_atomic), one plain write
            f.write(data)

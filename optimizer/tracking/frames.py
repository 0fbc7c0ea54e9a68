"""The frames a track reads: one image, a folder of images (in name order), or a video (through
``imageio-ffmpeg``'s ffmpeg, its fps from the file). Everything is bounded before it is read:
the number of frames and each frame's size; a larger frame is scaled down for the detector."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np

__all__ = ["Frames", "open_frames", "IMAGE_SUFFIXES", "MAX_FRAMES", "MAX_SIDE", "DETECT_SIDE"]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".webp")
#: the most frames a track reads (an hour at 25 fps) and the largest side a frame may declare
MAX_FRAMES = 90_000
MAX_SIDE = 8192
#: frames are scaled down to at most this side for the detector (MediaPipe runs at 192 px inside)
DETECT_SIDE = 1024


@dataclasses.dataclass
class Frames:
    """What a track reads: ``count`` frames of ``size`` (width, height) at ``fps``; iterate for
    ``(H, W, 3)`` uint8 RGB frames, scaled by ``scale`` (<= 1) from the file's size."""

    source: str
    kind: str  # "image", "folder" or "video"
    count: int
    size: tuple[int, int]
    fps: float | None
    scale: float
    _reader: object

    def __iter__(self) -> Iterator[np.ndarray]:
        return self._reader()


def _scaled(image: np.ndarray, scale: float) -> np.ndarray:
    if scale >= 1.0:
        return image
    from PIL import Image

    height, width = image.shape[:2]
    size = (max(1, round(width * scale)), max(1, round(height * scale)))
    return np.asarray(Image.fromarray(image).resize(size, Image.BILINEAR))


def _scale_for(width: int, height: int, where: str) -> float:
    if not (1 <= width <= MAX_SIDE and 1 <= height <= MAX_SIDE):
        raise ValueError(
            f"{where}: a frame of {width} x {height}; at most {MAX_SIDE} a side is read"
        )
    return min(1.0, DETECT_SIDE / max(width, height))


def _image(path: Path) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as image:
            _scale_for(*image.size, str(path))  # the declared size first, then the pixels
            return np.asarray(image.convert("RGB"))
    except Image.DecompressionBombError:  # PIL's own guard, before the size is known here
        raise ValueError(
            f"{path}: declares a frame too large to read; at most {MAX_SIDE} a side is read"
        ) from None
    except (UnidentifiedImageError, OSError) as exc:
        raise ValueError(f"{path}: not an image diffhead can read ({type(exc).__name__})") from None


def _image_frames(paths: list[Path], source: str, kind: str, fps: float | None) -> Frames:
    first = _image(paths[0])
    height, width = first.shape[:2]
    scale = _scale_for(width, height, str(paths[0]))

    def read() -> Iterator[np.ndarray]:
        for path in paths:
            image = _image(path)
            if image.shape[:2] != (height, width):
                raise ValueError(
                    f"{path}: {image.shape[1]} x {image.shape[0]}, the folder's first image is "
                    f"{width} x {height}: a track's frames share one size"
                )
            yield _scaled(image, scale)

    size = (round(width * scale), round(height * scale)) if scale < 1 else (width, height)
    return Frames(source, kind, len(paths), size, fps, scale, read)


def _video_frames(path: Path, max_frames: int) -> Frames:
    import imageio_ffmpeg

    try:
        reader = imageio_ffmpeg.read_frames(str(path))
        meta = next(reader)
    except (OSError, RuntimeError, StopIteration) as exc:
        raise ValueError(
            f"{path}: not a video ffmpeg can read ({str(exc).splitlines()[0][:160] if str(exc) else type(exc).__name__})"
        ) from None
    finally:
        if "reader" in locals():
            reader.close()
    width, height = (int(v) for v in meta.get("size", (0, 0)))
    scale = _scale_for(width, height, str(path))
    fps = float(meta.get("fps") or 0) or None
    duration = float(meta.get("duration") or 0)
    count = int(round(duration * fps)) if fps and duration else 0
    if count > max_frames:
        raise ValueError(
            f"{path}: {count:,} frames ({duration:.0f} s at {fps:g} fps); at most {max_frames:,} "
            "are tracked (--max-frames, or cut the video)"
        )

    def read() -> Iterator[np.ndarray]:
        frames = imageio_ffmpeg.read_frames(str(path))
        try:
            next(frames)
            for n, raw in enumerate(frames):
                if n >= max_frames:
                    raise ValueError(f"{path}: more than {max_frames:,} frames (--max-frames)")
                image = np.frombuffer(raw, np.uint8).reshape(height, width, 3)
                yield _scaled(image, scale)
        finally:
            frames.close()

    size = (round(width * scale), round(height * scale)) if scale < 1 else (width, height)
    return Frames(str(path), "video", count, size, fps, scale, read)


def open_frames(source: str, fps: float | None = None, max_frames: int = MAX_FRAMES) -> Frames:
    """The frames of ``source``: an image file, a folder of images, or a video; ``fps`` for
    images (a video's own is used). ``ValueError`` naming the file for anything else."""
    path = Path(source)
    if fps is not None and not (math.isfinite(fps) and 1 <= fps <= 1000):
        raise ValueError(f"--fps {fps}: frames per second between 1 and 1000")
    if path.is_dir():
        paths = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not paths:
            raise ValueError(f"{path}: no images ({', '.join(IMAGE_SUFFIXES)}) in the folder")
        if len(paths) > max_frames:
            raise ValueError(f"{path}: {len(paths):,} images; at most {max_frames:,} are tracked")
        return _image_frames(paths, str(path), "folder", fps or 25.0)
    if not path.is_file():
        raise ValueError(f"{path}: no such file or folder")
    if path.suffix.lower() in IMAGE_SUFFIXES:
        return _image_frames([path], str(path), "image", fps)
    return _video_frames(path, max_frames)

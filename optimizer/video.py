"""Videos of a bundle: a FLAME sequence or a turntable, encoded to MP4 (and PNG frames).

Frames are rendered in small batches by :class:`~optimizer.bundle.renders.BundleViews`; the
colour comes from the baked texture (fast, no model) or from the latent texture decoded by
the VAE (the paper's path); an optional textureless view is placed to the right. MP4 is
H.264 (yuv420p, plays everywhere) through ``imageio-ffmpeg``, whose wheel carries ffmpeg.
The file is written under a temporary name and renamed when complete (PNG frames into a
temporary sibling folder, moved in at the end), so an interrupted render never leaves a
truncated video or a partial set of frames under the requested names.

Output policy (``docs/bundle.md``): an existing video is replaced only when diffhead wrote it
(its MP4 ``comment`` tag is :data:`VIDEO_TAG`) or with ``--overwrite``; a folder or link at
``--out``, and a ``--png-dir`` holding anything but ``frame_NNNN.png`` files, are refused.
"""

from __future__ import annotations

import dataclasses
import os
import re
import shutil
import tempfile
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from .atomic import default_mode
from .bundle.renders import BundleViews, View

__all__ = ["VideoConfig", "render_frames", "write_video", "check_video_targets", "VIDEO_TAG"]

#: the MP4 comment tag of diffhead's videos: a file carrying it may be replaced
VIDEO_TAG = b"written by diffhead"
_FRAME = re.compile(r"frame_\d{4,}\.png")


@dataclasses.dataclass
class VideoConfig:
    size: int = 512
    fps: float = 25.0
    #: "baked" (texture.png) or "decoded" (latent texture through the VAE)
    texture: str = "baked"
    #: add the textureless render on the right
    geometry: bool = False
    #: its light turns with the camera (a turntable's back of the head is lit), else the
    #: shading cue's fixed light
    light_follows_camera: bool = False
    #: background grey level in [0, 1]
    background: float = 1.0
    batch: int = 4

    def __post_init__(self) -> None:
        if self.texture not in ("baked", "decoded"):
            raise ValueError(f"texture must be 'baked' or 'decoded', got {self.texture!r}")
        if self.size % 16:
            raise ValueError(
                f"video size must be a multiple of 16 (H.264 macroblocks), got {self.size}"
            )
        if self.fps <= 0:
            raise ValueError(f"fps must be positive, got {self.fps}")


def render_frames(
    views_of: BundleViews,
    views: list[View],
    config: VideoConfig,
    decode: Callable[[Tensor], Tensor] | None = None,
) -> Iterator[np.ndarray]:
    """Yield ``(size, size or 2 size, 3)`` uint8 frames, one per view."""
    if config.texture == "decoded" and decode is None:
        raise ValueError(
            "texture='decoded' needs the VAE decoder (pass the Stable Diffusion model)"
        )
    for s in range(0, len(views), config.batch):
        batch = views[s : s + config.batch]
        background = torch.full((len(batch), 3, config.size, config.size), float(config.background))
        images = views_of.textured(
            batch, background, decode if config.texture == "decoded" else None
        )
        if config.geometry:
            images = torch.cat(
                [images, views_of.geometry(batch, background, config.light_follows_camera)], dim=3
            )
        for image in images:
            yield (image.permute(1, 2, 0).cpu().numpy() * 255 + 0.5).astype(np.uint8)


def _is_our_video(path: Path) -> bool:
    """True when ``path`` carries :data:`VIDEO_TAG` (the moov atom, with the tag, is at either end)."""
    chunk = 1 << 22
    with open(path, "rb") as fh:
        head = fh.read(chunk)
        fh.seek(max(0, path.stat().st_size - chunk))
        return VIDEO_TAG in head or VIDEO_TAG in fh.read(chunk)


def check_video_targets(
    out: str | os.PathLike, png_dir: str | os.PathLike | None = None, overwrite: bool = False
) -> None:
    """Refuse (:class:`~optimizer.outputs.OutputError`, exit 2) outputs a render must not replace;
    read-only, so the CLI calls it before anything loads."""
    from .outputs import OutputError, check_file_target

    out = Path(out)
    if out.suffix.lower() != ".mp4":
        raise ValueError(f"{out}: the video is written as MP4; name the file .mp4")
    check_file_target(out, out.is_file() and _is_our_video(out), overwrite)
    if png_dir is not None:
        png_dir = Path(png_dir)
        if png_dir.is_symlink() or (png_dir.exists() and not png_dir.is_dir()):
            raise OutputError(
                f"--png-dir {png_dir}: exists and is not a folder; choose another path"
            )
        other = (
            sorted(p.name for p in png_dir.iterdir() if not _FRAME.fullmatch(p.name))
            if png_dir.is_dir()
            else []
        )
        if other:
            raise OutputError(
                f"--png-dir {png_dir}: holds {', '.join(other[:3])}, not only frame_NNNN.png files; "
                "choose another folder (diffhead replaces only its own frames)"
            )


def write_video(
    frames: Iterable[np.ndarray],
    out: str | os.PathLike,
    fps: float,
    total: int,
    png_dir: str | os.PathLike | None = None,
    progress: bool = True,
    overwrite: bool = False,
) -> Path:
    """Encode ``frames`` to ``out`` (.mp4), optionally also writing ``png_dir/frame_0000.png``...

    Refuses what :func:`check_video_targets` refuses (``overwrite``: any existing file at ``out``).
    """
    import imageio_ffmpeg
    from PIL import Image
    from tqdm import tqdm

    out = Path(out)
    check_video_targets(out, png_dir, overwrite)
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=out.parent, prefix=f".{out.stem}.", suffix=".partial.mp4")
    os.close(fd)
    tmp = Path(tmp)
    png_tmp = None
    if (
        png_dir is not None
    ):  # frames go to a fresh sibling folder, moved in once the video is complete
        png_dir = Path(png_dir)
        png_dir.parent.mkdir(parents=True, exist_ok=True)
        png_tmp = Path(
            tempfile.mkdtemp(dir=png_dir.parent, prefix=f".{png_dir.name}.", suffix=".partial")
        )
    writer = None
    try:
        for i, frame in enumerate(
            tqdm(frames, total=total, desc="render", unit="frame", disable=not progress)
        ):
            if writer is None:
                h, w = frame.shape[:2]
                writer = imageio_ffmpeg.write_frames(
                    str(tmp),
                    (w, h),
                    fps=fps,
                    codec="libx264",
                    pix_fmt_out="yuv420p",
                    quality=8,
                    macro_block_size=16,
                    ffmpeg_log_level="error",
                    output_params=["-metadata", f"comment={VIDEO_TAG.decode()}"],
                )
                writer.send(None)  # start the encoder
            writer.send(np.ascontiguousarray(frame))
            if png_tmp is not None:
                Image.fromarray(frame).save(png_tmp / f"frame_{i:04d}.png")
        if writer is None:
            raise ValueError("no frames to encode")
        writer.close()
        writer = None
        if png_tmp is not None:
            png_dir.mkdir(parents=True, exist_ok=True)
            for frame_png in sorted(png_tmp.iterdir()):
                os.replace(frame_png, png_dir / frame_png.name)
        os.chmod(tmp, default_mode())  # mkstemp's 0600 would survive the rename
        os.replace(tmp, out)
    finally:
        try:
            if writer is not None:
                writer.close()
        finally:  # even when closing the encoder fails, no .NAME.*.partial.mp4 stays behind
            tmp.unlink(missing_ok=True)
            if png_tmp is not None:
                shutil.rmtree(png_tmp, ignore_errors=True)
    return out

"""The sample clip: a few seconds of talking, blinking and looking about, as a FLAME sequence.

``diffhead sample-clip --head standin|flame --out FILE.npz`` makes it; the two shipped files
(``sample_standin.npz``, ``sample_flame.npz`` beside this module) are its output with the
defaults, and ``--sequence sample`` (``render``, ``export``, ``view``) picks the one for the
avatar's head: the stand-in's for a bundle made without a FLAME file, else FLAME's. The demo's
GLB carries it as its clip.

Both share the pose, which means the same on every FLAME head (axis-angles of root, neck,
jaw, eyes, in radians):

- **talking**: the jaw opens in syllables, about 4 a second, 3-12 degrees each, in phrases of
  1-2.5 s with pauses of 0.3-0.8 s between them (the jaw closed);
- **the neck** sways slowly (low-passed noise, about 3 degrees) and nods a little on each
  phrase's start;
- **the eyes** look about together: a fixation of 0.6-1.8 s, then a saccade (within a frame)
  to a new direction within 6 degrees.

The expression differs by head, because what a component means does:

- **stand-in** (``head.standin.EXPRESSION_NAMES``): ``jaw_open`` follows the jaw, blinks
  (``blink_left`` and ``blink_right`` together, 2.5 units, 0.16 s each, every 2-4.5 s), a smile
  now and then;
- **FLAME**: the first two components, small and smooth (within +-0.8): FLAME's components are
  PCA modes whose meaning is not named here, and a blink is not one of them, so the FLAME clip
  does not blink.

Deterministic: the same ``seed``, ``seconds`` and ``fps`` give the same file.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

__all__ = ["HEADS", "SAMPLE", "make_sample_clip", "sample_clip_path", "resolve_sequence"]

#: what ``--sequence`` takes for the shipped clip
SAMPLE = "sample"
HEADS = ("standin", "flame")
_FOLDER = Path(__file__).parent


def sample_clip_path(head: str) -> Path:
    if head not in HEADS:
        raise ValueError(f"sample clip: head must be one of {', '.join(HEADS)}, got {head!r}")
    return _FOLDER / f"sample_{head}.npz"


def _smooth_noise(rng, frames: int, fps: float, seconds: float) -> np.ndarray:
    """Unit-std noise low-passed with a Gaussian of ``seconds`` (frames,)."""
    sigma = max(seconds * fps, 1e-6)
    radius = int(math.ceil(3 * sigma))
    kernel = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma) ** 2)
    white = rng.standard_normal(frames + 2 * radius)
    smooth = np.convolve(white, kernel / kernel.sum(), mode="valid")
    return smooth / max(smooth.std(), 1e-9)


def _talking_jaw(rng, frames: int, fps: float) -> tuple[np.ndarray, np.ndarray]:
    """Jaw opening in radians (frames,) and each phrase's start frame."""
    t = np.arange(frames) / fps
    jaw = np.zeros(frames)
    starts, now = [], 0.2
    while now < t[-1]:
        length = rng.uniform(1.0, 2.5)
        starts.append(int(now * fps))
        syllable = now
        while syllable < min(now + length, t[-1]):
            duration = rng.uniform(0.18, 0.32)
            height = math.radians(rng.uniform(3.0, 12.0))
            inside = (t >= syllable) & (t < syllable + duration)
            jaw[inside] = np.maximum(
                jaw[inside], height * np.sin(np.pi * (t[inside] - syllable) / duration) ** 2
            )
            syllable += duration
        now += length + rng.uniform(0.3, 0.8)
    return jaw, np.array(starts, dtype=int)


def _gaze(rng, frames: int, fps: float) -> np.ndarray:
    """(frames, 2) eye rotations about x and y in radians: fixations joined by saccades."""
    out = np.zeros((frames, 2))
    frame = 0
    while frame < frames:
        hold = int(rng.uniform(0.6, 1.8) * fps)
        direction = rng.uniform(-1, 1, 2)
        direction *= math.radians(6.0) * min(1.0, 1.0 / max(np.linalg.norm(direction), 1e-9))
        out[frame : frame + hold] = direction
        frame += max(hold, 1)
    return out


def _blinks(rng, frames: int, fps: float) -> np.ndarray:
    """(frames,) in [0, 1]: 1 at a blink's closed moment."""
    t = np.arange(frames) / fps
    out = np.zeros(frames)
    now = rng.uniform(0.5, 1.5)
    while now < t[-1]:
        out = np.maximum(out, np.exp(-0.5 * ((t - now) / 0.04) ** 2))  # about 0.16 s wide
        now += rng.uniform(2.0, 4.5)
    return out


def make_sample_clip(head: str = "standin", seconds: float = 6.0, fps: float = 25.0, seed: int = 0):
    """The sample clip for ``head`` (module docstring) as a ``FlameSequence``."""
    from diffhead_formats.sequence import FlameSequence

    if head not in HEADS:
        raise ValueError(f"sample clip: head must be one of {', '.join(HEADS)}, got {head!r}")
    if not (0.5 <= seconds <= 600 and 1 <= fps <= 240):
        raise ValueError(
            f"sample clip: seconds must lie in [0.5, 600] and fps in [1, 240], got {seconds}, {fps}"
        )
    rng = np.random.default_rng(seed)
    frames = int(round(seconds * fps))
    jaw, phrase_starts = _talking_jaw(rng, frames, fps)
    pose = np.zeros((frames, 5, 3))
    nod = np.zeros(frames)
    for start in phrase_starts:  # a small nod as each phrase starts
        k = np.arange(frames) - start
        nod += math.radians(2.0) * np.exp(-0.5 * (k / (0.15 * fps)) ** 2)
    pose[:, 1, 0] = math.radians(2.0) * _smooth_noise(rng, frames, fps, 0.8) + nod
    pose[:, 1, 1] = math.radians(3.0) * _smooth_noise(rng, frames, fps, 1.0)
    pose[:, 1, 2] = math.radians(1.5) * _smooth_noise(rng, frames, fps, 1.2)
    pose[:, 2, 0] = jaw
    gaze = _gaze(rng, frames, fps)
    pose[:, 3, :2] = pose[:, 4, :2] = gaze
    blink = _blinks(rng, frames, fps)
    if head == "standin":
        from ..head.standin import EXPRESSION_NAMES

        expression = np.zeros((frames, len(EXPRESSION_NAMES)))
        index = {name: k for k, name in enumerate(EXPRESSION_NAMES)}
        expression[:, index["jaw_open"]] = jaw / math.radians(12.0) * 0.8
        expression[:, index["blink_left"]] = expression[:, index["blink_right"]] = 2.5 * blink
        smile = np.clip(_smooth_noise(rng, frames, fps, 0.7), 0, None)
        expression[:, index["smile"]] = 0.6 * smile
    else:
        expression = np.zeros((frames, 2))
        expression[:, 0] = 0.8 * np.tanh(0.6 * _smooth_noise(rng, frames, fps, 0.5))
        expression[:, 1] = 0.8 * np.tanh(0.6 * _smooth_noise(rng, frames, fps, 0.9))
    return FlameSequence(
        expression.astype(np.float32),
        pose.reshape(frames, 15).astype(np.float32),
        fps=fps,
        name=f"sample_{head}",
    )


def _bundle_head(bundle: str | Path) -> str:
    """``"standin"`` for a bundle made without a FLAME file, else ``"flame"``."""
    from diffhead_formats.layout import bundle_meta

    meta = bundle_meta(bundle) or {}
    inputs = (meta.get("config") or {}).get("inputs") or {}
    return "standin" if inputs.get("flame") is None else "flame"


def resolve_sequence(value: str | None, source: str | Path | None = None) -> str | None:
    """``--sequence``'s value as a file path: :data:`SAMPLE` becomes the shipped clip for the
    head of ``source`` (a bundle folder; anything else, a GLB, takes FLAME's pose-led clip)."""
    if value != SAMPLE:
        return value
    head = _bundle_head(source) if source is not None and Path(source).is_dir() else "flame"
    return str(sample_clip_path(head))


def main_sample_clip(args) -> int:
    """``diffhead sample-clip``: write the sample clip (atomically)."""
    from diffhead_formats.sequence import write_sequence

    sequence = make_sample_clip(args.head, args.seconds, args.fps, args.seed)
    out = write_sequence(args.out, sequence)
    print(
        f"wrote {out}: {len(sequence)} frames at {sequence.fps:g} fps, "
        f"{sequence.expression.shape[1]} expression components ({args.head})"
    )
    return 0

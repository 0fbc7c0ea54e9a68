"""`diffhead track`: a real face (scikit-image's astronaut photograph), a sequence made from it
by in-plane rotations, shifts and scales, a known-answer video of the stand-in painted from its
embedding, and the inputs it must refuse. The detector is MediaPipe's face mesh in its own
environment (``diffhead landmarks --install-detector``, which CI runs); without it these skip,
but the refusals that need no detector do not."""

from __future__ import annotations

import struct
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest

from diffhead_formats.bundle import axis_angle_to_matrix
from diffhead_formats.protocol import EXIT_USAGE
from diffhead_formats.sequence import load_sequence
from optimizer.cli import main

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def detector_ready(face_mesh):
    return face_mesh


def test_the_astronaut_is_tracked_to_within_a_few_pixels(detector_ready, astronaut, tmp_path):
    """One real photograph: the fitted stand-in's landmarks reproject within 2.5 px of the
    detected ones on average over the fitted points (measured 2026-12-25: 1.59 px at 512 px)."""
    out = tmp_path / "astronaut.npz"
    assert main(["track", str(astronaut), "--out", str(out)]) == 0
    data = np.load(out)
    assert data["expression"].shape[0] == 1 and data["pose"].shape == (1, 15)
    assert bool(data["tracked"][0]) and float(data["error_px"][0]) < 2.5
    sequence = load_sequence(out)
    assert sequence.fps is None and len(sequence.pose) == 1


def test_the_neck_follows_the_astronaut_turned_in_the_image_plane(
    detector_ready, astronaut, tmp_path
):
    """Frames made from the photograph by rotations about the face (with shifts and a scale):
    the tracked neck's roll relative to the first frame follows the rotation applied, within
    1.5 degrees (measured 2026-12-25: within 0.3), and a smaller face is farther away (1.68 m
    against 1.45 m for 0.85 of the size)."""
    from PIL import Image

    image = Image.open(astronaut).convert("RGB")
    W, H = image.size
    applied = [
        (0.0, 0, 0, 1.0),
        (-15.0, 0, 0, 1.0),
        (7.5, -10, 5, 1.0),
        (15.0, 0, -5, 1.0),
        (0.0, 0, 0, 0.85),
    ]
    frames = tmp_path / "frames"
    frames.mkdir()
    for k, (angle, dx, dy, scale) in enumerate(applied):
        turned = image.rotate(
            angle, resample=Image.BILINEAR, center=(W / 2, H * 0.3), translate=(dx, dy)
        )
        if scale != 1.0:
            small = turned.resize((int(W * scale), int(H * scale)), Image.BILINEAR)
            turned = Image.new("RGB", (W, H))
            turned.paste(small, ((W - small.width) // 2, (H - small.height) // 2))
        turned.save(frames / f"frame_{k:03d}.png")
    out = tmp_path / "turned.npz"
    assert main(["track", str(frames), "--out", str(out), "--fps", "5"]) == 0
    data = np.load(out)
    neck = axis_angle_to_matrix(data["pose"].reshape(-1, 5, 3)[:, 1].astype(np.float64))
    for k, (angle, *_) in enumerate(applied):
        relative = neck[k] @ neck[0].T
        roll = np.degrees(np.arctan2(relative[1, 0], relative[0, 0]))
        assert abs(roll - angle) < 1.5, (k, roll, angle)
    depth = -data["translation"][:, 2]
    assert depth[4] > depth[0] * 1.1  # 0.85 of the size: about 1 / 0.85 as far
    assert load_sequence(out).fps == 5.0


def test_a_known_answer_video_of_the_painted_stand_in(detector_ready, tmp_path):
    """The stand-in rendered painted from its own embedding under known neck turns and nods,
    jaw, gaze and expressions (tests/tools/track_known_answer.py's motion), 8 frames, tracked:
    the neck within 8 degrees on average and its turn (yaw) within 4, the head's depth within
    5 cm, the reprojection within 6 px (measured 2026-12-25 on these 8 frames: the neck 6.3
    degrees off on average, 4.5 to 13.1, most of it a nod the fit underestimates; the yaw 2.4;
    depth 0.670 to 0.742 m for 0.700; 3.6 px). The stand-in's
    jaw moves only its chin, which the detector draws on the face oval the fit leaves out, so the
    jaw is not asked for here (docs/tracking.md)."""
    sys.path.insert(0, str(REPO / "tests" / "tools"))
    from track_known_answer import angle_degrees, known_motion, render_frames

    from optimizer.tracking.run import head_and_embedding

    arrays, embedding, _ = head_and_embedding(None, None, detector_ready, say=lambda line: None)
    expression, pose = known_motion(8, arrays.exprdirs.shape[2])
    render_frames(arrays, embedding, expression, pose, tmp_path / "frames")
    out = tmp_path / "known.npz"
    assert (
        main(
            [
                "track",
                str(tmp_path / "frames"),
                "--out",
                str(out),
                "--fps",
                "25",
                "--expression",
                "10",
            ]
        )
        == 0
    )
    data = np.load(out)
    fitted = data["pose"].reshape(-1, 5, 3).astype(np.float64)
    neck = angle_degrees(fitted[:, 1], pose[:, 1])
    yaw = np.abs(np.degrees(fitted[:, 1, 1] - pose[:, 1, 1]))
    print(f"neck {neck.mean():.1f} deg (yaw {yaw.mean():.1f}), depth {-data['translation'][:, 2]}")
    assert neck.mean() < 8.0 and yaw.mean() < 4.0
    assert np.abs(-data["translation"][:, 2] - 0.7).max() < 0.05
    assert np.nanmean(data["error_px"]) < 6.0


def _video(path: Path, frames: list[np.ndarray], fps: int = 10) -> Path:
    import imageio_ffmpeg

    height, width = frames[0].shape[:2]
    writer = imageio_ffmpeg.write_frames(str(path), (width, height), fps=fps, macro_block_size=1)
    writer.send(None)
    for frame in frames:
        writer.send(np.ascontiguousarray(frame))
    writer.close()
    return path


def test_a_video_without_a_face_is_refused_and_writes_nothing(detector_ready, tmp_path, capsys):
    video = _video(tmp_path / "wall.mp4", [np.full((64, 96, 3), 128, np.uint8)] * 5)
    out = tmp_path / "wall.npz"
    assert main(["track", str(video), "--out", str(out)]) == EXIT_USAGE
    assert "found no face in any of its 5 frames" in capsys.readouterr().err
    assert not out.exists() and not list(tmp_path.glob(".*partial*"))


def test_a_missing_detector_names_its_install_command(tmp_path, capsys):
    image = tmp_path / "face.png"
    from PIL import Image

    Image.new("RGB", (32, 32)).save(image)
    status = main(
        [
            "track",
            str(image),
            "--out",
            str(tmp_path / "x.npz"),
            "--detector-python",
            str(tmp_path / "nope"),
        ]
    )
    err = capsys.readouterr().err
    assert status == EXIT_USAGE and "diffhead landmarks --install-detector" in err
    assert not (tmp_path / "x.npz").exists()


def _png_header(width: int, height: int) -> bytes:
    """A PNG whose header declares ``width x height`` (and holds one empty row)."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (
            struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
        )

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(b"\x00"))
        + chunk(b"IEND", b"")
    )


@pytest.mark.parametrize(
    "case, expected",
    [
        ("not_a_video", "not a video ffmpeg can read"),
        ("empty_folder", "no images"),
        ("huge_image", "at most 8192 a side"),
        ("missing", "no such file or folder"),
        ("not_npz", "a sequence is an .npz file"),
    ],
)
def test_bad_inputs_get_one_line_and_no_output(case, expected, tmp_path, capsys):
    out = tmp_path / "out.npz"
    if case == "not_a_video":
        source = tmp_path / "clip.mp4"
        source.write_text("this is not a video\n")
    elif case == "empty_folder":
        source = tmp_path / "frames"
        source.mkdir()
    elif case == "huge_image":
        source = tmp_path / "huge.png"
        source.write_bytes(_png_header(100_000, 100_000))
    elif case == "missing":
        source = tmp_path / "nowhere.mp4"
    else:
        source = tmp_path / "face.png"
        from PIL import Image

        Image.new("RGB", (32, 32)).save(source)
        out = tmp_path / "out.txt"
    args = ["track", str(source), "--out", str(out), "--detector-python", str(tmp_path / "nope")]
    assert main(args) == EXIT_USAGE
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and expected in err[0], err
    assert not out.exists()

import os

import numpy as np
import pytest
from PIL import Image

from optimizer.cli import main


def _read_mp4(path):
    import imageio_ffmpeg

    reader = imageio_ffmpeg.read_frames(str(path))
    meta = reader.__next__()
    w, h = meta["size"]
    frames = [np.frombuffer(f, np.uint8).reshape(h, w, 3) for f in reader]
    return meta, frames


def test_turntable_video_with_geometry_and_png_frames(smoke_bundle, tmp_path):
    out = tmp_path / "turn.mp4"
    assert (
        main(
            [
                "render",
                str(smoke_bundle),
                "--turntable",
                "--frames",
                "6",
                "--size",
                "64",
                "--geometry",
                "--png-dir",
                str(tmp_path / "png"),
                "--out",
                str(out),
                "--device",
                "cpu",
            ]
        )
        == 0
    )
    meta, frames = _read_mp4(out)
    assert len(frames) == 6 and meta["size"] == (128, 64) and abs(meta["fps"] - 25) < 1e-6
    pngs = sorted((tmp_path / "png").glob("frame_*.png"))
    assert [p.name for p in pngs] == [f"frame_{i:04d}.png" for i in range(6)]
    for png, frame in zip(pngs, frames):  # H.264 is lossy; the frames are the same pictures
        assert np.abs(np.asarray(Image.open(png), np.float64) - frame).mean() < 6
    first = np.asarray(Image.open(pngs[0]), np.float64)
    left, right = first[:, :64], first[:, 64:]
    assert (
        right.std(axis=2).max() < 1.0 and left.std(axis=2).max() > 5
    )  # grey mesh | coloured texture
    assert np.abs(np.asarray(Image.open(pngs[3]), np.float64) - first).mean() > 5  # the head turned
    assert not list(tmp_path.glob(".*partial*"))
    # the video's mode is what any other output gets under the umask (issue 28 #4: mkstemp's 0600 survived)
    umask = os.umask(0)
    os.umask(umask)
    assert out.stat().st_mode & 0o777 == 0o666 & ~umask == pngs[0].stat().st_mode & 0o777


def test_sequence_video_takes_the_sequences_frame_rate(smoke_bundle, tmp_path):
    T = 5
    expression = np.zeros((T, 10), np.float32)
    expression[:, 0] = np.linspace(-2, 2, T)
    pose = np.zeros((T, 15), np.float32)
    pose[:, 6] = np.linspace(0, 0.4, T)  # the jaw opens
    np.savez(tmp_path / "talk.npz", expression=expression, pose=pose, fps=np.float32(30))
    out = tmp_path / "talk.mp4"
    assert (
        main(
            [
                "render",
                str(smoke_bundle),
                "--sequence",
                str(tmp_path / "talk.npz"),
                "--size",
                "128",
                "--geometry",
                "--png-dir",
                str(tmp_path / "png"),
                "--out",
                str(out),
                "--device",
                "cpu",
            ]
        )
        == 0
    )
    meta, frames = _read_mp4(out)
    assert len(frames) == T and abs(meta["fps"] - 30) < 1e-6
    first, last = (
        np.asarray(Image.open(tmp_path / "png" / f"frame_{i:04d}.png"), np.float64)
        for i in (0, T - 1)
    )
    changed = (np.abs(last - first) > 20).any(axis=2)
    print("pixels changed by the jaw:", int(changed[:, 128:].sum()))
    assert changed[:, 128:].sum() >= 40  # the jaw opened (the textureless half shows it)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--turntable", "--out", "x.gif"], "name the file .mp4"),
        (["--turntable", "--size", "60", "--out", "x.mp4"], "multiple of 16"),
        (["--sequence", "missing.npz", "--out", "x.mp4"], "no such sequence file"),
    ],
)
def test_render_rejects_bad_input_and_writes_nothing(
    smoke_bundle, tmp_path, monkeypatch, capsys, args, message
):
    monkeypatch.chdir(tmp_path)
    assert main(["render", str(smoke_bundle), "--frames", "2", "--device", "cpu", *args]) == 2
    assert message in capsys.readouterr().err
    assert not [p for p in tmp_path.iterdir() if p.suffix in (".mp4", ".gif")]


def test_decoded_video_goes_through_the_vae(smoke_bundle, offline_models, tmp_path):
    out = tmp_path / "decoded.mp4"
    assert (
        main(
            [
                "render",
                str(smoke_bundle),
                "--turntable",
                "--frames",
                "2",
                "--size",
                "64",
                "--texture",
                "decoded",
                "--model",
                str(offline_models["sd"]),
                "--out",
                str(out),
                "--device",
                "cpu",
            ]
        )
        == 0
    )
    meta, frames = _read_mp4(out)
    assert len(frames) == 2 and meta["size"] == (64, 64)


def test_an_interrupted_render_leaves_neither_video_nor_frames(smoke_bundle, tmp_path):
    from optimizer.video import write_video

    def frames():
        yield np.zeros((64, 64, 3), np.uint8)
        yield np.full((64, 64, 3), 255, np.uint8)
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        write_video(frames(), tmp_path / "cut.mp4", 25, 3, png_dir=tmp_path / "png", progress=False)
    assert list(tmp_path.iterdir()) == []


def _two_frames():
    yield np.zeros((64, 64, 3), np.uint8)
    yield np.full((64, 64, 3), 255, np.uint8)


def _user_folder(tmp):
    (tmp / "x.mp4").mkdir()
    (tmp / "x.mp4" / "clip.mov").write_bytes(b"mine")


RENDER_TARGETS = [  # setup, extra arguments, message; the user's bytes must stay as they were
    (
        lambda tmp: (tmp / "x.mp4").write_bytes(b"my holiday video"),
        [],
        "--out x.mp4: exists and was not written by diffhead",
    ),
    (_user_folder, ["--overwrite"], "--out x.mp4: exists and is not a file"),
    (
        lambda tmp: ((tmp / "png").mkdir(), (tmp / "png" / "notes.txt").write_text("mine")),
        ["--png-dir", "png"],
        "--png-dir png: holds notes.txt, not only frame_NNNN.png files",
    ),
]


@pytest.mark.parametrize(
    "setup, extra, message", RENDER_TARGETS, ids=["foreign-file", "folder", "png-dir"]
)
def test_render_refuses_to_replace_what_it_did_not_write(
    tmp_path, monkeypatch, capsys, setup, extra, message
):
    monkeypatch.chdir(tmp_path)
    setup(tmp_path)
    before = {str(p): p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    # refused before the bundle is even read: the bundle named here does not exist
    assert (
        main(
            ["render", "no-such-bundle", "--turntable", "--out", "x.mp4", "--device", "cpu", *extra]
        )
        == 2
    )
    assert message in capsys.readouterr().err
    assert {str(p): p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()} == before


def test_a_video_of_ours_is_replaced_a_foreign_one_only_with_overwrite(tmp_path):
    from optimizer.outputs import OutputError
    from optimizer.video import VIDEO_TAG, write_video

    out = tmp_path / "v.mp4"
    write_video(_two_frames(), out, 25, 2, png_dir=tmp_path / "png", progress=False)
    assert VIDEO_TAG in out.read_bytes()
    write_video(
        _two_frames(), out, 25, 2, png_dir=tmp_path / "png", progress=False
    )  # ours: replaced
    assert len(_read_mp4(out)[1]) == 2 and sorted(os.listdir(tmp_path)) == ["png", "v.mp4"]
    out.write_bytes(b"somebody's video")
    with pytest.raises(OutputError, match="not written by diffhead"):
        write_video(_two_frames(), out, 25, 2, progress=False)
    assert out.read_bytes() == b"somebody's video"
    write_video(_two_frames(), out, 25, 2, progress=False, overwrite=True)
    assert len(_read_mp4(out)[1]) == 2


def test_sigterm_to_a_render_leaves_no_partial_file(smoke_bundle, tmp_path):
    """Issue 28 #5: a render stopped by SIGTERM (a job system, `kill`) cleans up as Ctrl-C does."""
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "spin.mp4"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "optimizer",
            "render",
            str(smoke_bundle),
            "--out",
            str(out),
            "--turntable",
            "--frames",
            "400",
            "--size",
            "64",
            "--device",
            "cpu",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 120
    while (
        not list(tmp_path.glob(".spin.*.partial.mp4"))
        and time.monotonic() < deadline
        and proc.poll() is None
    ):
        time.sleep(0.05)
    assert list(tmp_path.glob(".spin.*.partial.mp4")), "the render never started writing"
    time.sleep(0.5)  # some frames encoded
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err[-800:]
    assert list(tmp_path.iterdir()) == []


def test_the_demo_turntable_sweeps_what_the_avatar_was_trained_for(smoke_bundle, tmp_path):
    import torch

    from diffhead_formats.bundle import read_bundle
    from optimizer.bundle.renders import BundleViews, View, trained_sweep_views
    from optimizer.demo import write_turntable

    bundle = read_bundle(smoke_bundle)
    E = bundle.num_expression
    front = [v.azimuth for v in trained_sweep_views(120, E, {"azimuth_range": [-30, 30]})]
    assert min(front) == pytest.approx(-30, abs=0.1) and max(front) == pytest.approx(30, abs=0.1)
    assert front[0] == 0.0  # from the front
    full = [v.azimuth for v in trained_sweep_views(120, E, {"azimuth_mode": "full"})]
    assert full[0] == 0.0 and full[-1] == pytest.approx(357.0)
    # the geometry half lit from the camera: the back of the head is as lit as the front
    views_of = BundleViews(bundle, 64, torch.device("cpu"))
    zero = (np.zeros(E), np.zeros((5, 3)))
    back, ahead = View(*zero, 180.0, 0.0), View(*zero, 0.0, 0.0)
    black = torch.zeros(2, 3, 64, 64)

    def lit(images):  # the mean brightness of the head's own pixels (the background is black)
        on = images.amax(1) > 0
        return [float(image.mean(0)[o].mean()) for image, o in zip(images, on)]

    fixed = lit(views_of.geometry([ahead, back], black))
    turning = lit(views_of.geometry([ahead, back], black, light_follows_camera=True))
    assert fixed[1] < 0.8 * fixed[0]  # the shading cue's light is in front: the back is darker
    assert abs(turning[1] - turning[0]) < 0.2 * turning[0], turning
    # the demo's turntable: the front range (the smoke bundle's), about 4.8 s at 25 fps
    meta, frames = _read_mp4(write_turntable(smoke_bundle, tmp_path / "t.mp4", size=64))
    assert len(frames) == 120 and meta["fps"] == 25.0

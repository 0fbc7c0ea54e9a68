"""The sample clip: the shipped files are the command's output, small, a few seconds long, and
they move what they say (syllables of the jaw, blinks on the stand-in, saccades of the eyes);
``--sequence sample`` picks the clip of the avatar's head."""

from __future__ import annotations

import math

import numpy as np
import pytest

from diffhead_formats.sequence import load_sequence
from optimizer.cli import main
from optimizer.clips import HEADS, make_sample_clip, resolve_sequence, sample_clip_path


@pytest.mark.parametrize("head", HEADS)
def test_the_shipped_clip_is_the_commands_output(head, tmp_path):
    out = tmp_path / f"{head}.npz"
    assert main(["sample-clip", "--head", head, "--out", str(out)]) == 0
    made, shipped = load_sequence(out), load_sequence(sample_clip_path(head))
    assert np.array_equal(made.expression, shipped.expression)
    assert np.array_equal(made.pose, shipped.pose) and made.fps == shipped.fps == 25.0
    assert sample_clip_path(head).stat().st_size < 200_000
    assert len(shipped) / shipped.fps >= 4.0


def test_the_clip_talks_blinks_and_looks_about():
    from optimizer.head.standin import EXPRESSION_NAMES, build_standin_head

    clip = make_sample_clip("standin")
    pose = clip.pose.reshape(-1, 5, 3)
    jaw = np.degrees(pose[:, 2, 0])
    # syllables: the jaw opens past 3 degrees and closes again, several times a second of speech
    opened = np.flatnonzero((jaw[1:] > 3.0) & (jaw[:-1] <= 3.0))
    assert len(opened) >= 8 and jaw.max() <= 12.5 and jaw.min() >= 0.0
    # the eyes look about together, by saccades of a frame
    assert np.array_equal(pose[:, 3], pose[:, 4])
    jumps = np.abs(np.diff(pose[:, 3, :2], axis=0)).max(1)
    assert (jumps > math.radians(1.0)).sum() >= 3 and np.degrees(np.abs(pose[:, 3])).max() <= 6.01
    # blinks: both eyelids together, to 2.5 units, which on the stand-in lowers them by 10 mm
    left, right = EXPRESSION_NAMES.index("blink_left"), EXPRESSION_NAMES.index("blink_right")
    assert np.array_equal(clip.expression[:, left], clip.expression[:, right])
    peaks = np.flatnonzero(
        (clip.expression[1:-1, left] > 2.0)
        & (clip.expression[1:-1, left] >= clip.expression[:-2, left])
        & (clip.expression[1:-1, left] > clip.expression[2:, left])
    )
    assert len(peaks) >= 2
    shapedirs = build_standin_head()["shapedirs"]
    lid = (
        np.abs(shapedirs[:, 1, -len(EXPRESSION_NAMES) + left]).max()
        * clip.expression[:, left].max()
    )
    assert lid > 0.009, lid


def test_sample_names_the_clip_of_the_avatars_head(smoke_bundle, tmp_path):
    assert resolve_sequence("sample", smoke_bundle) == str(sample_clip_path("standin"))
    assert resolve_sequence("sample", tmp_path / "head.glb") == str(sample_clip_path("flame"))
    assert resolve_sequence("my.npz", smoke_bundle) == "my.npz" and resolve_sequence(None) is None


def test_bad_clip_settings_are_refused(tmp_path, capsys):
    assert main(["sample-clip", "--out", str(tmp_path / "x.npz"), "--seconds", "0.1"]) == 2
    assert "seconds must lie in [0.5, 600]" in capsys.readouterr().err
    assert not (tmp_path / "x.npz").exists()

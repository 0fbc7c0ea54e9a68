"""``diffhead landmarks embed``: MediaPipe's landmarks back-projected onto the mesh from several
views, checked in views it was not built from and against RingNet's independent embedding."""

import numpy as np
import pytest
import torch

from optimizer.landmarks.embed import (
    GROUPS,
    EmbedConfig,
    back_project,
    build_embedding,
    combine,
    embed_head,
    points_of,
    read_ringnet_embedding,
    reprojection,
    ringnet_distances,
    shaded_views,
)
from optimizer.render.rasterize import project

from ..conftest import RINGNET_STATIC

#: the issue's views: front, +-15 and +-30 degrees
BUILD_VIEWS = ((0.0, 0.0), (15.0, 0.0), (-15.0, 0.0), (30.0, 0.0), (-30.0, 0.0))


def test_back_projection_returns_the_surface_point_under_the_pixel(flame_partial_arrays):
    """Project known surface points (centroids of triangles that the rasteriser shows at the
    centroid's own pixel) and back-project their pixels: the same points and triangles."""
    a = flame_partial_arrays
    images, fragments, cameras = shaded_views(a.v_template, a.faces, [(20.0, 5.0)], size=256)
    face_id = fragments.face_id[0].numpy()
    seen = np.unique(face_id[face_id >= 0])
    centroids = a.v_template[a.faces[seen]].mean(1)
    screen = (
        project(torch.as_tensor(centroids, dtype=torch.float32)[None], cameras[0], 256, 256)[0][0]
        .double()
        .numpy()
    )
    col, row = np.round(screen).astype(int).T
    shown = (
        face_id[row.clip(0, 255), col.clip(0, 255)] == seen
    )  # not behind another triangle at that pixel
    chosen = np.random.default_rng(0).choice(np.flatnonzero(shown), 200, replace=False)
    face, bary, points = back_project(screen[chosen], face_id, cameras[0], a.v_template, a.faces)
    assert (face >= 0).all()
    assert np.abs(points - centroids[chosen]).max() < 1e-5
    assert (
        face == seen[chosen]
    ).mean() > 0.95  # the rest: a neighbour sharing the point's edge or corner
    assert np.allclose(points_of(face, bary, a.v_template, a.faces), points, atol=1e-6)


def test_combine_leaves_out_the_view_that_disagrees():
    points = np.zeros((5, 2, 3))
    points[:, 0, 0] = [0.0, 0.001, -0.001, 0.0005, 0.05]  # the fifth view 5 cm off
    points[:, 1, 1] = [0.0, 0.002, 0.001, -0.001, 0.0]
    valid = np.ones((5, 2), bool)
    valid[1, 1] = False
    mean, agreeing, spread = combine(points, valid, inlier=0.004)
    assert agreeing[:, 0].tolist() == [True, True, True, True, False]
    assert agreeing[:, 1].tolist() == [True, False, True, True, True]
    assert mean[0, 0] == pytest.approx(0.000125) and mean[1, 1] == pytest.approx(0.0)
    assert spread[0] < 0.001


@pytest.fixture(scope="module")
def flame_embedding(face_mesh, flame_partial_arrays):
    a = flame_partial_arrays
    return build_embedding(a.v_template, a.faces, face_mesh, EmbedConfig(views=BUILD_VIEWS))


def test_the_embedding_reprojects_into_a_view_it_was_not_built_from(
    face_mesh, flame_partial_arrays, flame_embedding
):
    """Built from 0, +-15 and +-30 degrees, scored at +20: the inner face (eyes, brows, nose,
    lips) within 4 px mean and the whole mesh within 4 px mean at 512 px. 4 px is 3 % of the
    render's outer-eye-corner distance (about 123 px), inside the 5 % of the inter-ocular distance
    below which a face-alignment benchmark counts a landmark as found; measured 2026-12-21: eyes
    1.1, brows 1.7, nose 2.3, lips 2.0, all 1.6 px. The face oval is reported, not bounded: the
    detector draws it on whatever outline the view shows, which moves over the cheek with the view."""
    a = flame_partial_arrays
    embedding, built = flame_embedding
    assert built["face_found"] == [True] * len(BUILD_VIEWS)
    assert (
        len(embedding.mediapipe) > 400
    )  # measured: 437 of 468 (the rest: oval points the views disagree on)
    view = reprojection(embedding, a.v_template, a.faces, face_mesh, [(20.0, 0.0)])["views"][0]
    print({name: round(g["mean"], 2) for name, g in view["groups"].items()})
    for group in ("eyes", "brows", "nose", "lips", "all"):
        assert view["groups"][group]["mean"] <= 4.0, group
        assert view["groups"][group]["landmarks"] >= 0.8 * len(GROUPS.get(group, range(440)))


def test_the_embedding_is_where_ringnets_is(face_mesh, flame_partial_arrays, flame_embedding):
    """RingNet's static FLAME embedding of the iBUG points is an independent reference (made by
    hand on FLAME's mesh, not by this detector): at the 12 points both schemes name, within 5 mm
    each and 3 mm on average (measured 2026-12-21: 0.8 to 3.0 mm, mean 1.7 mm)."""
    a = flame_partial_arrays
    if not RINGNET_STATIC.is_file():
        pytest.skip(f"reference data not available: {RINGNET_STATIC}")
    face, bary = read_ringnet_embedding(RINGNET_STATIC, len(a.faces))
    distances = ringnet_distances(flame_embedding[0], a.v_template, a.faces, face, bary)
    print(distances)
    assert None not in distances.values()
    assert max(distances.values()) <= 5.0 and np.mean(list(distances.values())) <= 3.0


def test_the_embedding_is_where_the_flame_sites_is(
    flame_partial, flame_partial_arrays, flame_embedding
):
    """The FLAME site's own MediaPipe embedding (105 points, in the real extract) was made by hand
    for FLAME: ours within 4 mm on average and 10 mm at most of it (measured 2026-12-21 from the 5
    views: mean 2.8 mm; brows 5.6 mm mean, the largest: on a bald textureless head the detector
    places the brows by the brow ridge alone)."""
    from optimizer.landmarks.embed import embedding_distances

    a = flame_partial_arrays
    distances = embedding_distances(
        flame_embedding[0],
        a.v_template,
        a.faces,
        flame_partial["lmk_face_idx"],
        flame_partial["lmk_b_coords"],
        flame_partial["landmark_indices"],
    )
    print({name: g and round(g["mean"], 2) for name, g in distances.items()})
    assert distances["all"]["landmarks"] >= 100
    assert distances["all"]["mean"] <= 4.0 and distances["all"]["max"] <= 10.0


def test_embed_head_writes_what_landmarks_reads(face_mesh, standin_path, tmp_path):
    """On the stand-in head (the built-in default): the .npz loads through ``--landmarks``' reader
    and its points lie on the stand-in's surface."""
    from optimizer.head.flame_file import read_head_file
    from optimizer.landmarks import load_landmark_embedding
    from optimizer.landmarks.embed import write_embedding

    arrays = read_head_file(standin_path)
    embedding, report = embed_head(
        arrays.v_template, arrays.faces, face_mesh, held_out=((20.0, 0.0),)
    )
    path = write_embedding(tmp_path / "emb.npz", embedding)
    loaded = load_landmark_embedding(path, arrays.faces)
    assert len(loaded) == len(embedding.mediapipe) > 300
    assert set(loaded.mediapipe.tolist()) <= set(range(468))
    assert report["held_out"]["views"][0]["found"]
    with np.load(path) as z:
        assert z["views_seen"].min() >= 2


def test_the_command_embeds_the_standin_and_reports(face_mesh, tmp_path, capsys):
    """``diffhead landmarks embed`` with its defaults (the stand-in head): the .npz, the report
    and the picture, and the held-out figures printed."""
    import json

    from PIL import Image

    from optimizer.cli import main

    out, report, png = tmp_path / "emb.npz", tmp_path / "report.json", tmp_path / "landmarks.png"
    assert (
        main(
            [
                "landmarks",
                "embed",
                "--out",
                str(out),
                "--json",
                str(report),
                "--picture",
                str(png),
                "--held-out",
                "20,0",
            ]
        )
        == 0
    )
    printed = capsys.readouterr().out
    assert "held-out view [20.0, 0.0], px: eyes" in printed and f"wrote {out}" in printed
    data = json.loads(report.read_text())
    assert data["head"] == "stand-in" and data["built"]["face_found"] == [True] * 7
    assert Image.open(png).size == (3 * 512, 512)
    with np.load(out) as z:
        assert len(z["landmark_indices"]) == data["built"]["landmarks"]


def test_the_command_without_a_subcommand_says_what_to_run(capsys):
    from optimizer.cli import main

    assert main(["landmarks"]) != 0
    assert "--install-detector" in capsys.readouterr().err


def test_a_held_out_view_that_is_not_two_numbers_is_named(capsys):
    from optimizer.cli import main

    assert main(["landmarks", "embed", "--out", "x.npz", "--held-out", "20"]) != 0
    assert (
        "--held-out takes AZIMUTH,ELEVATION in degrees (e.g. 20,0), got '20'"
        in capsys.readouterr().err
    )


def test_embed_into_a_bundle_writes_its_avatar_json_and_keeps_an_existing_one(face_mesh, tmp_path):
    """`diffhead landmarks embed --bundle DIR`: the embedding on the bundle's own neutral head
    goes into its avatar.json (read back by the bundle reader, on its vertices); a second run
    is refused without --overwrite and leaves the file as it was."""
    from diffhead_formats.bundle import read_bundle
    from optimizer.cli import main
    from optimizer.head.standin import standin_head_arrays
    from tests.blender_addon.engine_reference import write_head_arrays_bundle

    folder = write_head_arrays_bundle(standin_head_arrays(0), tmp_path / "bundle")
    assert "landmarks" not in read_bundle(folder).meta
    assert main(["landmarks", "embed", "--bundle", str(folder)]) == 0
    bundle = read_bundle(folder)
    landmarks = bundle.meta["landmarks"]
    assert len(landmarks["mediapipe"]) > 400
    assert max(max(row) for row in landmarks["vertices"]) < len(bundle.rig["v_template"])
    before = (folder / "avatar.json").read_bytes()
    assert main(["landmarks", "embed", "--bundle", str(folder)]) == 1
    assert (folder / "avatar.json").read_bytes() == before


def test_a_painted_face_shows_the_detector_where_the_embedding_puts_the_mouth(
    face_mesh, flame_partial_arrays, flame_partial_embedding
):
    """optimizer/landmarks/painted.py: the real FLAME mesh painted from the FLAME site's
    embedding is a face to the detector, its detected mouth corners lie within 6 px of the
    embedding's own corners projected (512 px, frontal), and opening the mouth by moving the
    lower lip's vertices down 6 mm widens the detected lip gap by more than 3 mm (measured
    2026-12-25: the corners 1.6 and 2.2 px off, the gap 7.9 mm wider)."""
    from optimizer.landmarks.painted import paint_face, painted_views

    a, e = flame_partial_arrays, flame_partial_embedding
    albedo = paint_face(a.v_template, e, a.regions)
    neutral = face_mesh(painted_views(a.v_template, a.faces, albedo, [(0.0, 0.0)])[0])
    assert neutral is not None
    points = np.einsum("lkc,lk->lc", a.v_template[e.vertices], e.barycentric)
    size, d = 512, np.tan(np.radians(15.0))
    for m in (61, 291):
        p = points[list(e.mediapipe).index(m)]
        depth = 0.7 - p[2]
        pixel = np.array([(p[0] / (depth * d) + 1) * size / 2, (1 - p[1] / (depth * d)) * size / 2])
        print(f"mouth corner {m}: {np.linalg.norm(neutral[m] - pixel + 0.5):.1f} px")
        assert np.linalg.norm(neutral[m] - pixel + 0.5) < 6.0
    lower_lip = points[list(e.mediapipe).index(14)]
    v = a.v_template.copy()
    near = (
        (np.abs(v[:, 0]) < 0.02)
        & (v[:, 1] < lower_lip[1] + 0.001)
        & (v[:, 1] > lower_lip[1] - 0.03)
    )
    near &= v[:, 2] > lower_lip[2] - 0.02
    v[near, 1] -= 0.006
    opened = face_mesh(painted_views(v, a.faces, albedo, [(0.0, 0.0)])[0])
    assert opened is not None
    gap = lambda q: (q[14, 1] - q[13, 1]) * 2 * 0.61 * d / size * 1000  # noqa: E731 (mm)
    print(f"lip gap {gap(opened) - gap(neutral):+.1f} mm")
    assert gap(opened) - gap(neutral) > 3.0

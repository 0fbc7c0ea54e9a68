"""The landmark-alignment figure of ``diffhead evaluate``: the rig's projected landmarks against a
detector's, in pixels; measured with MediaPipe's real face mesh on a bundle without an embedding of
its own; "not measured" with the reason where there is no detector."""

import json
import shutil

import numpy as np
import pytest

from optimizer.evaluate.landmarks import alignment_px, face_mesh_detector
from optimizer.evaluate.run import EvaluateConfig, evaluate, markdown_table


def test_alignment_is_the_mean_distance_over_the_landmarks_both_have():
    projected = np.array([[10.0, 10.0], [20.0, 20.0], [30.0, 30.0]])
    detected = np.zeros((478, 2))
    detected[5], detected[7], detected[470] = [13.0, 14.0], [20.0, 20.0], [0.0, 0.0]
    visible = np.array([True, True, False])
    assert alignment_px(projected, visible, np.array([5, 7, 470]), detected) == pytest.approx(
        2.5
    )  # (5 + 0) / 2
    assert np.isnan(alignment_px(projected, ~visible & False, np.array([5, 7, 470]), detected))


@pytest.fixture()
def landmark_bundle(smoke_bundle, tmp_path):
    """The smoke bundle with a landmark embedding in its metadata: 40 face-front triangles of its
    own mesh standing for MediaPipe points 0..39 (what the evaluation reads is the embedding,
    whatever mesh it is on)."""
    folder = tmp_path / "with_landmarks"
    shutil.copytree(smoke_bundle, folder)
    meta = json.loads((folder / "avatar.json").read_text())
    rig = np.load(folder / "avatar.npz")
    v, f = rig["v_template"], rig["f"]
    front = f[np.argsort(-v[f].mean(1)[:, 2])[:40]]  # the 40 faces furthest forward
    meta["landmarks"] = {
        "mediapipe": list(range(40)),
        "vertices": front.tolist(),
        "barycentric": [[1 / 3] * 3] * 40,
    }
    (folder / "avatar.json").write_text(json.dumps(meta))
    return folder


def _project(points, views_of, views, size):
    """A pinhole projection written out in numpy from the cameras' matrices (not the renderer's code)."""
    camera = views_of.renderer.camera([v.azimuth for v in views], [v.elevation for v in views])
    M = (camera.projection @ camera.view).numpy()
    h = np.concatenate([points, np.ones(points.shape[:2] + (1,))], -1) @ M.transpose(0, 2, 1)
    ndc = h[..., :2] / h[..., 3:]
    return np.stack([(ndc[..., 0] + 1) * size / 2 - 0.5, (1 - ndc[..., 1]) * size / 2 - 0.5], -1)


def test_evaluate_reports_the_distance_to_a_detectors_landmarks(landmark_bundle, offline_models):
    """A detector that finds every landmark 3 px right and 4 px down of the rig's: 5 px."""
    import torch

    from diffhead_formats.bundle import read_bundle
    from optimizer.bundle.renders import BundleViews
    from optimizer.evaluate.landmarks import embedding_of
    from optimizer.evaluate.run import sample_views
    from optimizer.landmarks import landmark_points

    config = EvaluateConfig(
        clip_models=[str(offline_models["clip"])], renders=4, size=96, texture="baked"
    )
    bundle = read_bundle(landmark_bundle)
    views = sample_views(
        bundle.num_expression,
        config.renders,
        torch.Generator().manual_seed(config.seed),
        config.azimuth_range,
    )
    views_of = BundleViews(bundle, config.size)
    points = landmark_points(views_of.vertices(views), embedding_of(bundle.meta)).numpy()
    expected = _project(points, views_of, views, config.size)
    calls = []

    def detector():
        def detect(image):
            k = len(calls)
            calls.append(image.shape)
            found = np.zeros((478, 2))
            found[:40] = expected[k] + [3.0, 4.0]
            return None if k == 3 else found  # the last render: no face found

        return detect, "a test detector"

    report = evaluate([landmark_bundle], config, detector=detector, progress=False)
    a = report["rows"][0]["landmark_alignment"]
    assert calls == [(96, 96, 3)] * 4
    assert a["detected"] == 3 and a["renders"] == 4
    assert a["px"] == pytest.approx(5.0, abs=0.02)
    assert "Landmark alignment of a zombie: 5.0 px" in markdown_table(report)


def test_without_a_detector_it_is_not_measured(
    smoke_bundle, landmark_bundle, offline_models, tmp_path, monkeypatch
):
    config = EvaluateConfig(
        clip_models=[str(offline_models["clip"])], renders=2, size=64, texture="baked"
    )
    none = lambda: (None, "not measured: no landmark detector (test)")  # noqa: E731
    report = evaluate([smoke_bundle, landmark_bundle], config, detector=none, progress=False)
    for row in report["rows"]:
        assert row["landmark_alignment"] == {
            "px": None,
            "note": "not measured: no landmark detector (test)",
        }
    monkeypatch.setenv("DIFFHEAD_DETECTOR_PYTHON", str(tmp_path / "none"))
    detect, note = face_mesh_detector()  # not installed: the note says how to install it
    assert detect is None and "diffhead landmarks --install-detector" in note


@pytest.fixture()
def painted_bundle(tiny_guidance, tmp_path):
    """A bundle of the stand-in head at its initial shape (the smoke bundle's random identity is
    too far from a face for the detector) with a face painted on its texture: the miniature world's procedural skin
    (darker brows and lips, white eyes with dark irises, placed by the eye frame on the bundle's own
    mesh) times the rest normals' front-facing shading, so a Color render shows the shape's features
    where the shape has them."""
    from types import SimpleNamespace

    from PIL import Image

    from diffhead_formats.bundle import read_bundle
    from optimizer.head.regions import derive_regions
    from optimizer.toy_world.world_texture import skin_texture, uv_surface
    from optimizer.train.loop import Trainer
    from tests.train.helpers import smoke_config

    folder = Trainer(
        smoke_config(tmp_path), tmp_path / "painted", guidance=tiny_guidance
    ).write_bundle()
    b = read_bundle(folder)
    v, f = b.rig["v_template"], b.rig["f"]
    mesh = SimpleNamespace(
        v_template=v,
        faces=f,
        uv_coords=b.rig["vt"],
        uv_faces=b.rig["ft"],
        regions=derive_regions(v, f),
        num_vertices=len(v),
        source=str(folder),
    )
    surface = uv_surface(mesh, Image.open(b.texture_png).size[0])
    albedo = skin_texture(surface, (0.85, 0.65, 0.55), None, np.random.default_rng(0))
    texture = albedo * np.clip(0.25 + 0.75 * surface.normal_z, 0, 1)[None]
    Image.fromarray((texture.transpose(1, 2, 0) * 255 + 0.5).astype(np.uint8)).save(b.texture_png)
    return folder


def test_evaluate_measures_the_alignment_with_the_real_detector(
    face_mesh, painted_bundle, offline_models
):
    """No embedding in the bundle: the detector embeds its landmarks on the bundle's textureless
    geometry, then finds the painted face in every Color render of the paper's protocol (noise
    backgrounds, azimuth in [-30, 30], talking-like expressions) within a few pixels of them."""
    config = EvaluateConfig(
        clip_models=[str(offline_models["clip"])], renders=6, size=224, texture="baked"
    )
    shared = lambda image: face_mesh(image)  # noqa: E731  (evaluate closes what it is given; the session keeps this one)
    report = evaluate(
        [painted_bundle], config, detector=lambda: (shared, "MediaPipe (test)"), progress=False
    )
    a = report["rows"][0]["landmark_alignment"]
    print(a)
    assert a["embedding"] == "landmarks detected on the bundle's own textureless geometry"
    assert a["detected"] >= 5 and a["renders"] == 6
    assert a["px"] is not None and 0 < a["px"] < 12
    assert "Landmark alignment of a zombie" in markdown_table(report)

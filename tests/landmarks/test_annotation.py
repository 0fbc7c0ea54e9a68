"""Landmarks on the real FLAME topology: carried onto the subdivided template, projected with a
camera, checked against the rasteriser (a landmark's pixel shows its own face), and drawn as the
MediaPipe-face ControlNet's annotation."""

import numpy as np
import pytest
import torch

from optimizer.landmarks import (
    CONNECTIONS,
    draw_annotation,
    load_landmark_embedding,
    project_landmarks,
)
from optimizer.landmarks.annotation import COLOURS, PUPIL_COLOURS, segments
from optimizer.landmarks.embedding import (
    LEFT_PUPIL,
    RIGHT_PUPIL,
    landmark_points,
)
from optimizer.render.camera import Camera
from optimizer.render.rasterize import rasterize
from tests.conftest import FLAME_PARTIAL


@pytest.fixture(scope="module")
def template_head(flame_partial_arrays):
    from optimizer.head.mesh import connected_components
    from optimizer.head.model import HeadModel
    from optimizer.head.template import prepare_template

    arrays = flame_partial_arrays
    template = prepare_template(arrays)
    head = HeadModel(template.head)
    embedding = load_landmark_embedding(FLAME_PARTIAL, arrays.faces).retarget(
        arrays.v_template, template.head.v_template
    )
    labels = connected_components(template.head.faces, template.head.num_vertices)
    embedding = embedding.with_pupils(
        template.head.v_template, template.head.regions["eyeballs"], labels
    )
    return template, head, embedding


def test_the_embedding_is_read_and_bad_files_name_what_is_wrong(tmp_path, flame_partial):
    faces = flame_partial["faces"]
    embedding = load_landmark_embedding(FLAME_PARTIAL, faces)
    assert len(embedding) == 105 and embedding.vertices.max() < len(flame_partial["v_template"])
    # the same points as the file's definition on FLAME's own mesh
    v = flame_partial["v_template"].astype(np.float64)
    expected = (
        v[faces[flame_partial["lmk_face_idx"]]] * flame_partial["lmk_b_coords"][..., None]
    ).sum(1)
    got = landmark_points(torch.as_tensor(v)[None], embedding)[0].numpy()
    assert np.abs(got - expected).max() < 1e-12
    np.savez(
        tmp_path / "bad.npz",
        lmk_face_idx=np.array([len(faces)]),
        lmk_b_coords=np.ones((1, 3)) / 3,
        landmark_indices=np.array([0]),
    )
    with pytest.raises(ValueError, match="bad.npz: lmk_face_idx must index the model's 9976 faces"):
        load_landmark_embedding(tmp_path / "bad.npz", faces)
    np.savez(tmp_path / "keys.npz", lmk_face_idx=np.array([0]))
    with pytest.raises(ValueError, match="keys.npz: no 'lmk_b_coords'"):
        load_landmark_embedding(tmp_path / "keys.npz", faces)
    with pytest.raises(ValueError, match="no such landmark embedding"):
        load_landmark_embedding(tmp_path / "none.npz", faces)


def test_landmarks_follow_the_template_and_the_pupils_are_the_eyeballs_fronts(
    template_head, flame_partial_arrays
):
    template, head, embedding = template_head
    arrays = flame_partial_arrays
    rest = landmark_points(torch.as_tensor(template.head.v_template)[None], embedding)[0].numpy()
    original = landmark_points(
        torch.as_tensor(arrays.v_template)[None],
        load_landmark_embedding(FLAME_PARTIAL, arrays.faces),
    )
    assert (
        np.abs(rest[:105] - original[0].numpy()).max() < 1e-9
    )  # the same points on the renumbered mesh
    right, left = rest[-2], rest[-1]
    assert list(embedding.mediapipe[-2:]) == [RIGHT_PUPIL, LEFT_PUPIL] and right[0] < 0 < left[0]
    eye_corner = rest[list(embedding.mediapipe).index(33)]  # MediaPipe's right eye, outer corner
    assert eye_corner[0] < 0 and abs(right[1] - eye_corner[1]) < 0.02


def _frontal(size, azimuth=0.0):
    return Camera.orbit(azimuth, 0.0, radius=0.45, fov=30.0, target=(0.0, -0.01, 0.0))


@pytest.mark.parametrize("azimuth", [0.0, 35.0, -80.0])
def test_a_visible_landmarks_pixel_shows_its_own_triangle(template_head, azimuth):
    """Against the rasteriser: at a visible landmark's pixel the surface it shows is the
    landmark's own place (within 3 mm: a pixel is 0.5 mm here, and the landmark lies on its
    coarse triangle, the surface on the subdivided one); a landmark the head hides is hidden."""
    template, head, embedding = template_head
    size = 512
    rng = np.random.default_rng(int(abs(azimuth)))
    with torch.no_grad():
        expression = torch.as_tensor(
            rng.normal(size=(1, head.num_expression)) * 0.8, dtype=torch.float32
        )
        pose = torch.zeros(1, 15)
        pose[0, 6] = 0.25  # the jaw open
        vertices = head.vertices(None, expression, pose)
        camera = _frontal(size, azimuth)
        fragments = rasterize(vertices, head.faces, camera, size)
        points = landmark_points(vertices, embedding)
        screen, visible = project_landmarks(points, camera, size, fragments)
    # the surface point the rasteriser shows at each visible landmark's pixel
    col, row = screen[0, :, 0].round().long(), screen[0, :, 1].round().long()
    face = fragments.face_id[0, row, col]
    bary = fragments.barycentric[0, row, col]
    surface = (vertices[0][head.faces[face.clamp_min(0)]] * bary[..., None]).sum(1)
    gap = (surface - points[0]).norm(dim=-1)[visible[0]]
    hits = int((gap < 0.003).sum())
    seen = int(visible[0].sum())
    assert seen >= (60 if azimuth == 0.0 else 30)
    assert hits >= 0.9 * seen, (hits, seen)
    if azimuth == -80.0:  # seen from the right: the far (subject's left, +X) eye is hidden
        left_eye = [
            list(embedding.mediapipe).index(m)
            for m in {a for e in CONNECTIONS["left_eye"] for a in e}
        ]
        assert not visible[0, left_eye].any()


def test_the_annotation_draws_each_part_in_its_colour_where_its_landmarks_project(template_head):
    template, head, embedding = template_head
    size = 256
    with torch.no_grad():
        vertices = head.vertices()
        camera = _frontal(size)
        fragments = rasterize(vertices, head.faces, camera, size)
        screen, visible = project_landmarks(
            landmark_points(vertices, embedding), camera, size, fragments
        )
        image = draw_annotation(screen, visible, embedding.mediapipe, size)
    assert image.shape == (1, 3, size, size)
    pixels = (image[0].permute(1, 2, 0).numpy() * 255).round().astype(int).reshape(-1, 3)
    drawn = {tuple(p) for p in pixels} - {(0, 0, 0)}
    expected = {c for part, c in COLOURS.items() if part != "face_oval"} | set(
        PUPIL_COLOURS.values()
    )
    assert drawn == expected  # the oval has no embedded points: not drawn; nothing else is
    pairs, _ = segments(embedding.mediapipe)
    assert len(pairs) == sum(len(v) for k, v in CONNECTIONS.items() if k != "face_oval")
    # the lips' colour lies around the mouth landmarks
    lips = (pixels == COLOURS["lips"]).all(1).reshape(size, size)
    rows, cols = np.nonzero(lips)
    mouth = screen[0, [list(embedding.mediapipe).index(m) for m in (61, 291, 13, 14)]].numpy()
    assert mouth[:, 0].min() - 3 <= cols.min() and cols.max() <= mouth[:, 0].max() + 3
    # hidden landmarks draw nothing
    nothing = draw_annotation(screen, torch.zeros_like(visible), embedding.mediapipe, size)
    assert float(nothing.abs().sum()) == 0.0

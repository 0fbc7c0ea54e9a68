"""MediaPipe's trained face mesh, run in its own environment through a pipe: it finds a real face
(FLAME's neutral head, textureless) where its topology says the features are."""

import numpy as np
import pytest

from optimizer.landmarks.detector import DetectorError, FaceMeshDetector, detector_python
from optimizer.landmarks.embed import shaded_views


def test_a_missing_detector_names_the_command_that_installs_it(tmp_path, monkeypatch):
    monkeypatch.setenv("DIFFHEAD_DETECTOR_PYTHON", str(tmp_path / "no-python"))
    with pytest.raises(DetectorError, match="diffhead landmarks --install-detector"):
        detector_python()
    with pytest.raises(DetectorError, match=str(tmp_path / "no-python")):
        FaceMeshDetector()


@pytest.mark.parametrize("azimuth", [0.0, 30.0, -30.0])
def test_the_detector_finds_flames_face_where_its_features_are(
    face_mesh, flame_partial_arrays, azimuth
):
    """Shaded renders of the real topology at 512 px: 478 points, the eyes' outer corners (33, 263)
    level and above the nose tip (1), the mouth's corners (61, 291) below it, and the subject's
    right eye on the image's left; each point where the mesh is."""
    a = flame_partial_arrays
    images, fragments, _ = shaded_views(a.v_template, a.faces, [(azimuth, 0.0)])
    found = face_mesh(images[0])
    assert found is not None and found.shape == (478, 2)
    right_eye, left_eye, nose, mouth_right, mouth_left = found[[33, 263, 1, 61, 291]]
    assert right_eye[0] < nose[0] < left_eye[0] and mouth_right[0] < mouth_left[0]
    assert abs(right_eye[1] - left_eye[1]) < 8
    assert max(right_eye[1], left_eye[1]) < nose[1] < min(mouth_right[1], mouth_left[1])
    col, row = np.round(found[:468]).astype(int).T
    on_head = fragments.face_id[0].numpy()[row.clip(0, 511), col.clip(0, 511)] >= 0
    assert on_head.mean() > 0.97


def test_a_blank_image_has_no_face_and_the_detector_goes_on(face_mesh):
    assert face_mesh(np.full((128, 128, 3), 255, np.uint8)) is None
    with pytest.raises(ValueError, match="RGB uint8"):
        face_mesh(np.zeros((64, 64), np.float32))
    assert face_mesh(np.zeros((64, 64, 3), np.uint8)) is None  # the child process is still there

"""FLAME -> MediaPipe face landmarks on the avatar's own mesh, and the annotation image that a
MediaPipe-face ControlNet is conditioned on (landmark-locked guidance, beyond the paper).

``embedding``: the landmark embedding (a face and barycentric coordinates per landmark) read
from a FLAME-site file, carried onto the optimiser's template, evaluated on posed vertices.
``annotation``: projecting the landmarks with an iteration's camera, dropping those the depth
buffer hides, and drawing MediaPipe's face-mesh contours in their colours.
"""

from .annotation import (
    COLOURS,
    CONNECTIONS,
    Drawing,
    LandmarkAnnotator,
    draw_annotation,
    project_landmarks,
)
from .embedding import (
    LandmarkEmbedding,
    landmark_points,
    load_landmark_embedding,
    template_embedding,
)

__all__ = [
    "LandmarkEmbedding",
    "load_landmark_embedding",
    "template_embedding",
    "landmark_points",
    "project_landmarks",
    "Drawing",
    "draw_annotation",
    "LandmarkAnnotator",
    "CONNECTIONS",
    "COLOURS",
]

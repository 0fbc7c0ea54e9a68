"""MediaPipe's face mesh by part: its contour tables (``face_mesh_connections.py`` of
MediaPipe, Apache 2.0), and the points of each part. Plain data, shared by the optimiser (the
ControlNet's annotation, the landmark groups) and the add-on (the expression presets)."""

from __future__ import annotations

__all__ = ["CONNECTIONS", "part_points"]


def _chain(*indices: int) -> list[tuple[int, int]]:
    return list(zip(indices[:-1], indices[1:]))


#: MediaPipe face-mesh contours by part, in the annotator's drawing order (later parts on top)
CONNECTIONS: dict[str, list[tuple[int, int]]] = {
    "face_oval": _chain(
        10,
        338,
        297,
        332,
        284,
        251,
        389,
        356,
        454,
        323,
        361,
        288,
        397,
        365,
        379,
        378,
        400,
        377,
        152,
        148,
        176,
        149,
        150,
        136,
        172,
        58,
        132,
        93,
        234,
        127,
        162,
        21,
        54,
        103,
        67,
        109,
        10,
    ),
    "left_eye": _chain(263, 249, 390, 373, 374, 380, 381, 382, 362)
    + _chain(263, 466, 388, 387, 386, 385, 384, 398, 362),
    "left_eyebrow": _chain(276, 283, 282, 295, 285) + _chain(300, 293, 334, 296, 336),
    "right_eye": _chain(33, 7, 163, 144, 145, 153, 154, 155, 133)
    + _chain(33, 246, 161, 160, 159, 158, 157, 173, 133),
    "right_eyebrow": _chain(46, 53, 52, 65, 55) + _chain(70, 63, 105, 66, 107),
    "lips": (
        _chain(61, 146, 91, 181, 84, 17, 314, 405, 321, 375, 291)
        + _chain(61, 185, 40, 39, 37, 0, 267, 269, 270, 409, 291)
        + _chain(78, 95, 88, 178, 87, 14, 317, 402, 318, 324, 308)
        + _chain(78, 191, 80, 81, 82, 13, 312, 311, 310, 415, 308)
    ),
}


def part_points(*parts: str) -> tuple[int, ...]:
    """The sorted face-mesh indices on the contours of ``parts`` (keys of :data:`CONNECTIONS`)."""
    return tuple(sorted({i for part in parts for edge in CONNECTIONS[part] for i in edge}))

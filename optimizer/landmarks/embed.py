"""A MediaPipe landmark embedding for any head mesh, from a real detector (``diffhead landmarks embed``).

The FLAME -> MediaPipe embedding that landmark-locked guidance reads is a download from the FLAME
site. This builds one from the mesh itself, with MediaPipe's trained face mesh
(:mod:`.detector`):

1. :func:`shaded_views`: the neutral head, textureless and Lambert-shaded with the light at the
   camera, over white, from a few views (front, +-15 and +-30 degrees, small elevations);
2. the detector's 468 face-mesh points in each view;
3. :func:`back_project`: each point's camera ray through its pixel, intersected with the mesh's
   triangles under the pixel and its 8 neighbours (the rasteriser's face ids), the front-most hit
   inside its triangle: a point on the surface per view;
4. :func:`combine`: per landmark, the geometric median of the views' surface points, then the
   mean of the views within ``inlier`` of it (a view whose point is off, e.g. an occluded point
   the detector guessed, is left out and not counted as having seen it), snapped to the closest
   surface point (trimesh), which gives the face and barycentric coordinates written.

:func:`reprojection` scores an embedding in views it was not built from: the embedding's points
projected with that view's camera, where the depth buffer shows them, against the detector's
points there, per landmark group (:data:`GROUPS`, MediaPipe's published face-mesh contours).
:func:`ringnet_distances` compares it in 3D with RingNet's static FLAME embedding of the iBUG 68
points, at the points both schemes name with certainty (:data:`RINGNET_PAIRS`).
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np
import torch

from diffhead_formats.face_mesh import part_points

from ..render.camera import Camera
from ..render.rasterize import Fragments
from ..render.renderer import RenderConfig, Renderer
from .annotation import project_landmarks
from .detector import NUM_MESH_LANDMARKS

__all__ = [
    "EmbedConfig",
    "Embedding",
    "GROUPS",
    "RINGNET_PAIRS",
    "shaded_views",
    "back_project",
    "combine",
    "build_embedding",
    "reprojection",
    "ringnet_distances",
    "embedding_distances",
    "write_embedding",
    "points_of",
]


#: MediaPipe's face-mesh points by group: its contour tables (``face_mesh_connections.py``:
#: FACEMESH_LEFT/RIGHT_EYE, _EYEBROW, _LIPS, _FACE_OVAL, and FACEMESH_NOSE's points)
GROUPS: dict[str, tuple[int, ...]] = {
    "eyes": part_points("left_eye", "right_eye"),
    "brows": part_points("left_eyebrow", "right_eyebrow"),
    "nose": (
        1,
        2,
        4,
        5,
        6,
        19,
        45,
        48,
        64,
        94,
        97,
        98,
        115,
        168,
        195,
        197,
        220,
        275,
        278,
        294,
        326,
        327,
        344,
        440,
    ),
    "lips": part_points("lips"),
    "oval": part_points("face_oval"),
}

#: (MediaPipe face-mesh index, iBUG 68 index) of the points both schemes name with certainty:
#: the eyes' outer and inner corners, the nose tip, the base of the nose between the nostrils, the
#: mouth's outer corners and the outer and inner lip midpoints. iBUG's 36/45 are the outer corners
#: of the subject's right/left eye (MediaPipe's 33/263), 39/42 the inner (133/362), 33 the subnasale
#: (2), 48/54 the mouth corners (61/291), 51/57 the outer lips' midpoints (0/17) and 62/66 the inner
#: (13/14). iBUG's 30 is the pronasale, the nose's most forward point: MediaPipe's 4, not 1, which
#: its topology puts on the underside of the tip, between 4 and the columella (19); on FLAME's mesh
#: our 4 is the embedding's most forward nose point and 1 lies 6 mm below it (docs/method.md).
#: RingNet's static embedding holds iBUG points 17-67, in order.
RINGNET_PAIRS: dict[str, tuple[int, int]] = {
    "right eye, outer corner": (33, 36),
    "right eye, inner corner": (133, 39),
    "left eye, inner corner": (362, 42),
    "left eye, outer corner": (263, 45),
    "nose tip": (4, 30),
    "nose base (subnasale)": (2, 33),
    "mouth, right corner": (61, 48),
    "mouth, left corner": (291, 54),
    "upper lip, outer midpoint": (0, 51),
    "lower lip, outer midpoint": (17, 57),
    "upper lip, inner midpoint": (13, 62),
    "lower lip, inner midpoint": (14, 66),
}
RINGNET_FIRST = 17


@dataclasses.dataclass
class EmbedConfig:
    size: int = 512
    #: (azimuth, elevation) in degrees of the views the embedding is built from
    views: tuple[tuple[float, float], ...] = (
        (0, 0),
        (15, 0),
        (-15, 0),
        (30, 0),
        (-30, 0),
        (0, 10),
        (0, -10),
    )
    #: views whose surface point lies further than this from the landmark's median are left out (m)
    inlier: float = 0.004
    #: at least this many views must agree on a landmark for it to be written
    min_views: int = 2


@dataclasses.dataclass
class Embedding:
    """An embedding on one mesh: ``face (L,)`` indices into its faces, ``barycentric (L, 3)``,
    ``mediapipe (L,)`` face-mesh indices, ``views_seen (L,)`` views that agreed, ``spread (L,)``
    their RMS distance from the written point (m)."""

    face: np.ndarray
    barycentric: np.ndarray
    mediapipe: np.ndarray
    views_seen: np.ndarray
    spread: np.ndarray

    def on_vertices(self, faces: np.ndarray):
        """The :class:`~optimizer.landmarks.LandmarkEmbedding` (triangles' vertices) of this one."""
        from .embedding import LandmarkEmbedding

        faces = np.asarray(faces, np.int64)
        return LandmarkEmbedding(faces[self.face], self.barycentric, self.mediapipe)


# -- rendering and back-projection -----------------------------------------------------------------
def shaded_views(
    vertices: np.ndarray,
    faces: np.ndarray,
    views,
    size: int = 512,
    background: float = 1.0,
    renderer: Renderer | None = None,
) -> tuple[np.ndarray, Fragments, Camera]:
    """``(N, size, size, 3)`` uint8 Lambert renders of the mesh (light at the camera) over grey
    ``background``, with their fragments and cameras (the optimiser's orbit: 0.7 m, 30 degrees)."""
    renderer = renderer or Renderer(RenderConfig(render_size=size, latent_size=size))
    v = torch.as_tensor(np.asarray(vertices), dtype=torch.float32)[None]
    f = torch.as_tensor(np.asarray(faces, np.int64))
    camera = renderer.camera([float(a) for a, _ in views], [float(e) for _, e in views])
    fragments = renderer.rasterize(v.expand(len(views), -1, -1), f, camera, size=size)
    shaded = renderer.shading(
        v.expand(len(views), -1, -1),
        f,
        camera,
        fragments=fragments,
        size=size,
        light_follows_camera=True,
    )
    image = shaded.image + background * (1 - shaded.alpha)
    return (
        (image.permute(0, 2, 3, 1).clamp(0, 1).numpy() * 255 + 0.5).astype(np.uint8),
        fragments,
        camera,
    )


def pixel_rays(camera: Camera, pixels: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """One camera's rays through ``pixels (L, 2)`` (column, row; centres at integers):
    ``origins (L, 3)`` and unit ``directions (L, 3)``, float64."""
    ndc_x = (pixels[:, 0] + 0.5) * 2 / size - 1
    ndc_y = 1 - (pixels[:, 1] + 0.5) * 2 / size
    inverse = np.linalg.inv(camera.full_matrix[0].double().numpy())
    clip = np.stack([ndc_x, ndc_y, np.zeros_like(ndc_x), np.ones_like(ndc_x)], 1)
    far = clip @ inverse.T
    far = far[:, :3] / far[:, 3:]
    origin = camera.position[0].double().numpy()
    direction = far - origin
    return np.broadcast_to(origin, far.shape).copy(), direction / np.linalg.norm(
        direction, axis=1, keepdims=True
    )


def ray_triangles(
    origins: np.ndarray, directions: np.ndarray, triangles: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Möller-Trumbore for ``(L, 3)`` rays against ``(L, K, 3, 3)`` triangles: distance along the
    ray ``t (L, K)`` (inf where parallel) and barycentric coordinates ``(L, K, 3)`` of the hit on
    each triangle's plane (outside ``[0, 1]`` where the ray misses the triangle)."""
    a, b, c = triangles[..., 0, :], triangles[..., 1, :], triangles[..., 2, :]
    e1, e2 = b - a, c - a
    d = directions[:, None, :]
    p = np.cross(d, e2)
    det = (e1 * p).sum(-1)
    safe = np.where(np.abs(det) < 1e-15, np.inf, det)
    s = origins[:, None, :] - a
    u = (s * p).sum(-1) / safe
    q = np.cross(s, e1)
    v = (d * q).sum(-1) / safe
    t = (e2 * q).sum(-1) / safe
    return np.where(np.isfinite(safe), t, np.inf), np.stack([1 - u - v, u, v], -1)


def back_project(
    pixels: np.ndarray,
    face_id: np.ndarray,
    camera: Camera,
    vertices: np.ndarray,
    faces: np.ndarray,
    tolerance: float = 1e-4,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Surface points under ``pixels (L, 2)`` in one view (``face_id (S, S)``: its rasterised
    face ids; ``camera``: that view's, batch 1).

    Returns ``face (L,)`` (-1 where the ray hits none of the faces round the pixel),
    ``barycentric (L, 3)`` and ``points (L, 3)``: the front-most hit among the faces of the pixel
    and its 8 neighbours that lies inside its triangle (within ``tolerance``)."""
    size = face_id.shape[0]
    col = np.clip(np.round(pixels[:, 0]).astype(int), 0, size - 1)
    row = np.clip(np.round(pixels[:, 1]).astype(int), 0, size - 1)
    offsets = np.array([(dr, dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1)])
    rows = np.clip(row[:, None] + offsets[:, 0], 0, size - 1)
    cols = np.clip(col[:, None] + offsets[:, 1], 0, size - 1)
    candidates = face_id[rows, cols]  # (L, 9), -1 on background
    origins, directions = pixel_rays(camera, pixels.astype(np.float64), size)
    triangles = np.asarray(vertices, np.float64)[np.asarray(faces)[np.maximum(candidates, 0)]]
    t, bary = ray_triangles(origins, directions, triangles)
    inside = (candidates >= 0) & (bary >= -tolerance).all(-1) & (t > 0)
    t = np.where(inside, t, np.inf)
    best = np.argmin(t, axis=1)
    hit = np.isfinite(t[np.arange(len(t)), best])
    face = np.where(hit, candidates[np.arange(len(t)), best], -1)
    bary = np.clip(bary[np.arange(len(t)), best], 0, None)
    bary = bary / np.maximum(bary.sum(1, keepdims=True), 1e-12)
    points = origins + directions * np.where(hit, t[np.arange(len(t)), best], 0)[:, None]
    return face, bary, points


# -- combining the views ----------------------------------------------------------------------------
def geometric_median(points: np.ndarray, valid: np.ndarray, iterations: int = 50) -> np.ndarray:
    """Per landmark, the point minimising the summed distance to its valid views' points
    (Weiszfeld's iteration): ``points (N, L, 3)``, ``valid (N, L)`` -> ``(L, 3)``."""
    w = valid.astype(np.float64)
    estimate = (points * w[..., None]).sum(0) / np.maximum(w.sum(0), 1)[:, None]
    for _ in range(iterations):
        distance = np.linalg.norm(points - estimate, axis=-1)
        weights = w / np.maximum(distance, 1e-9)
        estimate = (points * weights[..., None]).sum(0) / np.maximum(weights.sum(0), 1e-12)[:, None]
    return estimate


def combine(
    points: np.ndarray, valid: np.ndarray, inlier: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``points (N, L, 3)`` from N views (``valid (N, L)``) -> ``(L, 3)`` the mean of the views
    within ``inlier`` metres of the geometric median, ``agreeing (N, L)`` bool, and the RMS
    distance of those views from the mean ``(L,)``."""
    median = geometric_median(points, valid)
    agreeing = valid & (np.linalg.norm(points - median, axis=-1) <= inlier)
    w = agreeing.astype(np.float64)
    mean = (points * w[..., None]).sum(0) / np.maximum(w.sum(0), 1)[:, None]
    mean = np.where(w.sum(0)[:, None] > 0, mean, median)
    spread = np.sqrt((w * ((points - mean) ** 2).sum(-1)).sum(0) / np.maximum(w.sum(0), 1))
    return mean, agreeing, spread


def snap_to_surface(
    points: np.ndarray, vertices: np.ndarray, faces: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The closest surface point to each of ``points (L, 3)``: ``face (L,)`` and ``barycentric (L, 3)``."""
    import trimesh

    mesh = trimesh.Trimesh(np.asarray(vertices, np.float64), np.asarray(faces), process=False)
    closest, _, face = trimesh.proximity.closest_point(mesh, points)
    bary = trimesh.triangles.points_to_barycentric(mesh.triangles[face], closest)
    bary = np.clip(bary, 0, None)
    return face.astype(np.int64), bary / bary.sum(1, keepdims=True)


def points_of(
    face: np.ndarray, barycentric: np.ndarray, vertices: np.ndarray, faces: np.ndarray
) -> np.ndarray:
    """``(L, 3)`` points of an embedding (faces and barycentric coordinates) on a mesh."""
    return np.einsum(
        "lk,lkc->lc", barycentric, np.asarray(vertices, np.float64)[np.asarray(faces)[face]]
    )


def build_embedding(
    vertices: np.ndarray, faces: np.ndarray, detect, config: EmbedConfig | None = None, report=None
) -> tuple[Embedding, dict]:
    """The embedding of MediaPipe's 468 face-mesh points on the mesh ``vertices (V, 3)``,
    ``faces (F, 3)`` (module docstring), and a report: per view whether a face was found."""
    config = config or EmbedConfig()
    images, fragments, cameras = shaded_views(vertices, faces, config.views, config.size)
    N, L = len(config.views), NUM_MESH_LANDMARKS
    points = np.zeros((N, L, 3))
    valid = np.zeros((N, L), bool)
    found = []
    for k in range(N):
        detected = detect(images[k])
        found.append(detected is not None)
        if report is not None:
            report(
                f"view {config.views[k]}: {'a face' if detected is not None else 'no face found'}"
            )
        if detected is None:
            continue
        face, _, hit = back_project(
            detected[:L], fragments.face_id[k].numpy(), cameras[k], vertices, faces
        )
        points[k], valid[k] = hit, face >= 0
    if sum(found) < config.min_views:
        raise ValueError(
            f"the detector found a face in {sum(found)} of {N} views of the head; at least "
            f"{config.min_views} are needed (is the mesh a face, facing +Z?)"
        )
    mean, agreeing, spread = combine(points, valid, config.inlier)
    seen = agreeing.sum(0)
    keep = seen >= config.min_views
    face, bary = snap_to_surface(mean[keep], vertices, faces)
    embedding = Embedding(
        face, bary, np.flatnonzero(keep).astype(np.int64), seen[keep], spread[keep]
    )
    return embedding, {
        "views": [list(v) for v in config.views],
        "face_found": found,
        "landmarks": int(keep.sum()),
        "left_out": np.flatnonzero(~keep).tolist(),
    }


# -- scoring ----------------------------------------------------------------------------------------
def reprojection(
    embedding: Embedding,
    vertices: np.ndarray,
    faces: np.ndarray,
    detect,
    views,
    size: int = 512,
    images=None,
) -> dict:
    """Pixels between the embedding's points projected into ``views`` (where the depth buffer
    shows them) and the detector's points there: per view and group, ``{"mean", "p90", "max",
    "landmarks"}``; ``None`` for a view where no face is found."""
    if images is None:
        images, fragments, cameras = shaded_views(vertices, faces, views, size)
    else:
        images, fragments, cameras = images
    world = torch.as_tensor(
        points_of(embedding.face, embedding.barycentric, vertices, faces), dtype=torch.float32
    )
    screen, visible = project_landmarks(
        world[None].expand(len(views), -1, -1), cameras, size, fragments
    )
    out = []
    for k, view in enumerate(views):
        detected = detect(images[k])
        if detected is None:
            out.append({"view": list(view), "found": False})
            continue
        error = np.linalg.norm(screen[k].numpy() - detected[embedding.mediapipe], axis=1)
        seen = visible[k].numpy()
        groups = {}
        for name, members in {**GROUPS, "all": tuple(range(NUM_MESH_LANDMARKS))}.items():
            chosen = seen & np.isin(embedding.mediapipe, members)
            e = error[chosen]
            groups[name] = (
                {
                    "mean": float(e.mean()),
                    "p90": float(np.quantile(e, 0.9)),
                    "max": float(e.max()),
                    "landmarks": int(chosen.sum()),
                }
                if chosen.any()
                else None
            )
        out.append({"view": list(view), "found": True, "groups": groups})
    return {"views": out}


def ringnet_distances(
    embedding: Embedding,
    vertices: np.ndarray,
    faces: np.ndarray,
    ringnet_face: np.ndarray,
    ringnet_barycentric: np.ndarray,
) -> dict[str, float | None]:
    """Millimetres between this embedding's and RingNet's static embedding's points (both on the
    mesh ``vertices``, ``faces``) at :data:`RINGNET_PAIRS`; None where ours lacks the point."""
    ours = points_of(embedding.face, embedding.barycentric, vertices, faces)
    theirs = points_of(
        np.asarray(ringnet_face, np.int64),
        np.asarray(ringnet_barycentric, np.float64),
        vertices,
        faces,
    )
    where = {int(m): k for k, m in enumerate(embedding.mediapipe)}
    out = {}
    for name, (mediapipe, ibug) in RINGNET_PAIRS.items():
        row = ibug - RINGNET_FIRST
        out[name] = (
            float(1e3 * np.linalg.norm(ours[where[mediapipe]] - theirs[row]))
            if mediapipe in where and 0 <= row < len(theirs)
            else None
        )
    return out


def embedding_distances(
    embedding: Embedding,
    vertices: np.ndarray,
    faces: np.ndarray,
    other_face: np.ndarray,
    other_barycentric: np.ndarray,
    other_mediapipe: np.ndarray,
) -> dict:
    """Millimetres between this embedding and another MediaPipe embedding on the same mesh (e.g.
    the FLAME site's ``mediapipe_landmark_embedding.npz``) at the face-mesh points both hold:
    per group of :data:`GROUPS` and over all, ``{"mean", "max", "landmarks"}``."""
    ours = points_of(embedding.face, embedding.barycentric, vertices, faces)
    theirs = points_of(
        np.asarray(other_face, np.int64), np.asarray(other_barycentric, np.float64), vertices, faces
    )
    where = {int(m): k for k, m in enumerate(embedding.mediapipe)}
    pairs = [(where[int(m)], k, int(m)) for k, m in enumerate(other_mediapipe) if int(m) in where]
    distance = np.array([1e3 * np.linalg.norm(ours[a] - theirs[b]) for a, b, _ in pairs])
    index = np.array([m for _, _, m in pairs])
    out = {}
    for name, members in {**GROUPS, "all": tuple(range(NUM_MESH_LANDMARKS))}.items():
        chosen = np.isin(index, members)
        out[name] = (
            {
                "mean": float(distance[chosen].mean()),
                "max": float(distance[chosen].max()),
                "landmarks": int(chosen.sum()),
            }
            if chosen.any()
            else None
        )
    return out


def read_ringnet_embedding(
    path: str | os.PathLike, num_faces: int
) -> tuple[np.ndarray, np.ndarray]:
    """RingNet's ``flame_static_embedding.pkl`` (read with the allow-listed unpickler):
    ``lmk_face_idx (51,)`` and ``lmk_b_coords (51, 3)`` on FLAME's faces."""
    from ..head.safe_pickle import safe_load, to_array

    data = safe_load(path, what="RingNet landmark embedding")
    if not isinstance(data, dict) or "lmk_face_idx" not in data or "lmk_b_coords" not in data:
        raise ValueError(
            f"{path}: not a RingNet landmark embedding (no lmk_face_idx / lmk_b_coords)"
        )
    face = np.asarray(to_array(data["lmk_face_idx"])).astype(np.int64).ravel()
    bary = np.asarray(to_array(data["lmk_b_coords"]), np.float64).reshape(-1, 3)
    if len(face) != len(bary) or face.min() < 0 or face.max() >= num_faces:
        raise ValueError(
            f"{path}: its {len(face)} landmarks do not index this mesh's {num_faces} faces "
            "(RingNet's embedding is on FLAME's topology)"
        )
    return face, bary


def write_embedding(path: str | os.PathLike, embedding: Embedding) -> Path:
    """The embedding as the ``.npz`` that ``--landmarks`` reads (``lmk_face_idx``, ``lmk_b_coords``,
    ``landmark_indices``), with ``views_seen`` and ``spread_m`` beside them; written atomically."""
    from ..atomic import atomic_write

    path = Path(path)
    with atomic_write(path) as fh:
        np.savez(
            fh,
            lmk_face_idx=embedding.face.astype(np.int64),
            lmk_b_coords=embedding.barycentric,
            landmark_indices=embedding.mediapipe.astype(np.int64),
            views_seen=embedding.views_seen,
            spread_m=embedding.spread,
        )
    return path


# -- the command ------------------------------------------------------------------------------------
#: views the embedding is scored in and not built from (``diffhead landmarks embed --held-out``)
HELD_OUT_VIEWS = ((20.0, 0.0), (-20.0, 0.0), (10.0, -5.0))


def embed_head(
    vertices: np.ndarray,
    faces: np.ndarray,
    detect,
    config: EmbedConfig | None = None,
    held_out=HELD_OUT_VIEWS,
    ringnet: str | os.PathLike | None = None,
    compare: str | os.PathLike | None = None,
    report=None,
) -> tuple[Embedding, dict]:
    """:func:`build_embedding`, then :func:`reprojection` in the ``held_out`` views; given
    RingNet's static embedding file, :func:`ringnet_distances`; given another MediaPipe embedding
    ``.npz`` on this mesh (``compare``), :func:`embedding_distances`. Returns the embedding and
    the report (everything JSON-ready)."""
    config = config or EmbedConfig()
    embedding, built = build_embedding(vertices, faces, detect, config, report)
    result = {
        "built": built,
        "views_seen": np.bincount(embedding.views_seen, minlength=len(config.views) + 1).tolist(),
        "spread_mm": {
            "mean": float(1e3 * embedding.spread.mean()),
            "max": float(1e3 * embedding.spread.max()),
        },
    }
    if held_out:
        result["held_out"] = reprojection(
            embedding, vertices, faces, detect, list(held_out), config.size
        )
    if ringnet is not None:
        face, bary = read_ringnet_embedding(ringnet, len(faces))
        result["ringnet_mm"] = ringnet_distances(embedding, vertices, faces, face, bary)
    if compare is not None:
        from .embedding import load_landmark_embedding

        other = load_landmark_embedding(compare, faces)
        # the loader keeps the triangles' vertices; the faces they are are found again here
        index = {tuple(t): k for k, t in enumerate(np.asarray(faces, np.int64).tolist())}
        other_face = np.array([index[tuple(t)] for t in other.vertices.tolist()], np.int64)
        result["compare"] = {
            "file": str(compare),
            "mm": embedding_distances(
                embedding, vertices, faces, other_face, other.barycentric, other.mediapipe
            ),
        }
    return embedding, result


def summary_lines(result: dict) -> list[str]:
    """The report as lines for the terminal."""
    built = result["built"]
    lines = [
        f"{built['landmarks']} of {NUM_MESH_LANDMARKS} landmarks embedded from {sum(built['face_found'])} of "
        f"{len(built['views'])} views with a face; views agreeing per landmark: "
        + ", ".join(f"{n}: {c}" for n, c in enumerate(result["views_seen"]) if c)
        + f"; their spread {result['spread_mm']['mean']:.2f} mm mean, {result['spread_mm']['max']:.2f} mm max"
    ]
    for view in result.get("held_out", {}).get("views", []):
        if not view["found"]:
            lines.append(f"held-out view {view['view']}: no face found")
            continue
        parts = [
            f"{name} {g['mean']:.2f} (max {g['max']:.1f})"
            for name, g in view["groups"].items()
            if g
        ]
        lines.append(f"held-out view {view['view']}, px: " + ", ".join(parts))
    if "compare" in result:
        lines.append(
            f"against {result['compare']['file']}, mm: "
            + ", ".join(
                f"{name} {g['mean']:.1f} (max {g['max']:.1f}, {g['landmarks']} points)"
                for name, g in result["compare"]["mm"].items()
                if g
            )
        )
    if "ringnet_mm" in result:
        lines.append(
            "against RingNet's embedding, mm: "
            + ", ".join(
                f"{name} {'-' if d is None else format(d, '.1f')}"
                for name, d in result["ringnet_mm"].items()
            )
        )
    return lines


def picture(
    vertices: np.ndarray,
    faces: np.ndarray,
    embedding: Embedding,
    detect,
    path: str | os.PathLike,
    held_out=(20.0, 0.0),
    size: int = 512,
) -> Path:
    """A PNG of three panels: the front render with the detector's points (green); a held-out
    view with the detector's points (green) and the embedding's projected (magenta); the
    embedding's points on the mesh seen from 60 degrees (magenta, where visible)."""
    from PIL import Image, ImageDraw

    from ..atomic import atomic_write

    views = [(0.0, 0.0), tuple(held_out), (60.0, 0.0)]
    images, fragments, cameras = shaded_views(vertices, faces, views, size)
    world = torch.as_tensor(
        points_of(embedding.face, embedding.barycentric, vertices, faces), dtype=torch.float32
    )
    screen, visible = project_landmarks(world[None].expand(3, -1, -1), cameras, size, fragments)
    panels = []
    for k in range(3):
        panel = Image.fromarray(images[k])
        draw = ImageDraw.Draw(panel)
        dots = []
        if k < 2:
            found = detect(images[k])
            if found is not None:
                dots.append(
                    (found[:NUM_MESH_LANDMARKS], np.ones(NUM_MESH_LANDMARKS, bool), (0, 170, 0))
                )
        if k > 0:
            dots.append((screen[k].numpy(), visible[k].numpy(), (220, 0, 200)))
        for points, shown, colour in dots:
            for x, y in points[shown]:
                draw.ellipse((x - 1.5, y - 1.5, x + 1.5, y + 1.5), fill=colour)
        panels.append(panel)
    strip = Image.new("RGB", (3 * size, size), "white")
    for k, panel in enumerate(panels):
        strip.paste(panel, (k * size, 0))
    with atomic_write(path) as fh:
        strip.save(fh, format="PNG")
    return Path(path)

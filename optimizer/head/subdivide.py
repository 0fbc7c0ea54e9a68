"""Four-way subdivision of a FLAME-layout head, as Neural Head Avatars builds its template.

Every edge of a face being subdivided gets a midpoint vertex and each such face becomes four,
in the child order of Neural Head Avatars' ``edge_subdivide`` (Grassal et al., CVPR 2022;
``nha/util/meshes.py``)::

    (a, ab, ca), (ab, b, bc), (ca, ab, bc), (ca, bc, c)

As NHA's ``FlameHead._upsample_faces`` (``nha/models/flame.py``) does, midpoints take the
mean of the two endpoints for every per-vertex array (``v_template``, ``shapedirs``,
``exprdirs``, ``posedirs``, ``weights``), the UV layout is split the same way on UV edges (so
seams stay seams), a midpoint belongs to a region only if both endpoints do, and its
``J_regressor`` column is zero, so the joints are unchanged. Faces that are removed
(the lower neck) go, and with them the vertices no face uses any more.
"""

from __future__ import annotations

import numpy as np

from .flame_file import HeadArrays
from .mesh import unique_edges

__all__ = ["split_faces", "subdivide_head", "refit_joint_regressor"]


def split_faces(
    faces: np.ndarray, split: np.ndarray, first_new: int
) -> tuple[np.ndarray, np.ndarray]:
    """Split the faces marked in ``split`` four ways.

    Args:
        faces: ``(F, 3)`` indices.
        split: ``(F,)`` bool, faces to subdivide.
        first_new: index of the first midpoint vertex.

    Returns:
        ``new_faces (F', 3)`` (unsplit faces kept in place, each split face replaced by its
        four children in order) and ``edges (E, 2)``: midpoint ``first_new + e`` lies on
        edge ``e``.
    """
    edges, face_edges, _ = unique_edges(faces[split])
    a, b, c = faces[split].T
    ab, bc, ca = (first_new + face_edges[:, i] for i in range(3))
    children = np.stack(
        [
            np.stack([a, ab, ca], 1),
            np.stack([ab, b, bc], 1),
            np.stack([ca, ab, bc], 1),
            np.stack([ca, bc, c], 1),
        ],
        axis=1,
    )  # (F_split, 4, 3)
    counts = np.where(split, 4, 1)
    out = np.empty((counts.sum(), 3), dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    out[starts[~split]] = faces[~split]
    child_rows = starts[split][:, None] + np.arange(4)[None, :]
    out[child_rows.ravel()] = children.reshape(-1, 3)
    return out, edges


def _midpoints(values: np.ndarray, edges: np.ndarray) -> np.ndarray:
    return 0.5 * (values[edges[:, 0]] + values[edges[:, 1]])


def refit_joint_regressor(
    J_regressor: np.ndarray, keep: np.ndarray, v_template: np.ndarray, dirs: np.ndarray
) -> tuple[np.ndarray, float]:
    """Move regressor weight off vertices that are about to be removed.

    FLAME may regress a joint (the root, at the neck base) partly from lower-neck vertices.
    For each affected joint we find the minimum-norm weights on kept vertices near the
    removed support that give the same joint for the template *and* for every blend-shape
    component (the joint is linear in the coefficients, so matching ``v_template``, each
    column of ``dirs`` and the weight sum makes ``J(coefficients)`` identical).

    Args:
        J_regressor: ``(J, V)``.
        keep: ``(V,)`` bool, vertices that stay.
        v_template: ``(V, 3)``.
        dirs: ``(V, 3, K)`` identity and expression components.

    Returns:
        the new ``(J, V)`` regressor (zero on removed vertices) and the largest joint
        difference it leaves for unit coefficients, in metres.
    """
    J_new = J_regressor.copy()
    J_new[:, ~keep] = 0.0
    worst = 0.0
    K = dirs.shape[2]
    # one row per vertex: [x, y, z, dirs (3K), 1]
    features = np.concatenate(
        [v_template, dirs.reshape(len(v_template), -1), np.ones((len(v_template), 1))], 1
    )
    for j in range(J_regressor.shape[0]):
        lost = (~keep) & (J_regressor[j] != 0)
        if not lost.any():
            continue
        target = J_regressor[j] @ features
        centre = (np.abs(J_regressor[j, lost]) @ v_template[lost]) / np.abs(
            J_regressor[j, lost]
        ).sum()
        candidates = np.flatnonzero(keep)
        order = np.argsort(np.linalg.norm(v_template[candidates] - centre, axis=1))
        support = candidates[order[: min(len(candidates), 4 * features.shape[1] + 64)]]
        # weights already on kept vertices stay; solve for the remainder on the support. The
        # exact minimum-norm solution has huge cancelling weights (on the stand-in head with
        # FLAME's 4-ring lower neck: sum |w| = 110,622 for a joint whose weights summed to 1),
        # which turn float32 rounding and any rest offset near the neck into joint motion; a
        # tiny ridge term (1e-10 of the mean eigenvalue) keeps them small (sum |w| 176) for
        # a joint error of micrometres (returned, and reported by the template)
        residual_target = target - J_new[j] @ features
        A = features[support].T  # (d, n)
        gram = A @ A.T
        ridge = 1e-10 * np.trace(gram) / len(gram)
        delta = A.T @ np.linalg.solve(gram + ridge * np.eye(len(gram)), residual_target)
        J_new[j, support] += delta
        error = J_new[j] @ features - target
        worst = max(
            worst,
            float(np.abs(error[:3]).max()),
            float(np.abs(error[3 : 3 + 3 * K]).max(initial=0.0)),
        )
    return J_new, worst


def subdivide_head(
    arrays: HeadArrays, split: np.ndarray, remove: np.ndarray
) -> tuple[HeadArrays, float]:
    """Subdivide the faces in ``split``, drop those in ``remove`` (both ``(F,)`` bool).

    Returns the new arrays and the joint error left by the regressor refit (0 when the
    removed vertices carried no regressor weight).
    """
    V = arrays.num_vertices
    keep_faces = ~remove
    faces = arrays.faces[keep_faces]
    split = split[keep_faces]
    new_faces, edges = split_faces(faces, split, V)

    def grow(values: np.ndarray) -> np.ndarray:
        return np.concatenate([values, _midpoints(values, edges)], axis=0)

    v_template = grow(arrays.v_template)
    shapedirs = grow(arrays.shapedirs)
    exprdirs = grow(arrays.exprdirs)
    posedirs = grow(arrays.posedirs)
    weights = grow(arrays.weights)
    regions = {
        k: np.concatenate([m, m[edges[:, 0]] & m[edges[:, 1]]]) for k, m in arrays.regions.items()
    }

    uv_coords = uv_faces = None
    if arrays.uv_coords is not None:
        uv_kept = arrays.uv_faces[keep_faces]
        new_uv_faces, uv_edges = split_faces(uv_kept, split, len(arrays.uv_coords))
        uv_coords = np.concatenate([arrays.uv_coords, _midpoints(arrays.uv_coords, uv_edges)], 0)
        uv_faces = new_uv_faces

    # drop vertices no face uses any more (the lower neck), refitting joints that used them
    used = np.zeros(len(v_template), dtype=bool)
    used[new_faces.ravel()] = True
    J_regressor = np.concatenate(
        [arrays.J_regressor, np.zeros((arrays.J_regressor.shape[0], len(edges)))], 1
    )
    joint_error = 0.0
    if not used[:V].all():
        dirs = np.concatenate([shapedirs[:V], exprdirs[:V]], axis=2)
        J_orig, joint_error = refit_joint_regressor(
            arrays.J_regressor, used[:V], arrays.v_template, dirs
        )
        J_regressor[:, :V] = J_orig
    remap = np.cumsum(used) - 1
    if uv_faces is not None:
        uv_used = np.zeros(len(uv_coords), dtype=bool)
        uv_used[uv_faces.ravel()] = True
        uv_coords, uv_faces = uv_coords[uv_used], (np.cumsum(uv_used) - 1)[uv_faces]

    out = arrays.replace(
        v_template=v_template[used],
        faces=remap[new_faces],
        shapedirs=shapedirs[used],
        exprdirs=exprdirs[used],
        posedirs=posedirs[used],
        J_regressor=J_regressor[:, used],
        weights=weights[used],
        uv_coords=uv_coords,
        uv_faces=uv_faces,
        regions={k: m[used] for k, m in regions.items()},
    )
    return out.validate(), joint_error

"""The optimiser's template: subdivided, lower neck removed, enlarged; with region weights.

Sources: the paper's supplement (1.1 Shape; 1.2 Initialization and Geometry regularization),
which builds on Neural Head Avatars' FLAME template (Grassal et al., CVPR 2022); each detail,
with our choices where the paper is silent, is a row of ``docs/method.md`` (Representation):

1. **Subdivision** as Neural Head Avatars: the lower neck removed (the band at the neck cut,
   ``regions.py``), the mouth closed (``mouth.py``: a strip of 30 faces across FLAME's
   32-vertex mouth loop, so the neck cut is the only open boundary and a view through an
   open mouth meets the cavity, not the inside of the head), then all faces four-way split
   except the eyeballs, the cavity included (so the lip edges' midpoints are shared with
   it: no T-junctions). On the real FLAME topology this gives 16,227 vertices and 32,392
   faces, exactly Neural Head Avatars' template (FLAME 2020, which has FLAME 2023 Open's
   5,023 / 9,976 topology), the figure the paper quotes: faces 2,176 (eyeballs) + 4 x
   (7,800 head - 276 lower-neck + 30 cavity); vertices 3,791 kept head vertices + 1,092
   eyeball vertices + 11,344 edge midpoints, 29 of them on the cavity's interior edges
   (without ``close_mouth``: 16,198 / 32,272). The lower neck is the neck loop's 4 rings,
   which is NHA's shipped face list exactly (``regions.py``); NHA's own 30 cavity faces are
   shipped data and close a different 32-vertex ring (``mouth.py``), with the same face
   and edge counts, so the totals agree.
2. **Enlargement** by Laplacian smoothing with negative strength: ``k`` steps of uniform
   Laplacian smoothing give the shrunken mesh ``S``; smoothing with strength ``t`` would
   move each vertex by ``t (S - v)``, and with the negative strength ``t = -enlarge_strength``
   it moves by ``enlarge_strength (v - S)``. To keep the result smooth and free of
   self-intersections we keep only that displacement's outward normal component, diffuse
   it over the surface with the same smoothing, apply it along the vertex normals diffused
   over the surface (smooth directions), and average the offsets in space with a Gaussian
   of ``enlarge_spatial_sigma`` (1 cm), so that surfaces that fold back close to each
   other (the lip slit, behind the ears) move together. The offsets are roughly along the
   normals, smooth, and add no self-intersection (checked by the tests on the real mesh).
   The neck cut is pinned; the eyeballs move rigidly with the surface around them.
3. **Region weights** of the prior Laplacian term ``L_prior`` (eq. 10; supplement, Geometry
   regularization): 1 everywhere, scalp 0.1, face 0.5, forehead 0.5.

The un-enlarged vertices stay in ``Template.head.v_template``: the offset regulariser
``L_off`` and the prior Laplacian are measured from them.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.sparse as sp

from .flame_file import HeadArrays
from .mesh import boundary_vertices, connected_components, uniform_laplacian, vertex_normals
from .mouth import close_mouth
from .subdivide import split_faces, subdivide_head

__all__ = ["TemplateConfig", "Template", "prepare_template", "enlarge_offsets", "prior_weights"]


@dataclasses.dataclass
class TemplateConfig:
    subdivide: bool = True
    remove_lower_neck: bool = True
    #: close the mouth loop with cavity faces (``mouth.py``), subdivided with the rest
    close_mouth: bool = True
    #: metres-free gain of the negative-strength smoothing; 0 disables enlargement
    enlarge_strength: float = 1.0
    enlarge_iterations: int = 80
    #: metres; offsets are also averaged in space so folds (lips, ears) move together
    enlarge_spatial_sigma: float = 0.01
    scalp_weight: float = 0.1
    face_weight: float = 0.5
    forehead_weight: float = 0.5


@dataclasses.dataclass
class Template:
    head: HeadArrays  # subdivided head; v_template is the un-enlarged base
    enlarge: np.ndarray  # (V, 3) offsets of the enlarged template from the base
    prior_weights: np.ndarray  # (V,) per-vertex weights of L_prior
    joint_refit_error: float = 0.0  # metres, see subdivide.refit_joint_regressor
    #: ``(F,)`` bool, the faces closing the mouth (the last ones; none without ``close_mouth``)
    cavity: np.ndarray | None = None

    @property
    def base_vertices(self) -> np.ndarray:
        return self.head.v_template

    @property
    def enlarged_vertices(self) -> np.ndarray:
        return self.head.v_template + self.enlarge


def _smooth(
    laplacian: sp.csr_matrix,
    values: np.ndarray,
    iterations: int,
    pinned: np.ndarray | None = None,
    step: float = 0.5,
) -> np.ndarray:
    # explicit uniform Laplacian smoothing x <- x - step * L x; pinned rows keep their values
    move = (
        step
        if pinned is None
        else step * (~pinned).astype(float).reshape(-1, *[1] * (values.ndim - 1))
    )
    for _ in range(iterations):
        values = values - move * (laplacian @ values)
    return values


def _smooth_in_space(
    points: np.ndarray, values: np.ndarray, active: np.ndarray, sigma: float
) -> np.ndarray:
    """Gaussian-weighted average of ``values`` over active points within ``3 sigma`` (metres)."""
    from scipy.spatial import cKDTree

    out = values.copy()
    idx = np.flatnonzero(active)
    tree = cKDTree(points[idx])
    pairs = tree.query_pairs(3 * sigma, output_type="ndarray")
    i, j = (
        np.concatenate([pairs[:, 0], pairs[:, 1], np.arange(len(idx))]),
        np.concatenate([pairs[:, 1], pairs[:, 0], np.arange(len(idx))]),
    )
    w = np.exp(-0.5 * (np.linalg.norm(points[idx[i]] - points[idx[j]], axis=1) / sigma) ** 2)
    W = sp.csr_matrix((w, (i, j)), shape=(len(idx), len(idx)))
    norm = np.asarray(W.sum(1)).ravel()
    out[idx] = (W @ values[idx]) / norm[:, None]
    return out


def enlarge_offsets(
    vertices: np.ndarray,
    faces: np.ndarray,
    strength: float,
    iterations: int,
    eyeballs: np.ndarray | None = None,
    spatial_sigma: float = 0.01,
) -> np.ndarray:
    """``(V, 3)`` outward offsets of negative-strength Laplacian smoothing (module docstring).

    The open boundary (the neck cut) is pinned while smoothing, so the cut does not flare.
    ``eyeballs`` ``(V,)`` bool: these vertices are left out of the smoothing and each eyeball
    moves rigidly with the mean offset of the head surface within 2 cm of its centre, so
    the eyes stay seated in their sockets.
    """
    if strength == 0.0 or iterations <= 0:
        return np.zeros_like(vertices)
    eyeballs = np.zeros(len(vertices), bool) if eyeballs is None else eyeballs
    head_faces = faces[~eyeballs[faces].any(1)]
    L = uniform_laplacian(head_faces, len(vertices))
    pinned = boundary_vertices(head_faces, len(vertices)) | eyeballs
    shrunk = _smooth(L, vertices, iterations, pinned)
    normals = vertex_normals(vertices, head_faces)
    outward = np.maximum(((vertices - shrunk) * normals).sum(1), 0.0)
    height = _smooth(L, outward, iterations)
    # smooth directions: the normals diffused over the surface (creases, lips and ears would
    # otherwise push neighbouring surfaces into each other)
    directions = _smooth(L, normals, iterations)
    directions /= np.maximum(np.linalg.norm(directions, axis=1, keepdims=True), 1e-12)
    offsets = strength * height[:, None] * directions
    # Smooth in space as well as along the surface: where the surface folds back on itself
    # (the lip slit, behind the ears) points close in space but far apart on the mesh would
    # otherwise move differently and cross.
    offsets = _smooth_in_space(vertices, offsets, ~eyeballs, spatial_sigma)
    offsets[eyeballs] = 0.0
    labels = connected_components(faces, len(vertices))
    for label in np.unique(labels[eyeballs]):
        eye = labels == label
        near = ~eyeballs & (np.linalg.norm(vertices - vertices[eye].mean(0), axis=1) < 0.02)
        if near.any():
            offsets[eye] = offsets[near].mean(0)
    return offsets


def prior_weights(
    regions: dict[str, np.ndarray], num_vertices: int, config: TemplateConfig
) -> np.ndarray:
    """``(V,)`` weights of the prior Laplacian term: 1, lowered on scalp, face and forehead."""
    w = np.ones(num_vertices)
    for name, value in (
        ("scalp", config.scalp_weight),
        ("face", config.face_weight),
        ("forehead", config.forehead_weight),
    ):
        if name in regions:
            w[regions[name]] = np.minimum(w[regions[name]], value)
    return w


def prepare_template(arrays: HeadArrays, config: TemplateConfig | None = None) -> Template:
    """Remove the lower neck, close the mouth, enlarge, subdivide, weight: the optimiser's
    starting mesh.

    The enlargement is computed on the mesh before subdivision and carried to the midpoints
    like every other per-vertex array, so its smoothing radius does not depend on the
    subdivision.
    """
    config = config or TemplateConfig()
    F = len(arrays.faces)
    lower = arrays.regions.get("lower_neck", np.zeros(arrays.num_vertices, bool))
    remove = lower[arrays.faces].any(1) if config.remove_lower_neck else np.zeros(F, bool)
    trimmed, joint_error = subdivide_head(arrays, np.zeros(F, bool), remove)
    cavity = np.zeros(len(trimmed.faces), bool)
    if config.close_mouth:
        trimmed, cavity = close_mouth(trimmed)
    eyeballs = trimmed.regions.get("eyeballs", np.zeros(trimmed.num_vertices, bool))
    enlarge = enlarge_offsets(
        trimmed.v_template,
        trimmed.faces,
        config.enlarge_strength,
        config.enlarge_iterations,
        eyeballs=eyeballs,
        spatial_sigma=config.enlarge_spatial_sigma,
    )
    if config.subdivide:
        split = ~eyeballs[trimmed.faces].any(1)
        head, _ = subdivide_head(trimmed, split, np.zeros(len(trimmed.faces), bool))
        _, edges = split_faces(trimmed.faces, split, trimmed.num_vertices)
        enlarge = np.concatenate([enlarge, 0.5 * (enlarge[edges[:, 0]] + enlarge[edges[:, 1]])])
        cavity = np.repeat(cavity, np.where(split, 4, 1))  # split_faces keeps each face's place
    else:
        head = trimmed
    return Template(
        head=head,
        enlarge=enlarge,
        prior_weights=prior_weights(head.regions, head.num_vertices, config),
        joint_refit_error=joint_error,
        cavity=cavity,
    )

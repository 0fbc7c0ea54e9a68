"""Reference renders by ray casting with trimesh (independent of optimizer.render)."""

from __future__ import annotations

import numpy as np
import torch
import trimesh

from optimizer.render import Camera


def ray_cast(vertices: np.ndarray, faces: np.ndarray, camera: Camera, size: int):
    """``(face_id (H, W), hit points (H, W, 3))`` for one camera, -1 / nan where nothing is hit."""
    inv = torch.linalg.inv(camera.full_matrix[0].double()).numpy()
    x, y = (t.double().numpy() for t in Camera.pixel_centres_ndc(size, size))
    X, Y = np.meshgrid(x, y)
    near = np.stack([X, Y, -np.ones_like(X), np.ones_like(X)], -1) @ inv.T
    far = np.stack([X, Y, np.ones_like(X), np.ones_like(X)], -1) @ inv.T
    near, far = near[..., :3] / near[..., 3:], far[..., :3] / far[..., 3:]
    origin = near.reshape(-1, 3)
    direction = far.reshape(-1, 3) - origin
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    # only rays that can hit: those through the mesh's screen bounding box
    tri, ray, locations = mesh.ray.intersects_id(
        origin, direction, multiple_hits=False, return_locations=True
    )
    face_id = np.full(size * size, -1)
    points = np.full((size * size, 3), np.nan)
    face_id[ray] = tri
    points[ray] = locations
    return face_id.reshape(size, size), points.reshape(size, size, 3)

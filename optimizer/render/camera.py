"""Pinhole cameras in OpenGL conventions, placed on an orbit around the head.

Frames and conventions (used everywhere in ``optimizer.render``):

- **World** is FLAME's frame: metres, +Y up, the face looks towards +Z.
- ``Camera.orbit(azimuth, elevation, radius)`` puts the eye at
  ``target + radius * (cos(e) sin(a), sin(e), cos(e) cos(a))`` (degrees) looking at
  ``target``: azimuth 0 is frontal, positive azimuth moves the camera towards +X (the
  subject's left), positive elevation moves it up.
- ``camera.view`` ``(B, 4, 4)`` maps world to eye coordinates (OpenGL: the camera looks down
  -Z, +X right, +Y up); ``camera.projection`` ``(B, 4, 4)`` maps eye to clip coordinates
  (OpenGL perspective, vertical field of view ``fov`` in degrees). NDC = clip.xyz / clip.w.
- Pixel (row ``i``, column ``j``) of an ``H x W`` image has its centre at
  ``NDC x = 2 (j + 0.5) / W - 1``, ``NDC y = 1 - 2 (i + 0.5) / H`` (row 0 at the top).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import torch
from torch import Tensor

from ..device import upload

__all__ = ["Camera", "look_at", "perspective"]


def look_at(eye: Tensor, target: Tensor, up: Tensor) -> Tensor:
    """World-to-eye matrices ``(B, 4, 4)`` for eyes ``(B, 3)`` looking at targets ``(B, 3)``."""
    forward = torch.nn.functional.normalize(target - eye, dim=-1)
    right = torch.nn.functional.normalize(
        torch.cross(forward, up.expand_as(forward), dim=-1), dim=-1
    )
    true_up = torch.cross(right, forward, dim=-1)
    rotation = torch.stack([right, true_up, -forward], dim=-2)  # rows: eye axes in world
    view = torch.zeros(*eye.shape[:-1], 4, 4, dtype=eye.dtype, device=eye.device)
    view[..., :3, :3] = rotation
    view[..., :3, 3] = -(rotation @ eye[..., None])[..., 0]
    view[..., 3, 3] = 1.0
    return view


def perspective(fov: Tensor, aspect: float, znear: float, zfar: float) -> Tensor:
    """OpenGL perspective matrices ``(B, 4, 4)`` for vertical fields of view ``(B,)`` in degrees."""
    f = 1.0 / torch.tan(torch.deg2rad(fov) / 2)
    P = torch.zeros(*fov.shape, 4, 4, dtype=fov.dtype, device=fov.device)
    P[..., 0, 0] = f / aspect
    P[..., 1, 1] = f
    P[..., 2, 2] = (zfar + znear) / (znear - zfar)
    P[..., 2, 3] = 2 * zfar * znear / (znear - zfar)
    P[..., 3, 2] = -1.0
    return P


def _as_batch(value, dtype, device) -> Tensor:
    """``(n,)`` on ``device``; numbers are filled there and host data is copied without waiting,
    so that building cameras in the training loop never makes the host wait for the GPU."""
    if isinstance(value, (int, float)):
        return torch.full((1,), float(value), dtype=dtype, device=device)
    value = torch.atleast_1d(
        torch.as_tensor(value, dtype=dtype)
    )  # host data stays on the host here
    return upload(value, device) if device is not None else value


@dataclasses.dataclass
class Camera:
    """A batch of ``B`` cameras: ``view`` and ``projection`` are ``(B, 4, 4)``."""

    view: Tensor
    projection: Tensor
    znear: float = 0.01
    zfar: float = 10.0

    @classmethod
    def orbit(
        cls,
        azimuth: float | Sequence[float] | Tensor,
        elevation: float | Sequence[float] | Tensor = 0.0,
        radius: float | Sequence[float] | Tensor = 0.7,
        fov: float | Sequence[float] | Tensor = 60.0,
        target: Sequence[float] | Tensor = (0.0, 0.0, 0.0),
        aspect: float = 1.0,
        znear: float = 0.01,
        zfar: float = 10.0,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str | None = None,
    ) -> Camera:
        """Cameras on an orbit around ``target`` (module docstring); scalars broadcast to the batch."""
        a, e, r, fov_t = (_as_batch(x, dtype, device) for x in (azimuth, elevation, radius, fov))
        B = max(len(a), len(e), len(r), len(fov_t))
        a, e, r, fov_t = (x.expand(B) for x in (a, e, r, fov_t))
        target = _as_batch(target, dtype, device).reshape(-1, 3).expand(B, 3)
        a, e = torch.deg2rad(a), torch.deg2rad(e)
        eye = target + r[:, None] * torch.stack(
            [torch.cos(e) * torch.sin(a), torch.sin(e), torch.cos(e) * torch.cos(a)], -1
        )
        up = torch.zeros(3, dtype=dtype, device=device)
        up[1] = 1.0
        return cls(look_at(eye, target, up), perspective(fov_t, aspect, znear, zfar), znear, zfar)

    @property
    def batch_size(self) -> int:
        return int(self.view.shape[0])

    @property
    def position(self) -> Tensor:
        """Eye positions in world coordinates ``(B, 3)``."""
        R, t = self.view[:, :3, :3], self.view[:, :3, 3]
        return -(R.transpose(1, 2) @ t[..., None])[..., 0]

    @property
    def full_matrix(self) -> Tensor:
        """World to clip ``(B, 4, 4)``."""
        return self.projection @ self.view

    def to(self, device=None, dtype=None) -> Camera:
        """On ``device`` (from the host without waiting: :func:`~optimizer.device.upload`)."""

        def move(m: Tensor) -> Tensor:
            m = m.to(dtype) if dtype is not None else m
            return upload(m, device) if device is not None else m

        return dataclasses.replace(self, view=move(self.view), projection=move(self.projection))

    def __getitem__(self, index) -> Camera:
        return dataclasses.replace(
            self,
            view=self.view[index].reshape(-1, 4, 4),
            projection=self.projection[index].reshape(-1, 4, 4),
        )

    @staticmethod
    def pixel_centres_ndc(
        height: int, width: int, dtype=torch.float32, device=None
    ) -> tuple[Tensor, Tensor]:
        """NDC x ``(W,)`` of the columns and NDC y ``(H,)`` of the rows."""
        j = torch.arange(width, dtype=dtype, device=device)
        i = torch.arange(height, dtype=dtype, device=device)
        return 2 * (j + 0.5) / width - 1, 1 - 2 * (i + 0.5) / height

"""The head model as a torch module, and its public loader."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from . import lbs as lbs_math
from .flame_file import HeadArrays, read_head_file
from .regions import derive_regions, read_masks_file
from .uv import default_uvs, read_uv_file

__all__ = ["HeadModel", "head_model_from_arrays", "load_head_model"]


class HeadModel(nn.Module):
    """A FLAME-layout head: blend shapes, pose correctives, joints and skinning as buffers.

    ``vertices(shape, expression, pose)`` is batched and differentiable; the module moves
    with ``.to(device)`` and ``.double()`` like any other. Faces, UVs and regions are kept
    on the module as well (``faces``, ``uv_coords``, ``uv_faces``, ``regions``).
    """

    def __init__(self, arrays: HeadArrays, dtype: torch.dtype = torch.float32) -> None:
        super().__init__()
        arrays.validate()
        self.arrays = arrays  # numpy view, kept for template preparation and export
        self.joint_names = tuple(arrays.joint_names)

        def buf(name: str, value: np.ndarray, kind: torch.dtype = dtype) -> None:
            self.register_buffer(name, torch.as_tensor(np.ascontiguousarray(value), dtype=kind))

        buf("v_template", arrays.v_template)
        buf("shapedirs", arrays.shapedirs)
        buf("exprdirs", arrays.exprdirs)
        buf("posedirs", arrays.posedirs)
        buf("J_regressor", arrays.J_regressor)
        buf("weights", arrays.weights)
        buf("faces", arrays.faces, torch.long)
        buf("parents", arrays.parents, torch.long)
        #: the same on the host: walking the kinematic chain reads it, and must not wait for the GPU
        self.parent_list = tuple(int(p) for p in arrays.parents)
        if arrays.uv_coords is not None:
            buf("uv_coords", arrays.uv_coords)
            buf("uv_faces", arrays.uv_faces, torch.long)
        else:
            self.uv_coords = None
            self.uv_faces = None
        self.regions = {k: v.copy() for k, v in arrays.regions.items()}

    @property
    def num_shape(self) -> int:
        return int(self.shapedirs.shape[2])

    @property
    def num_expression(self) -> int:
        return int(self.exprdirs.shape[2])

    @property
    def num_joints(self) -> int:
        return int(self.parents.shape[0])

    @property
    def num_vertices(self) -> int:
        return int(self.v_template.shape[0])

    def _batch(self, shape: Tensor | None, expression: Tensor | None, pose: Tensor | None) -> int:
        sizes = {t.shape[0] for t in (shape, expression, pose) if t is not None and t.dim() > 1}
        if len(sizes) > 1:
            sizes.discard(1)  # a batch of 1 broadcasts (one identity for many expressions)
        if len(sizes) > 1:
            raise ValueError(
                f"shape, expression and pose disagree on the batch size: {sorted(sizes)}"
            )
        return sizes.pop() if sizes else 1

    def _coefficients(self, value: Tensor | None, size: int, batch: int, name: str) -> Tensor:
        ref = self.v_template
        if value is None:
            return ref.new_zeros(batch, size)
        value = torch.as_tensor(value, dtype=ref.dtype, device=ref.device)
        if value.dim() == 1 or value.shape[0] == 1:
            value = value.reshape(1, -1).expand(batch, -1)
        if value.shape[1] > size:
            raise ValueError(f"{name} has {value.shape[1]} coefficients, the model has {size}")
        if value.shape[1] < size:  # fewer leading components: the rest are zero
            value = torch.cat([value, value.new_zeros(batch, size - value.shape[1])], dim=1)
        return value

    def articulate(
        self,
        shape: Tensor | None = None,
        expression: Tensor | None = None,
        pose: Tensor | None = None,
        rest_offsets: Tensor | None = None,
    ) -> tuple[Tensor, Tensor]:
        """Vertices ``(B, V, 3)`` and posed joints ``(B, J, 3)``.

        Args:
            shape: ``(B, S')`` or ``(S',)`` identity coefficients, ``S' <= num_shape``.
            expression: ``(B, E')`` or ``(E',)`` expression coefficients, ``E' <= num_expression``.
            pose: ``(B, J, 3)``, ``(B, 3 J)`` or ``(3 J,)`` axis-angle in FLAME joint order
                (root, neck, jaw, left eye, right eye).
            rest_offsets: ``(V, 3)`` or ``(B, V, 3)`` added to the rest vertices before
                blend shapes and skinning (the avatar's MLP offsets, eq. 1 of the paper).
        """
        B = self._batch(shape, expression, pose)
        coeffs = torch.cat(
            [
                self._coefficients(shape, self.num_shape, B, "shape"),
                self._coefficients(expression, self.num_expression, B, "expression"),
            ],
            dim=1,
        )
        dirs = torch.cat([self.shapedirs, self.exprdirs], dim=2)
        ref = self.v_template
        if pose is None:
            pose = ref.new_zeros(B, self.num_joints, 3)
        else:
            pose = torch.as_tensor(pose, dtype=ref.dtype, device=ref.device)
            if pose.dim() == 1 or pose.shape[0] == 1:
                pose = pose.reshape(1, -1).expand(B, -1)
            if pose.numel() != B * self.num_joints * 3:
                raise ValueError(
                    f"pose must hold {self.num_joints} x 3 axis-angle values per item, got {tuple(pose.shape)}"
                )
            pose = pose.reshape(B, self.num_joints, 3)
        v_template = self.v_template if rest_offsets is None else self.v_template + rest_offsets
        return lbs_math.lbs(
            coeffs,
            pose,
            v_template,
            dirs,
            self.posedirs,
            self.J_regressor,
            self.parent_list,
            self.weights,
        )

    def vertices(
        self,
        shape: Tensor | None = None,
        expression: Tensor | None = None,
        pose: Tensor | None = None,
        rest_offsets: Tensor | None = None,
    ) -> Tensor:
        """Posed vertices ``(B, V, 3)``; see :meth:`articulate`."""
        return self.articulate(shape, expression, pose, rest_offsets)[0]

    def forward(self, shape=None, expression=None, pose=None, rest_offsets=None) -> Tensor:
        return self.vertices(shape, expression, pose, rest_offsets)


def load_head_model(
    path: str | os.PathLike,
    uv: str | os.PathLike | None = None,
    masks: str | os.PathLike | None = None,
    *,
    num_shape: int | None = None,
    dtype: torch.dtype = torch.float32,
    atlas_cache: str | os.PathLike | None = None,
) -> HeadModel:
    """Load a FLAME-layout head model.

    Args:
        path: FLAME 2020 ``generic_model.pkl``, FLAME 2023 / 2023 Open ``.pkl``, or a
            FLAME-layout ``.npz`` (e.g. the stand-in head of ``diffhead make-offline-assets``).
        uv: ``head_template.obj`` or ``FLAME_texture.npz``. Without it, UVs stored in the
            model file (``vt``/``ft``) are used, else the head layout (FLAME topology) or an
            xatlas atlas (other meshes) is built once and cached beside the model (or in
            ``atlas_cache``); see :mod:`optimizer.head.uv`. One line on stderr says which.
        masks: ``FLAME_masks.pkl``. Without it the regions are derived geometrically
            (:func:`optimizer.head.regions.derive_regions`).
        num_shape: number of identity components, for files that do not say.
    """
    arrays = read_head_file(path, num_shape=num_shape)
    cache = Path(atlas_cache) if atlas_cache is not None else Path(path).parent
    return head_model_from_arrays(arrays, uv, masks, dtype=dtype, atlas_cache=cache)


def head_model_from_arrays(
    arrays: HeadArrays,
    uv: str | os.PathLike | None = None,
    masks: str | os.PathLike | None = None,
    *,
    dtype: torch.dtype = torch.float32,
    atlas_cache: str | os.PathLike | None = None,
) -> HeadModel:
    """:func:`load_head_model` for arrays already read (the built-in stand-in head is made in
    memory). ``atlas_cache`` is where an xatlas atlas is cached when neither ``uv`` nor the
    arrays give UVs (required then)."""
    # every file read before anything is built or written: a bad masks file is refused before
    # the UV atlas is built and cached beside the model
    masked = read_masks_file(masks, arrays.num_vertices) if masks is not None else {}
    if uv is not None:
        vt, ft = read_uv_file(uv, arrays.faces)
        arrays = arrays.replace(uv_coords=vt, uv_faces=ft)
        source = str(uv)
    elif arrays.uv_coords is None:
        if atlas_cache is None:
            raise ValueError(
                f"{arrays.source or 'head model'}: no UVs, and no folder to cache an atlas in"
            )
        vt, ft, source = default_uvs(arrays.v_template, arrays.faces, Path(atlas_cache))
        arrays = arrays.replace(uv_coords=vt, uv_faces=ft)
    else:
        source = "from the model file"
    # stderr: some CLI modes write JSON lines to stdout
    print(f"diffhead: UVs: {source}", file=sys.stderr)
    regions = {
        **derive_regions(arrays.v_template, arrays.faces),
        **masked,
    }  # the file's regions win
    return HeadModel(arrays.replace(regions=regions).validate(), dtype=dtype)

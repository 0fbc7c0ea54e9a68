"""The avatar's trainable parameters and its vertices (eq. 1 of the paper).

``V(psi, phi) = LBS(B(beta, psi, phi) + G_theta([T; C]))`` on the subdivided template:

- ``G_theta``: an MLP on each template vertex (its position concatenated with a feature
  ``c`` of ``d = 32``), 3 hidden layers of 128 with ReLU, output ``0.1 * tanh`` (metres);
- ``C``: per-vertex features, initialised ``N(0, 0.02^2)``;
- ``beta``: FLAME identity coefficients, initialised 0;
- ``T``: the ``512 x 512 x 4`` texture in Stable Diffusion's (scaled) latent space.

The enlargement of the template is a fixed offset added to ``G_theta``'s output, so at
initialisation the avatar is the enlarged template; the offset regulariser measures from the
un-enlarged base (``base_offsets``).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
from torch import Tensor, nn

from .head import HeadModel, Template

__all__ = ["AvatarConfig", "OffsetMLP", "Avatar"]


@dataclasses.dataclass
class AvatarConfig:
    feature_dim: int = 32
    hidden: int = 128
    layers: int = 3
    offset_scale: float = 0.1
    feature_init_std: float = 0.02
    texture_size: int = 512
    texture_channels: int = 4
    #: standard deviation of the initial latent texture (0 = a uniform latent)
    texture_init_std: float = 0.0


class OffsetMLP(nn.Module):
    """``G_theta``: ``(V, 3 + d) -> (V, 3)``, ``scale * tanh`` of a ReLU MLP."""

    def __init__(self, in_dim: int, hidden: int, layers: int, scale: float) -> None:
        super().__init__()
        dims = [in_dim] + [hidden] * layers
        blocks: list[nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:]):
            blocks += [nn.Linear(a, b), nn.ReLU()]
        blocks.append(nn.Linear(dims[-1], 3))
        self.net = nn.Sequential(*blocks)
        self.scale = scale

    def forward(self, x: Tensor) -> Tensor:
        return self.scale * torch.tanh(self.net(x))


class Avatar(nn.Module):
    """Template + parameters; ``vertices(expression, pose)`` is eq. 1."""

    def __init__(self, template: Template, config: AvatarConfig | None = None) -> None:
        super().__init__()
        self.config = config = config or AvatarConfig()
        self.template = template
        self.head = HeadModel(template.head)
        self.register_buffer("enlarge", torch.as_tensor(template.enlarge, dtype=torch.float32))
        self.register_buffer(
            "prior_weights", torch.as_tensor(template.prior_weights, dtype=torch.float32)
        )
        V = self.head.num_vertices
        self.mlp = OffsetMLP(
            3 + config.feature_dim, config.hidden, config.layers, config.offset_scale
        )
        self.features = nn.Parameter(torch.randn(V, config.feature_dim) * config.feature_init_std)
        self.beta = nn.Parameter(torch.zeros(self.head.num_shape))
        size, channels = config.texture_size, config.texture_channels
        self.texture = nn.Parameter(torch.randn(1, channels, size, size) * config.texture_init_std)

    # parameter groups: SDS updates the texture only; L_seg and L_geom the geometry only
    def geometry_parameters(self) -> list[nn.Parameter]:
        return [*self.mlp.parameters(), self.features, self.beta]

    def texture_parameters(self) -> list[nn.Parameter]:
        return [self.texture]

    @property
    def faces(self) -> Tensor:
        return self.head.faces

    def mlp_offsets(self) -> Tensor:
        """``G_theta([T; C])`` ``(V, 3)``: the learned offsets (without the enlargement)."""
        return self.mlp(torch.cat([self.head.v_template, self.features], dim=1))

    def rest_offsets(self) -> Tensor:
        """All offsets from the base template ``(V, 3)``: enlargement + ``G_theta``."""
        return self.enlarge + self.mlp_offsets()

    def vertices(self, expression: Tensor | None = None, pose: Tensor | None = None) -> Tensor:
        """Posed vertices ``(B, V, 3)`` for ``(B, E')`` expressions and ``(B, 5, 3)`` poses."""
        return self.head.vertices(
            self.beta[None], expression, pose, rest_offsets=self.rest_offsets()
        )

    def export_rig(self) -> dict[str, np.ndarray]:
        """FLAME-layout arrays of this avatar (beta and offsets baked into ``v_template``)."""
        with torch.no_grad():
            h = self.head
            shaped = (
                h.v_template
                + self.rest_offsets()
                + torch.einsum("k,vck->vc", self.beta, h.shapedirs)
            )
            return {
                "v_template": shaped.cpu().double().numpy(),
                "f": h.faces.cpu().numpy().astype(np.int64),
                "shapedirs": h.exprdirs.cpu().double().numpy(),
                "posedirs": h.posedirs.cpu().double().numpy(),
                "J_regressor": h.J_regressor.cpu().double().numpy(),
                "weights": h.weights.cpu().double().numpy(),
                "kintree_table": np.stack(
                    [h.parents.cpu().numpy(), np.arange(h.num_joints)]
                ).astype(np.int64),
                "vt": h.uv_coords.cpu().double().numpy(),
                "ft": h.uv_faces.cpu().numpy().astype(np.int64),
            }

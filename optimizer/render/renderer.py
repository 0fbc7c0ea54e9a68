"""The renders the optimiser needs, as one configured object.

- :meth:`Renderer.features`: the latent texture rasterised at ``render_size`` (512) and
  downsampled to ``latent_size`` (64) with an anti-aliased bilinear filter, as the paper
  does; also the coverage (alpha) at the latent size. Gradients reach the texture only.
- :meth:`Renderer.shading`: the textureless Lambert render (the shading cue), same sizes.
- :meth:`Renderer.silhouette`: the soft silhouette for the segmentation loss.
"""

from __future__ import annotations

import dataclasses

import torch
from torch import Tensor

from .camera import Camera
from .rasterize import MAX_CANDIDATES, CandidateBudget, Fragments, rasterize
from .shading import ShadingConfig, shade_lambert
from .silhouette import soft_silhouette
from .texture import downsample, interpolate, sample_texture

__all__ = ["RenderConfig", "Renderer", "Render", "SIGMA_PIXELS"]


#: the silhouette size at which ``RenderConfig.sigma`` is given: the paper's (its 64 x 64 latents)
SIGMA_PIXELS = 64


@dataclasses.dataclass
class RenderConfig:
    render_size: int = 512
    latent_size: int = 64
    #: the paper samples cameras at 0.7 m; it does not give the field of view. 30 degrees
    #: makes FLAME's 32 cm head and neck fill about 85 % of the frame height.
    fov: float = 30.0
    radius: float = 0.7
    #: the soft silhouette of L_seg: 64 (the paper's, sec. 3.1: "a soft silhouette mask M of the
    #: same resolution" as the 64 x 64 latents, upsampled to the masks in eq. 6), or "mask": at
    #: the reference masks' own resolution (``render_size``), no upsampling. At 64 px with the
    #: paper's sigma a face's soft edge is narrower than a pixel, so against finer binary masks
    #: the loss settles only where an edge lies midway between pixel centres: edges wander by up
    #: to half a 64 px pixel (about 3 mm on the head; docs/method.md, "L_seg at rest")
    silhouette_size: int | str = 64
    #: SoftRas's sigma (squared NDC units) at :data:`SIGMA_PIXELS`, the paper's 64 px
    #: silhouette (its value, Sec. 3.1 / PyTorch3D's). The rule for other sizes: a silhouette of
    #: S px uses ``sigma (64 / S)^2`` (:meth:`silhouette_sigma`), so that its soft edge spans
    #: the same number of pixels as the paper's. One constant at every size made the edge a
    #: quarter as wide at 32 px (a sixteenth at 16 px, where L_seg then had almost no gradient)
    #: and wider than the paper's at 128 or 512 px (docs/method.md, the soft edge's width)
    sigma: float = 1e-4
    faces_per_pixel: int = 75
    max_candidates: int = MAX_CANDIDATES
    #: the training loop's rasterisations: "fixed" = a candidate budget sized once, so no
    #: tensor size depends on the data and the host never waits for the GPU (about 2x the
    #: arithmetic: right on a GPU); "exact" = sized to each render (reads counts on the host:
    #: free on the CPU); "auto" = fixed on CUDA, exact elsewhere
    candidate_budget: str = "auto"
    #: a fixed budget is this many times the first render's count (the loop grows it, and
    #: redoes the iterations since its last check, should a render ever need more)
    budget_headroom: float = 1.5
    #: ``torch.compile`` the fixed-budget rasterisation and soft silhouette (static shapes:
    #: each compiles to one graph, far fewer kernel launches per iteration); eager otherwise
    compile: bool = False
    shading: ShadingConfig = dataclasses.field(default_factory=ShadingConfig)

    def __post_init__(self) -> None:
        if isinstance(self.shading, dict):
            self.shading = ShadingConfig(**self.shading)
        if isinstance(self.silhouette_size, str) and self.silhouette_size != "mask":
            raise ValueError(
                f'render.silhouette_size must be a size in pixels or "mask" (the reference masks\' '
                f"resolution, render.render_size), got {self.silhouette_size!r}"
            )
        for name in ("render_size", "latent_size", "silhouette_size"):
            value = getattr(self, name)
            if not isinstance(value, str) and value <= 0:
                raise ValueError(f"render.{name} must be positive, got {value}")
        if self.candidate_budget not in ("auto", "fixed", "exact"):
            raise ValueError(
                f"render.candidate_budget must be auto, fixed or exact, got {self.candidate_budget!r}"
            )
        if self.budget_headroom < 1.0:
            raise ValueError(
                f"render.budget_headroom must be at least 1, got {self.budget_headroom}"
            )
        if self.render_size % self.latent_size:
            raise ValueError(
                f"render.render_size ({self.render_size}) must be a multiple of "
                f"render.latent_size ({self.latent_size})"
            )

    def silhouette_sigma(self, size: int | None = None) -> float:
        """The soft silhouette's sigma at ``size`` px (default :attr:`silhouette_pixels`):
        ``sigma`` at :data:`SIGMA_PIXELS`, scaled by ``(SIGMA_PIXELS / size)^2``."""
        size = self.silhouette_pixels if size is None else int(size)
        return self.sigma * (SIGMA_PIXELS / size) ** 2

    @property
    def silhouette_pixels(self) -> int:
        """The soft silhouette's side in pixels: ``silhouette_size``, or with "mask" the reference
        masks' (``render_size``)."""
        return self.render_size if self.silhouette_size == "mask" else int(self.silhouette_size)


@dataclasses.dataclass
class Render:
    """An image at the latent size with its coverage."""

    image: Tensor  # (B, C, h, w)
    alpha: Tensor  # (B, 1, h, w) in [0, 1]: the downsampled coverage
    fragments: Fragments  # at render_size


class Renderer:
    def __init__(self, config: RenderConfig | None = None) -> None:
        self.config = config or RenderConfig()
        self._compiled: dict[str, object] = {}

    @property
    def size(self) -> int:
        """The side of its square renders in pixels (``render.render_size``)."""
        return self.config.render_size

    def _fixed(self, name: str, eager, budget: CandidateBudget | None):
        """The compiled ``eager`` for a sized budget when ``compile`` is on (the first call,
        which sizes the budget by reading a count, stays eager), else ``eager``."""
        if not self.config.compile or budget is None or budget.pairs is None:
            return eager
        if name not in self._compiled:
            self._compiled[name] = torch.compile(eager, dynamic=False)
        return self._compiled[name]

    def camera(self, azimuth, elevation=0.0, device=None, dtype=torch.float32) -> Camera:
        c = self.config
        return Camera.orbit(azimuth, elevation, c.radius, fov=c.fov, device=device, dtype=dtype)

    def rasterize(
        self,
        vertices: Tensor,
        faces: Tensor,
        camera: Camera,
        size: int | None = None,
        budget: CandidateBudget | None = None,
    ) -> Fragments:
        size = size or self.config.render_size
        fn = self._fixed("rasterize", rasterize, budget)
        return fn(
            vertices, faces, camera, size, max_candidates=self.config.max_candidates, budget=budget
        )

    def _downsampled(self, image: Tensor, fragments: Fragments, size: int) -> Render:
        alpha = fragments.mask.to(image.dtype)[:, None]
        return Render(downsample(image, size), downsample(alpha, size), fragments)

    def features(
        self,
        vertices: Tensor,
        faces: Tensor,
        uv_coords: Tensor,
        uv_faces: Tensor,
        texture: Tensor,
        camera: Camera,
        fragments: Fragments | None = None,
    ) -> Render:
        """Texture features ``(B, C, latent, latent)`` (zero where no face) and alpha.

        Fragments are detached from the geometry: the paper's hard rasterisation passes no
        gradient to the vertices, only to the texture.
        """
        if fragments is None:
            with torch.no_grad():
                fragments = self.rasterize(vertices.detach(), faces, camera)
        uv = interpolate(uv_coords, uv_faces, fragments)
        image = sample_texture(texture, uv) * fragments.mask[:, None].to(texture.dtype)
        return self._downsampled(image, fragments, self.config.latent_size)

    def shading(
        self,
        vertices: Tensor,
        faces: Tensor,
        camera: Camera,
        fragments: Fragments | None = None,
        size: int | None = None,
        light_follows_camera: bool = False,
    ) -> Render:
        """Grey Lambert image ``(B, 3, size, size)`` (default: the latent size) and alpha; with
        ``light_follows_camera`` the light turns with each camera (``shade_lambert``)."""
        with torch.no_grad():
            if fragments is None:
                fragments = self.rasterize(vertices.detach(), faces, camera)
            rotation = camera.view[:, :3, :3] if light_follows_camera else None
            image = shade_lambert(
                vertices.detach(), faces, fragments, self.config.shading, rotation
            )
        return self._downsampled(image, fragments, size or self.config.latent_size)

    def silhouette(
        self,
        vertices: Tensor,
        faces: Tensor,
        camera: Camera,
        size: int | None = None,
        budget: CandidateBudget | None = None,
    ) -> Tensor:
        """Soft silhouette ``(B, 1, size, size)``, differentiable in the vertices."""
        c = self.config
        fn = self._fixed("silhouette", soft_silhouette, budget)
        alpha = fn(
            vertices,
            faces,
            camera,
            size or c.silhouette_pixels,
            sigma=c.silhouette_sigma(size),
            faces_per_pixel=c.faces_per_pixel,
            max_candidates=c.max_candidates // 2,
            budget=budget,
        )
        return alpha[:, None]

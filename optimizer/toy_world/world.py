"""The miniature world: seeded draws of a head, rendered by our renderer, with a caption.

Image ``index`` of seed ``seed`` is drawn from ``numpy.random.default_rng([seed, index])``
(and a torch generator seeded from it for the expression prior and the background), so it is
the same in any batch and any order. A draw (:class:`Sample`) holds:

- the attributes and the caption (``attributes.py``);
- identity ``beta ~ N(0, 1)`` on all identity components; expression, jaw, neck and gaze
  from the training loop's talking-like prior (``train/sampling.py``, ``sample_prior``);
- the view: azimuth uniform over the circle with probability ``front_share`` (0.5) in the
  paper's ``[-30, 30]`` (the training loop's "full" mode), elevation uniform in
  ``elevation_range``; the camera of ``Renderer.camera`` (0.7 m, 30 degrees);
- the light: a direction in the camera's front hemisphere (towards the camera, jittered),
  ambient uniform in ``ambient_range``, diffuse = 1 - ambient;
- the background: the training distribution's own, ``draw_backgrounds`` (uniform colour or
  checkerboard of 15-25 px squares at the image size).

Colour images are ``albedo * (ambient + diffuse * max(0, n . l))`` with the procedural
texture (``texture.py``); the hat and the tall hat (``hat.py``) are black. Textureless ones are the shading cue
exactly (``shade_lambert``'s grey albedo, ambient and diffuse, its light fixed to the camera as
the full-circle runs use it: ``light_follows_camera``), hat included.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ..head.flame_file import HeadArrays
from ..head.model import HeadModel
from ..head.regions import derive_regions
from ..render import (
    RenderConfig,
    Renderer,
    ShadingConfig,
    composite,
    downsample,
    draw_backgrounds,
    interpolate,
    rasterize,
    render_backgrounds,
    sample_texture,
    vertex_normals,
)
from ..train.sampling import ExpressionPrior, sample_prior
from .attributes import HAIR_COLOURS, SKIN_COLOURS, Attributes, caption, draw_attributes
from .hat import Hat, build_hat, crown_margin
from .world_texture import UVSurface, grey_texture, skin_texture, uv_surface

__all__ = ["WorldConfig", "Sample", "ToyWorld", "standin_arrays"]

#: the hat's albedo: black (a little above zero so that its shading still shows its shape)
HAT_ALBEDO = 0.04


@dataclasses.dataclass
class WorldConfig:
    image_size: int = 128
    #: rasterise at ``supersample`` times the size and downsample (anti-aliased edges)
    supersample: int = 1
    texture_size: int = 256
    textureless_share: float = 0.2
    #: the share of draws wearing headwear, and of those the share wearing the tall hat
    hat_share: float = 0.5
    tall_hat_share: float = 0.5
    front_share: float = 0.5
    azimuth_range: tuple[float, float] = (-30.0, 30.0)
    elevation_range: tuple[float, float] = (-15.0, 30.0)
    ambient_range: tuple[float, float] = (0.25, 0.5)
    beta_std: float = 1.0
    #: the hat's thickness in metres; None: the enlarged template's crown margin (``hat.py``)
    hat_thickness: float | None = None
    #: the renderer's camera (its field of view and radius; the sizes are the world's)
    fov: float = RenderConfig.fov
    radius: float = RenderConfig.radius

    def __post_init__(self) -> None:
        if self.image_size <= 0 or self.image_size % 8:
            raise ValueError(
                f"toy world: image_size must be a positive multiple of 8 (the VAE's 8x), "
                f"got {self.image_size}"
            )
        if self.supersample < 1 or self.texture_size < 8:
            raise ValueError(
                f"toy world: supersample must be at least 1 and texture_size at least 8, got "
                f"{self.supersample} and {self.texture_size}"
            )
        for name in ("textureless_share", "hat_share", "tall_hat_share", "front_share"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"toy world: {name} must lie in [0, 1], got {getattr(self, name)}")


@dataclasses.dataclass
class Sample:
    """One draw of the world (module docstring). Angles in degrees."""

    index: int
    attributes: Attributes
    caption: str
    beta: np.ndarray  # (S,)
    expression: np.ndarray  # (E,)
    pose: np.ndarray  # (5, 3) axis-angle
    azimuth: float
    elevation: float
    light: np.ndarray  # (3,) unit, towards the light, in the camera's eye frame
    ambient: float
    texture_seed: int
    background_seed: int


def standin_arrays(seed: int = 0) -> HeadArrays:
    """The stand-in head (``head/standin.py``) as validated arrays with derived regions."""
    from ..head.standin import standin_head_arrays

    arrays = standin_head_arrays(seed)
    return arrays.replace(regions=derive_regions(arrays.v_template, arrays.faces)).validate()


class ToyWorld:
    """The generator: :meth:`sample` draws, :meth:`render` images."""

    def __init__(self, config: WorldConfig | None = None, arrays: HeadArrays | None = None) -> None:
        self.config = c = config or WorldConfig()
        self.arrays = arrays if arrays is not None else standin_arrays()
        self.head = HeadModel(self.arrays)
        self.margin = crown_margin(self.arrays) if c.hat_thickness is None else None
        self.hat: Hat = build_hat(
            self.arrays, c.hat_thickness if c.hat_thickness is not None else self.margin
        )
        self.renderer = Renderer(
            RenderConfig(
                render_size=c.image_size,
                latent_size=c.image_size // 8 or 1,
                fov=c.fov,
                radius=c.radius,
            )
        )
        self.surface: UVSurface = uv_surface(self.arrays, c.texture_size)
        F_head = len(self.head.faces)
        self.num_head_faces = F_head
        self.faces = torch.cat([self.head.faces, self.hat.faces + self.head.num_vertices])
        # hat faces read UV 0: their albedo is set to the hat's, never sampled
        self.uv_faces = torch.cat([self.head.uv_faces, torch.zeros_like(self.hat.faces)])
        self.prior = ExpressionPrior()

    # -- draws ------------------------------------------------------------------------------
    def sample(self, seed: int, index: int, held_out: Attributes | None = None) -> Sample:
        """Draw ``index`` of ``seed``; ``held_out`` replaces the drawn attributes (evaluation
        of combinations the training draws never give; everything else is drawn as usual)."""
        c = self.config
        rng = np.random.default_rng([seed, index])
        attributes = draw_attributes(rng, c.textureless_share, c.hat_share, c.tall_hat_share)
        if held_out is not None:
            attributes = held_out
        text = caption(attributes, rng)
        beta = rng.normal(size=self.head.num_shape) * c.beta_std
        generator = torch.Generator().manual_seed(int(rng.integers(2**62)))
        expression, pose = sample_prior(self.prior, self.head.num_expression, 1, generator)
        lo, hi = c.azimuth_range
        azimuth = (
            rng.uniform(lo, hi) if rng.random() < c.front_share else rng.uniform(-180.0, 180.0)
        )
        elevation = rng.uniform(*c.elevation_range)
        light = np.array([0.0, 0.3, 1.0]) + rng.normal(size=3) * np.array([0.6, 0.4, 0.2])
        light[2] = abs(light[2])
        light /= np.linalg.norm(light)
        ambient = rng.uniform(*c.ambient_range)
        return Sample(
            index,
            attributes,
            text,
            beta,
            expression[0].numpy(),
            pose[0].numpy(),
            float(azimuth),
            float(elevation),
            light,
            float(ambient),
            int(rng.integers(2**62)),
            int(rng.integers(2**62)),
        )

    # -- rendering --------------------------------------------------------------------------
    def albedo(self, sample: Sample, skin_rgb=None) -> np.ndarray:
        """``(3, T, T)`` the sample's texture: its skin (or ``skin_rgb``, a colour no caption
        names) and hair, or grey when textureless."""
        a = sample.attributes
        if a.textureless:
            return grey_texture(self.surface, ShadingConfig().albedo)
        hair = HAIR_COLOURS.get(a.hair)  # None: bald
        skin = SKIN_COLOURS[a.skin] if skin_rgb is None else skin_rgb
        return skin_texture(self.surface, skin, hair, np.random.default_rng(sample.texture_seed))

    def geometry(self, samples: list[Sample]) -> tuple[Tensor, Tensor]:
        """Posed head and hat vertices ``(B, V + H, 3)`` (the hat collapsed where not worn) and
        their normals ``(B, V + H, 3)`` (the hat's are its scalp's)."""
        beta = torch.as_tensor(np.stack([s.beta for s in samples]), dtype=torch.float32)
        expression = torch.as_tensor(np.stack([s.expression for s in samples]), dtype=torch.float32)
        pose = torch.as_tensor(np.stack([s.pose for s in samples]), dtype=torch.float32)
        with torch.no_grad():
            head = self.head.vertices(beta, expression, pose)
            normals = vertex_normals(head, self.head.faces)
            worn = torch.tensor([s.attributes.headwear != "none" for s in samples])
            tall = torch.tensor([s.attributes.headwear == "tall hat" for s in samples])
            hat = self.hat.vertices(head, normals, worn, tall)
        return torch.cat([head, hat], 1), torch.cat([normals, normals[:, self.hat.vertex_map]], 1)

    @torch.no_grad()
    def render(
        self,
        samples: list[Sample],
        backgrounds: Tensor | None = None,
        skin_rgb: list | None = None,
    ) -> dict[str, Tensor]:
        """Images of ``samples``: ``image`` ``(B, 3, S, S)`` in [0, 1] over the background,
        ``alpha`` ``(B, 1, S, S)``, ``albedo`` ``(B, 3, S, S)`` (unshaded, 0 off the head),
        ``hat`` ``(B, 1, S, S)`` the hat's coverage, and the fragments at the rasterised size
        (``supersample`` x ``S``). ``backgrounds`` ``(B, 3, S', S')`` replace the drawn ones
        (resized to the rasterised size); ``skin_rgb``, per sample an RGB or None, replaces the
        named skin colour (the segmenter's training, ``segmenter.py``)."""
        c = self.config
        size = c.image_size * c.supersample
        vertices, normals = self.geometry(samples)
        camera = self.renderer.camera([s.azimuth for s in samples], [s.elevation for s in samples])
        fragments = rasterize(vertices, self.faces, camera, size)
        mask = fragments.mask[:, None].float()
        on_hat = (fragments.face_id >= self.num_head_faces)[:, None].float()
        skins = skin_rgb if skin_rgb is not None else [None] * len(samples)
        textures = torch.as_tensor(np.stack([self.albedo(s, k) for s, k in zip(samples, skins)]))
        uv = interpolate(self.head.uv_coords, self.uv_faces, fragments)
        albedo = sample_texture(textures, uv)
        albedo = albedo * (1 - on_hat) + HAT_ALBEDO * on_hat
        textureless = torch.tensor([s.attributes.textureless for s in samples])[:, None, None, None]
        albedo = torch.where(textureless & (on_hat > 0), ShadingConfig().albedo, albedo)
        n = F.normalize(interpolate(normals, self.faces, fragments), dim=-1, eps=1e-20)
        shading = self._shading(samples, camera.view[:, :3, :3], n)
        image = albedo * shading * mask
        if backgrounds is not None:
            background = F.interpolate(backgrounds.float(), size=(size, size), mode="nearest")
        else:
            background = torch.cat(
                [
                    render_backgrounds(
                        draw_backgrounds(
                            1, torch.Generator().manual_seed(s.background_seed % (2**63))
                        ),
                        size,
                        size,
                    )
                    for s in samples
                ]
            )
        image = composite(image, mask, background)
        return {
            "image": downsample(image, c.image_size).clamp(0, 1),
            "alpha": downsample(mask, c.image_size),
            "albedo": downsample(albedo * mask, c.image_size),
            "hat": downsample(on_hat, c.image_size),
            "fragments": fragments,
        }

    def _shading(self, samples: list[Sample], view_rotation: Tensor, n: Tensor) -> Tensor:
        """``(B, 1, H, W)`` ``ambient + diffuse max(0, n . l)``: the sample's light in its camera
        frame (turned to the world), or when textureless the shading cue's light read in the
        camera's frame (``shade_lambert`` with ``view_rotation``)."""
        cue = ShadingConfig()
        lights, ambient, diffuse = [], [], []
        for s, R in zip(samples, view_rotation):
            if s.attributes.textureless:
                l = torch.tensor(cue.light_direction, dtype=torch.float32)
                lights.append(R.T @ (l / l.norm()))
                ambient.append(cue.ambient)
                diffuse.append(cue.diffuse)
            else:
                lights.append(R.T @ torch.as_tensor(s.light, dtype=torch.float32))  # eye -> world
                ambient.append(s.ambient)
                diffuse.append(1 - s.ambient)
        l = torch.stack(lights)
        lambert = torch.einsum("bhwc,bc->bhw", n, l).clamp(min=0)[:, None]
        a = torch.tensor(ambient)[:, None, None, None]
        d = torch.tensor(diffuse)[:, None, None, None]
        return a + d * lambert

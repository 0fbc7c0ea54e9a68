"""The soft silhouette's sigma follows its pixel size: L_seg trims alike at every size.

The paper gives sigma for its 64 px silhouette; ``RenderConfig.silhouette_sigma`` scales it by
``(64 / S)^2`` for a silhouette of S px, so its soft edge spans the paper's number of pixels.
The check is the trimming response, the paper's geometry step at its simplest: the stand-in
head's enlarged template with free per-vertex offsets, reference masks of the *base* outline
("trim everything": the hard silhouette at 128 px, as the toy preset's masks), L_seg alone,
Adam. After a fixed number of steps the crown's remaining height, as a share of the enlarged
margin, must agree across 16, 32, 64 and 128 px. With one sigma at every size (the rule
before) a 16 px silhouette barely trims. Measured 2026-12-24 with this test's 5 views, 60 steps
at lr 1e-3: the crown at 16 %, 3 %, -10 % and -5 % of the margin at 16, 32, 64 and 128 px, and
at 109 % at 16 px with one sigma; with 9 views, 5 %, -15 %, -10 %, -5 %, and with one sigma
107 % (16 px) and 95 % (32 px). Below 0: trimmed a little inside the base's crown, since the
soft silhouette is fatter than the hard outline.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from optimizer.head.template import prepare_template
from optimizer.render import RenderConfig, Renderer
from optimizer.render.renderer import SIGMA_PIXELS
from optimizer.render.silhouette import soft_silhouette
from optimizer.toy_world.world import standin_arrays
from optimizer.train.losses import segmentation_loss

MASK_PIXELS = 128
AZIMUTHS = [-30.0, -15.0, 0.0, 15.0, 30.0]
STEPS, LR = 60, 1e-3


@pytest.fixture(scope="module")
def template():
    t = prepare_template(standin_arrays())
    eyes = torch.as_tensor(t.head.regions["eyeballs"])
    base = torch.as_tensor(t.base_vertices, dtype=torch.float32)
    enlarged = torch.as_tensor(t.enlarged_vertices, dtype=torch.float32)
    return torch.as_tensor(t.head.faces), base, enlarged, eyes


def crown_share(template, size: int, sigma: float | None = None) -> float:
    """The crown's height above the base's after the trimming steps, as a share of the
    enlarged margin; ``sigma`` None: the rule's (``silhouette_sigma``)."""
    faces, base, enlarged, eyes = template
    renderer = Renderer(
        RenderConfig(render_size=MASK_PIXELS, latent_size=MASK_PIXELS // 8, silhouette_size=size)
    )
    camera = renderer.camera(AZIMUTHS)
    n = len(AZIMUTHS)
    with torch.no_grad():
        masks = renderer.rasterize(base[None].expand(n, -1, -1), faces, camera, MASK_PIXELS).mask
    offsets = torch.zeros_like(enlarged, requires_grad=True)
    optimiser = torch.optim.Adam([offsets], lr=LR)
    sigma = renderer.config.silhouette_sigma() if sigma is None else sigma
    for _ in range(STEPS):
        vertices = (enlarged + offsets)[None].expand(n, -1, -1)
        loss = segmentation_loss(
            masks, soft_silhouette(vertices, faces, camera, size, sigma=sigma)[:, None]
        )
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    crown = base[~eyes, 1].max()
    margin = enlarged[~eyes, 1].max() - crown
    return float(((enlarged + offsets).detach()[~eyes, 1].max() - crown) / margin)


def test_the_rule_keeps_the_papers_sigma_at_64_px():
    config = RenderConfig()
    assert SIGMA_PIXELS == 64 and config.silhouette_size == 64
    assert config.silhouette_sigma() == config.sigma == 1e-4  # the paper preset, unchanged
    assert config.silhouette_sigma(16) == pytest.approx(16e-4)
    assert config.silhouette_sigma(128) == pytest.approx(0.25e-4)


def test_lseg_trims_alike_at_every_silhouette_size(template):
    shares = {size: crown_share(template, size) for size in (16, 32, 64, 128)}
    before = crown_share(template, 16, sigma=RenderConfig().sigma)  # one sigma at every size
    print(
        "crown after trimming, share of the margin: "
        + ", ".join(f"{s} px {100 * v:.0f} %" for s, v in shares.items())
        + f"; one sigma at 16 px: {100 * before:.0f} %"
    )
    trimmed = np.array([1 - v for v in shares.values()])
    assert (trimmed > 0.5).all()  # each size trims the crown by more than half the margin
    assert trimmed.max() / trimmed.min() < 1.5  # and the sizes agree within a factor 1.5
    assert 1 - before < 0.5 * trimmed.min()  # the old rule: 16 px barely trims (it fails the above)

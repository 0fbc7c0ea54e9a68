"""The toy world (issue 25): seeded draws, held-out combinations, the hat as geometry, the
named colours, captions, and the textureless renders as the shading cue."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from optimizer.render import ShadingConfig, rasterize, shade_lambert
from optimizer.toy_world import (
    HAIR_COLOURS,
    HELD_OUT,
    SKIN_COLOURS,
    Attributes,
    ToyWorld,
    WorldConfig,
    caption_words,
    draw_attributes,
    is_held_out,
)
from optimizer.toy_world.attributes import HAIR, HEADWEAR, WORLD_WORDS, caption


@pytest.fixture(scope="module")
def world():
    return ToyWorld()


def _posed(world, attributes, azimuth=0.0, elevation=0.0, index=3):
    """Draw ``index`` of seed 0 with these attributes, seen from this view."""
    sample = world.sample(0, index, held_out=attributes)
    return dataclasses.replace(sample, azimuth=azimuth, elevation=elevation)


def test_images_are_determined_by_seed_and_index(world):
    a = world.render([world.sample(7, i) for i in range(3)])["image"]
    fresh = ToyWorld()
    assert torch.equal(
        fresh.render([fresh.sample(7, i) for i in range(3)])["image"], a
    )  # bit for bit
    b = fresh.render([fresh.sample(7, 2)])[
        "image"
    ]  # one image alone: the same up to float rounding
    assert torch.allclose(a[2], b[0], atol=1e-4)
    assert [world.sample(7, i).caption for i in range(20)] == [
        world.sample(7, i).caption for i in range(20)
    ]
    other = world.render([world.sample(8, 2)])["image"]
    assert (other[0] - a[2]).abs().mean() > 0.02  # another seed is another image


def test_held_out_combinations_are_never_drawn():
    rng = np.random.default_rng(0)
    draws = [draw_attributes(rng) for _ in range(6000)]
    coloured = [d for d in draws if not d.textureless]
    assert not [d for d in coloured if is_held_out(d.skin, d.headwear, d.hair)]
    # every value is still drawn on its own, and every pattern excludes something real
    assert {d.skin for d in coloured} == set(SKIN_COLOURS)
    assert {d.hair for d in coloured} == set(HAIR)
    assert {d.headwear for d in coloured} == set(HEADWEAR)
    combos = {(s, h, r) for s in SKIN_COLOURS for h in HEADWEAR for r in HAIR}
    for pattern in HELD_OUT:
        assert any(all(p is None or p == v for p, v in zip(pattern, c)) for c in combos), pattern
    assert ("purple", "hat", "bald") not in {(d.skin, d.headwear, d.hair) for d in coloured}
    # the other allowed combinations are all drawn
    allowed = {c for c in combos if not is_held_out(*c)}
    assert {(d.skin, d.headwear, d.hair) for d in coloured} == allowed


def test_the_world_sampler_never_draws_held_out(world):
    for i in range(400):
        a = world.sample(1, i).attributes
        assert a.textureless or not is_held_out(a.skin, a.headwear, a.hair), (i, a)


def test_the_hat_is_black_geometry_where_the_hat_mesh_rasterises(world):
    wearing = _posed(world, Attributes("yellow", "hat", "bald"), azimuth=20.0, elevation=10.0)
    bare = dataclasses.replace(wearing, attributes=Attributes("yellow", "none", "bald"))
    out = world.render([wearing, bare])
    fragments = out["fragments"]
    on_hat = fragments.face_id[0] >= world.num_head_faces
    assert on_hat.sum() > 300  # the top of the head at 128 px
    assert not (
        fragments.face_id[1] >= world.num_head_faces
    ).any()  # a hat not worn never rasterises
    # black where the hat is, skin where it is not worn
    hat_rgb = out["image"][0][:, on_hat]
    assert hat_rgb.max() < 0.1
    assert out["image"][1][:, on_hat].mean(1)[0] > 0.3  # yellow skin: red channel high
    # those pixels are where the hat mesh alone rasterises, at its own depth; where it
    # rasterises but is not seen, the head is in front (the inside of the shell at the back,
    # seen through the open brim, lies behind the face)
    vertices, _ = world.geometry([wearing])
    hat_only = rasterize(
        vertices[:, world.head.num_vertices :],
        world.hat.faces,
        world.renderer.camera(wearing.azimuth, wearing.elevation),
        world.config.image_size,
    )
    alone = hat_only.mask[0]
    assert not (on_hat & ~alone).any()
    depth, alone_depth = fragments.depth[0], hat_only.depth[0]
    assert torch.allclose(depth[on_hat], alone_depth[on_hat], atol=1e-6)
    hidden = alone & ~on_hat
    assert (depth[hidden] < alone_depth[hidden]).all()
    # the hat adds to the silhouette: geometry, not paint
    with_hat, without = fragments.mask[0], fragments.mask[1]
    assert not (without & ~with_hat).any()
    assert (with_hat & ~without).sum() > 0


def test_the_hat_is_sized_to_the_enlarged_templates_crown_margin(world):
    # the stand-in's margin is the hat's thickness; its crown rings are spaced (CROWN_POWER) so
    # that it is FLAME's (3.0 cm on the real topology, next test), not the 0.6 cm of uniform rings
    assert world.margin == pytest.approx(0.0297, abs=0.001)
    assert world.hat.thickness == world.margin
    head_top = world.arrays.v_template[:, 1].max()
    vertices, _ = world.geometry([_posed(world, Attributes("red", "hat", "bald"))])
    # neutral identity (beta drawn, so compare with the posed head's own top)
    posed_head = vertices[0, : world.head.num_vertices, 1].max()
    hat_top = vertices[0, world.head.num_vertices :, 1].max()
    assert float(hat_top - posed_head) == pytest.approx(world.margin, rel=0.25)
    assert head_top > 0.1


def test_the_tall_hat_stands_two_margins_above_the_crown_and_keeps_the_hats_brim(world):
    # the enlarged template cannot hold it: only geometry that grows can wear it
    sample = _posed(world, Attributes("red", "tall hat", "bald"))
    hat_sample = dataclasses.replace(sample, attributes=Attributes("red", "hat", "bald"))
    vertices, _ = world.geometry([sample, hat_sample])
    V = world.head.num_vertices
    head_top = vertices[0, :V, 1].max()
    tall_top, hat_top = vertices[0, V:, 1].max(), vertices[1, V:, 1].max()
    assert float(tall_top - head_top) == pytest.approx(2 * world.margin, rel=0.1)
    assert float(tall_top - hat_top) > 0.8 * world.margin
    # at the brim (rise near 0) the two shells coincide (within rise x margin)
    brim = world.hat.rise < 1e-3
    assert brim.any()
    assert torch.allclose(vertices[0, V:][brim], vertices[1, V:][brim], atol=1e-4)
    # the tall hat's renders are black where it rasterises, as the hat's
    out = world.render([sample])
    on_hat = out["fragments"].face_id[0] >= world.num_head_faces
    assert out["image"][0][:, on_hat].max() < 0.1


def test_the_standins_crown_margin_is_flames(flame_partial_arrays):
    from optimizer.toy_world.hat import crown_margin
    from optimizer.toy_world.world import standin_arrays

    flame, standin = crown_margin(flame_partial_arrays), crown_margin(standin_arrays())
    assert flame == pytest.approx(0.030, abs=0.002)
    assert standin == pytest.approx(flame, rel=0.1), (standin, flame)


@pytest.mark.parametrize("skin", sorted(SKIN_COLOURS))
def test_each_colours_face_is_its_named_colour(world, skin):
    sample = _posed(world, Attributes(skin, "none", "bald"), azimuth=10.0)
    out = world.render([sample])
    fragments = out["fragments"]
    face_faces = torch.as_tensor(world.arrays.regions["face"][world.arrays.faces].all(1))
    face_id = fragments.face_id[0]
    on_face = (face_id >= 0) & face_faces[face_id.clamp(min=0)] & (face_id < world.num_head_faces)
    assert on_face.sum() > 500
    named = torch.tensor(SKIN_COLOURS[skin])
    albedo = out["albedo"][0][:, on_face].mean(1)
    assert (albedo - named).abs().max() < 0.1, (skin, albedo, named)
    # the shaded face's chromaticity is nearer its own colour than any other
    shaded = out["image"][0][:, on_face].mean(1)
    chroma = shaded / shaded.sum()
    distances = {
        name: float((chroma - torch.tensor(rgb) / sum(rgb)).norm())
        for name, rgb in SKIN_COLOURS.items()
    }
    assert min(distances, key=distances.get) == skin, distances


def test_hair_colours_the_scalp_only(world):
    for hair in HAIR_COLOURS:
        sample = _posed(
            world, Attributes("blue", "none", hair), azimuth=180.0
        )  # the back of the head
        bald = dataclasses.replace(sample, attributes=Attributes("blue", "none", "bald"))
        back, back_bald = (world.render([s])["albedo"][0] for s in (sample, bald))
        covered = back_bald.sum(0) > 0
        changed = (back - back_bald).abs().sum(0) > 0.2
        assert changed.sum() > 0.2 * covered.sum()
        assert (back[:, changed].mean(1) - torch.tensor(HAIR_COLOURS[hair])).abs().max() < 0.15
        front, front_bald = (
            world.render([dataclasses.replace(s, azimuth=0.0)])["albedo"][0] for s in (sample, bald)
        )
        # the face keeps its colour (the hair is on the scalp)
        assert ((front - front_bald).abs().sum(0) > 0.2).float().mean() < 0.1


def test_captions_name_exactly_the_drawn_attributes():
    rng = np.random.default_rng(3)
    texts = set()
    for _ in range(3000):
        a = draw_attributes(rng)
        text = caption(a, rng)
        texts.add(text)
        named = caption_words(text)
        assert named["headwear"] == a.headwear, text
        assert named["textureless"] == a.textureless, text
        if a.textureless:
            assert named["skin"] is None and named["hair"] is None, text
        else:
            assert named["skin"] == a.skin and named["hair"] == a.hair, text
        assert set(text.split()) <= set(WORLD_WORDS), text
    assert len(texts) > 200  # paraphrase: templates, hat wordings, phrase order
    assert "a photo of the face of a bald blue person wearing a hat" in texts
    assert "a photo of the face of a bald blue person wearing a tall hat" in texts


def test_textureless_renders_are_the_shading_cue(world):
    sample = _posed(
        world, Attributes("red", "none", "bald", textureless=True), azimuth=-40.0, elevation=5.0
    )
    out = world.render([sample])
    fragments = out["fragments"]
    vertices, _ = world.geometry([sample])
    head = vertices[:, : world.head.num_vertices]
    camera = world.renderer.camera(sample.azimuth, sample.elevation)
    cue = shade_lambert(head, world.head.faces, fragments, ShadingConfig(), camera.view[:, :3, :3])
    covered = fragments.mask[0]
    assert torch.allclose(out["image"][0][:, covered], cue[0][:, covered], atol=1e-5)
    assert (
        caption_words(sample.caption)["textureless"]
        and caption_words(sample.caption)["skin"] is None
    )


@pytest.mark.parametrize(
    "bad, message",
    [
        (dict(image_size=100), "multiple of 8"),
        (dict(hat_share=1.5), "hat_share"),
        (dict(supersample=0), "supersample"),
    ],
)
def test_bad_world_settings_are_refused_with_one_line(bad, message):
    with pytest.raises(ValueError, match=message):
        WorldConfig(**bad)

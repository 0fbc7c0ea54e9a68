"""The measurement's CLIP-free measures (``toy_world/measure.py``) against independent
references: the face colour against a texel-by-texel raster of the face's UV triangles, the
crown height against the template's own and enlarged crowns."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from PIL import Image

from diffhead_formats.bundle import read_bundle
from optimizer.toy_world.attributes import Attributes, caption_words
from optimizer.toy_world.measure import (
    _template_crown,
    crown_and_eyes,
    crown_height,
    face_colour,
    plan,
    world_prompt,
)


def _copy(bundle, tmp_path):
    out = tmp_path / "bundle"
    shutil.copytree(bundle, out)
    return out


def _texel_raster_mean(b, texture: np.ndarray) -> np.ndarray:
    """Mean texel colour over the texels whose centres lie in a face-region UV triangle (each
    texel counted once per triangle that holds it, triangle by triangle)."""
    from optimizer.head.regions import derive_regions

    v, f, vt, ft = b.rig["v_template"], b.rig["f"], b.rig["vt"], b.rig["ft"]
    face = derive_regions(v, f)["face"][f].all(1)
    H, W = texture.shape[:2]
    total, count = np.zeros(3), 0
    for tri in vt[ft[face]]:
        px = np.stack([tri[:, 0] * W - 0.5, (1 - tri[:, 1]) * H - 0.5], 1)
        lo, hi = np.floor(px.min(0)).astype(int), np.ceil(px.max(0)).astype(int)
        xs, ys = np.meshgrid(
            np.arange(max(lo[0], 0), min(hi[0], W - 1) + 1),
            np.arange(max(lo[1], 0), min(hi[1], H - 1) + 1),
        )
        p = np.stack([xs.ravel(), ys.ravel()], 1).astype(float)
        a, bb, c = px
        d = (bb[1] - c[1]) * (a[0] - c[0]) + (c[0] - bb[0]) * (a[1] - c[1])
        if abs(d) < 1e-12:
            continue
        l1 = ((bb[1] - c[1]) * (p[:, 0] - c[0]) + (c[0] - bb[0]) * (p[:, 1] - c[1])) / d
        l2 = ((c[1] - a[1]) * (p[:, 0] - c[0]) + (a[0] - c[0]) * (p[:, 1] - c[1])) / d
        inside = (l1 >= 0) & (l2 >= 0) & (1 - l1 - l2 >= 0)
        total += texture[p[inside, 1].astype(int), p[inside, 0].astype(int)].sum(0)
        count += int(inside.sum())
    return total / count


def test_face_colour_is_the_textures_mean_over_the_face(smoke_bundle, tmp_path):
    bundle = _copy(smoke_bundle, tmp_path)
    b = read_bundle(bundle)
    size = 256
    # a smooth texture: R ramps with u, G with v, B constant (the two means agree where the
    # texture is smooth; a per-texel noise would not average the same over so few texels)
    u, v = np.meshgrid((np.arange(size) + 0.5) / size, 1 - (np.arange(size) + 0.5) / size)
    texture = np.stack([u, v, np.full_like(u, 0.3)], -1)
    Image.fromarray((texture * 255 + 0.5).astype(np.uint8)).save(b.texture_png)
    measured = np.array(face_colour(bundle)["rgb"])
    reference = _texel_raster_mean(b, np.asarray(Image.open(b.texture_png), np.float64) / 255)
    assert np.abs(measured - reference).max() < 0.02, (measured, reference)
    # a uniform texture is its own colour, and the nearest named colour is found
    Image.fromarray(np.full((size, size, 3), (31, 71, 224), np.uint8)).save(b.texture_png)
    result = face_colour(bundle)
    assert (
        np.allclose(result["rgb"], np.array([31, 71, 224]) / 255, atol=1e-6)
        and result["nearest"] == "blue"
    )


def test_crown_height_reads_the_template_crowns(smoke_bundle, tmp_path):
    from optimizer.bundle.writer import write_bundle
    from optimizer.head.template import prepare_template
    from optimizer.toy_world.world import standin_arrays

    b = read_bundle(smoke_bundle)
    template = prepare_template(standin_arrays())
    base, margin, _ = _template_crown()
    assert margin == pytest.approx(0.0297, abs=0.001)
    for name, vertices, share in (
        ("base", template.base_vertices, 0.0),
        ("enlarged", template.enlarged_vertices, 1.0),
    ):
        rig = {**b.rig, "v_template": vertices.astype(b.rig["v_template"].dtype)}
        out = write_bundle(
            tmp_path / name,
            b.meta,
            rig,
            np.asarray(Image.open(b.texture_png).convert("RGB")),
            b.texture_latent,
        )
        assert crown_height(out) / margin == pytest.approx(share, abs=0.01), name
        # a head moved as a whole keeps its crown above the eyes, and the move is read
        moved = {**rig, "v_template": rig["v_template"] + np.array([0.0, -0.05, 0.0])}
        shifted = write_bundle(
            tmp_path / f"{name}-moved",
            b.meta,
            moved,
            np.asarray(Image.open(b.texture_png).convert("RGB")),
            b.texture_latent,
        )
        crown, above_eyes, eye_shift = crown_and_eyes(shifted)
        _, still_above_eyes, still_eye_shift = crown_and_eyes(out)
        assert crown / margin == pytest.approx(share - 0.05 / margin, abs=0.01), name
        assert above_eyes == pytest.approx(still_above_eyes, abs=1e-4), name
        assert eye_shift == pytest.approx(still_eye_shift - 0.05, abs=1e-4), name
        if name == "base":
            assert abs(still_above_eyes) < 1e-4 and abs(still_eye_shift) < 1e-4


def test_the_plan_names_its_prompts_as_captions():
    runs = plan((0, 1))
    assert len([r for r in runs if r.group == "main"]) == 12
    assert {r.group for r in runs} >= {"main", "no_seg", "no_schedule", "no_shading", "csd", "nfsd"}
    words = caption_words(
        "a photo of the face of " + world_prompt(Attributes("purple", "hat", "bald"))
    )
    assert words == {"skin": "purple", "hair": "bald", "headwear": "hat", "textureless": False}
    assert len({r.name for r in runs}) == len(runs)


def test_the_geometry_plan_and_its_summary_on_hand_made_rows():
    from optimizer.toy_world.measure import (
        GEOMETRY_PROMPTS,
        geometry_markdown,
        hat_above_bald,
        summarise,
    )

    runs = plan((0, 1), prompts=GEOMETRY_PROMPTS, groups=("main", "no_seg"))
    assert len([r for r in runs if r.group == "main"]) == 24  # 4 colours x 3 headwear x 2 seeds
    assert {r.attributes.headwear for r in runs if r.group == "no_seg"} == {"tall hat"}
    assert len([r for r in runs if r.group == "no_seg"]) == 8
    # a variant of the method (beyond the paper) runs every prompt, as main does
    anchored = plan((0, 1), prompts=GEOMETRY_PROMPTS, groups=("anchor",))
    assert len(anchored) == 24 and {r.attributes.headwear for r in anchored} == {
        "none",
        "hat",
        "tall hat",
    }
    shares = {"tall hat": 1.8, "hat": 1.0, "none": 0.2}
    rows = [
        {
            "group": r.group,
            "seed": r.seed,
            "attributes": {
                "skin": r.attributes.skin,
                "headwear": r.attributes.headwear,
                "hair": "bald",
            },
            # red's hat stands only 0.3 above its bald head at seed 1
            "crown_share": shares[r.attributes.headwear]
            - (
                0.5
                if (r.attributes.skin, r.attributes.headwear, r.seed) == ("red", "hat", 1)
                else 0
            ),
            "crown_above_eyes_share": shares[r.attributes.headwear],
            "eye_shift_m": 0.0,
            "r_precision": {"color": 0.5, "geo": 0.0},
            "colour_correct": True,
            "colour_movement": 0.1,
            "face_colour": {"distances": {r.attributes.skin: 0.2}},
            "back_colour": {"distances": {r.attributes.skin: 0.5}},
        }
        for r in runs
    ]
    by_seed = hat_above_bald([r for r in rows if r["group"] == "main"])
    assert by_seed["0"]["pairs"] == 4 and len(by_seed["0"]["above"]) == 4
    assert sorted(by_seed["1"]["above"]) == ["blue", "green", "orange"]
    groups = summarise(rows)
    assert groups["main"]["crown_above_eyes"] == {"tall hat": 1.8, "hat": 1.0, "none": 0.2}
    table = geometry_markdown({"groups": groups, "rows": rows})
    assert "| main | 24 | 180 % / 100 % / 20 % |" in table
    assert "| 4/4, 3/4 / 4/4, 4/4 |" in table  # red's hat at seed 1 by the crown, from the eyes


def test_another_worlds_folder_runs_the_toy_preset_at_its_own_sizes(tmp_path):
    """`toy-world measure --model DIR` with a finer world's folder (``toy-world train --world
    fine``): the generate command takes the folder's segmenter and its image size for the
    renders, latents, texture and bake, also for a group of another preset (quality), whose
    toy sizes come first; the shipped world's size adds no sizes."""
    import json

    from optimizer.toy_world.measure import Run, _generate_command
    from optimizer.train.config import build_config

    fine = tmp_path / "fine"
    (fine / "segmenter").mkdir(parents=True)
    (fine / "toy_world.json").write_text(json.dumps({"settings": {"world": {"image_size": 256}}}))
    for group in ("main", "quality"):
        command = _generate_command(
            Run(group, Attributes("red", "hat", "bald"), 0), tmp_path, str(fine)
        )
        sets = [command[i + 1] for i, a in enumerate(command) if a == "--set"]
        config = build_config("x", "toy", overrides=sets) if group == "main" else None
        assert f"segment.model={json.dumps(str(fine / 'segmenter'))}" in sets
        if config is not None:
            assert (config.render.render_size, config.render.latent_size) == (256, 32)
            assert config.avatar.texture_size == 256 and config.run.bake_size == 512
        last = {s.split("=")[0]: s.split("=")[1] for s in sets}
        assert last["render.render_size"] == "256" and last["render.latent_size"] == "32"
    coarse = tmp_path / "coarse"
    coarse.mkdir()
    (coarse / "toy_world.json").write_text(json.dumps({"settings": {"world": {"image_size": 128}}}))
    command = _generate_command(
        Run("main", Attributes("red", "hat", "bald"), 0), tmp_path, str(coarse)
    )
    assert not any(a.startswith("render.") for a in command)

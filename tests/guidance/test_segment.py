import pytest
import torch

from optimizer.guidance import (
    BackgroundSegmenter,
    SamSegmenter,
    SegmenterConfig,
    choose_mask,
    select_mask,
)
from optimizer.guidance.segment import background_candidates
from optimizer.head import prepare_template
from optimizer.render import Renderer, composite, random_backgrounds


def _disc(h, w, cx, cy, r):
    yy, xx = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    return (xx - cx) ** 2 + (yy - cy) ** 2 <= r * r


def test_rule_keeps_the_largest_mask_containing_the_centre():
    H = W = 32
    head = _disc(H, W, 16, 16, 8)
    hat = _disc(H, W, 16, 16, 12)  # larger, contains the centre: the answer
    wall = torch.zeros(H, W, dtype=torch.bool)
    wall[:, 28:] = True
    wall[0:2] = True  # large-ish but not at the centre
    big_elsewhere = ~_disc(H, W, 16, 16, 13)  # the largest, but excludes the centre
    candidates = torch.stack(
        [torch.stack([head, hat, big_elsewhere]), torch.stack([wall, big_elsewhere, wall])]
    )
    masks, found = select_mask(candidates, torch.tensor([[16, 16], [16, 16]]))
    assert found.tolist() == [True, False]
    assert torch.equal(masks[0], hat)
    assert not masks[1].any()


# -- issue 26: the paper's rule on candidate sets built by hand, and the background guard ---------

_SKY = torch.tensor([0.2, 0.55, 0.85])  # the render's known background colour
_SKIN, _RED = torch.tensor([0.85, 0.65, 0.5]), torch.tensor([0.7, 0.1, 0.1])
_CENTRE = (48, 60)  # (column, row) of the template centre: on the face


def _ellipse(h, w, cx, cy, rx, ry):
    yy, xx = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    return ((xx - cx) / rx) ** 2 + ((yy - cy) / ry) ** 2 <= 1


def _rect(h, w, x0, y0, x1, y1):
    m = torch.zeros(h, w, dtype=torch.bool)
    m[y0:y1, x0:x1] = True
    return m


def _padded_box(mask, pad=0.05):
    """The mask's bounding box padded ``pad`` of its size on each side (the trainer's box)."""
    rows, cols = mask.any(1).nonzero()[:, 0], mask.any(0).nonzero()[:, 0]
    y0, y1, x0, x1 = int(rows.min()), int(rows.max()) + 1, int(cols.min()), int(cols.max()) + 1
    dy, dx = round(pad * (y1 - y0)), round(pad * (x1 - x0))
    return _rect(*mask.shape, max(0, x0 - dx), max(0, y0 - dy), x1 + dx, y1 + dy)


def _hand_built_cases():
    """Five views (96 x 96) over the known background, each with three candidate masks as SAM's
    multimask output has them (subpart, part, whole), as ``(name, image (3, H, W), background
    (3, H, W), candidates (3, H, W), the rule's answer, the answer with the background guard,
    candidates the guard rejects)``. A head is an ellipse of noisy skin; SAM's head mask takes
    a 1-pixel ring of background with it (its outline is never exact)."""
    H = W = 96
    g = torch.Generator().manual_seed(0)
    head = _ellipse(H, W, 48, 56, 20, 26)
    head_mask = _ellipse(H, W, 48, 56, 21, 27)  # with its ring of background
    hat = _rect(H, W, 22, 0, 74, 34)  # a tall hat on the head, larger than the head (1,768 px)
    face, eye = _ellipse(H, W, 48, 62, 9, 11), _ellipse(H, W, 40, 48, 3, 2)
    background = _SKY[:, None, None].expand(3, H, W)

    def scene(*layers):
        image = background.clone()
        for mask, colour in layers:
            noisy = colour[:, None, None] + 0.05 * (2 * torch.rand(3, H, W, generator=g) - 1)
            image = torch.where(mask, noisy, image)
        return image

    plain, hatted = scene((head, _SKIN)), scene((head, _SKIN), (hat, _RED))
    head_hat = head_mask | hat
    box, whole = _padded_box(head_mask), torch.ones(H, W, dtype=torch.bool)
    none = torch.zeros(H, W, dtype=torch.bool)
    return [
        ("head only", plain, background, [face, head_mask, eye], head_mask, head_mask, 0),
        ("head plus hat", hatted, background, [face, head_mask, head_hat], head_hat, head_hat, 0),
        ("hat only", hatted, background, [face, head_mask, hat], head_mask, head_mask, 0),
        (
            "head plus the background inside its box",
            plain,
            background,
            [face, head_mask, box],
            box,
            head_mask,
            1,
        ),
        ("the whole image", plain, background, [head_mask, box, whole], whole, head_mask, 2),
        ("only background candidates", plain, background, [eye, box, whole], whole, none, 2),
    ]


def test_the_papers_rule_on_hand_built_candidate_sets():
    """The largest candidate holding the centre pixel, per case: hat and head together, not the
    hat alone (it misses the centre though it is larger), and the box or the whole frame when
    SAM offers them: the paper's rule does not know background from head."""
    cases = _hand_built_cases()
    candidates = torch.stack([torch.stack(c[3]) for c in cases])
    centre = torch.tensor([_CENTRE] * len(cases))
    masks, found = select_mask(candidates, centre)
    for (name, *_, rule, _guarded, _n), mask in zip(cases, masks):
        assert torch.equal(mask, rule), name
    assert found.all()


def test_the_background_guard_rejects_the_two_background_cases():
    """The guard (``segment.max_background_fraction``) takes away exactly the box around the
    head (35 % background) and the whole frame; the rule then keeps the head. A view whose
    candidates are all background has no mask (the trainer falls back to the coverage)."""
    cases = _hand_built_cases()
    candidates = torch.stack([torch.stack(c[3]) for c in cases])
    images, backgrounds = torch.stack([c[1] for c in cases]), torch.stack([c[2] for c in cases])
    centre = torch.tensor([_CENTRE] * len(cases))
    config = SegmenterConfig()
    flagged = background_candidates(candidates, images, backgrounds, config)
    share = [
        [round(float(x), 3) for x in row]
        for row in (
            (candidates & ((images - backgrounds).abs().amax(1) <= config.threshold)[:, None])
            .flatten(2)
            .sum(-1)
            / candidates.flatten(2).sum(-1).clamp(min=1)
        )
    ]
    print("background share of each candidate:", dict(zip([c[0] for c in cases], share)))
    masks, found, rejected = choose_mask(candidates, centre, images, backgrounds, config)
    for k, ((name, _i, _b, _cands, _rule, guarded, n), mask) in enumerate(zip(cases, masks)):
        assert torch.equal(mask, guarded), name
        assert int(rejected[k]) == n, name
    box_and_whole = [
        torch.equal(c, _padded_box(cases[0][4])) or bool(c.all()) for case in cases for c in case[3]
    ]
    assert (
        flagged.flatten().tolist() == box_and_whole
    )  # the head's ring, the face, eye and hat pass
    assert found.tolist() == [True] * 5 + [False]
    # turned off (1, as before issue 26) or without backgrounds, the guard is the paper's rule alone
    for off in (
        choose_mask(
            candidates, centre, images, backgrounds, SegmenterConfig(max_background_fraction=1.0)
        ),
        choose_mask(candidates, centre),
    ):
        assert torch.equal(off[0], select_mask(candidates, centre)[0]) and not off[2].any()


@pytest.mark.parametrize(
    "name, value",
    [("prompt", "box"), ("max_background_fraction", 0.0), ("max_background_fraction", 1.5)],
)
def test_bad_mask_choice_settings_are_refused_by_name(name, value):
    with pytest.raises(ValueError, match=f"segment.{name} must"):
        SegmenterConfig(**{name: value})


def _tiny_sam_views():
    """Three 96 px views for the tiny SAM: a noisy head disc over a uniform background."""
    g = torch.Generator().manual_seed(0)
    background = torch.tensor([0.2, 0.55, 0.85])[:, None, None].expand(3, 3, 96, 96).contiguous()
    heads = torch.stack([_disc(96, 96, cx, cy, 24) for cx, cy in ((48, 48), (40, 50), (60, 40))])
    images = torch.where(heads[:, None], torch.rand(3, 3, 96, 96, generator=g), background)
    centre = torch.tensor([[48, 48], [40, 50], [60, 40]])
    boxes = torch.tensor([[20, 20, 76, 76], [12, 22, 68, 78], [32, 12, 88, 68]])
    return images, background, heads, centre, boxes


@pytest.mark.parametrize("prompt", ["point", "point_box"])
def test_sam_segmenter_on_the_tiny_model(offline_models, prompt):
    """Through the real transformers path: the default prompts SAM with the centre pixel alone
    (``point``, the paper's rule), the option with that pixel and the box; three candidates a
    view either way, as SamProcessor's own pipeline computes them, and the rule with the
    background guard applied to them."""
    seg = SamSegmenter(
        SegmenterConfig(model=str(offline_models["sam"]), batch_size=2, prompt=prompt)
    )
    images, background, heads, centre, boxes = _tiny_sam_views()
    assert seg.needs_backgrounds  # the guard compares the candidates with the decoded background
    with pytest.raises(ValueError, match="background guard needs the backgrounds"):
        seg(images, centre, boxes)
    masks, found = seg(images, centre, boxes, background)
    assert masks.shape == (3, 96, 96) and masks.dtype == torch.bool and found.shape == (3,)
    assert seg.background_rejections.shape == (3,)
    ours = seg.candidates(images, centre, boxes)
    assert ours.shape == (3, 3, 96, 96)
    # the tensor preprocessing matches transformers' SamProcessor path (PIL resize, its post-processing)
    proc, model = seg.processor, seg.model
    arrays = list(images.permute(0, 2, 3, 1).numpy())
    prompts = {"input_points": [[[[float(x), float(y)]]] for x, y in centre.tolist()]}
    if prompt == "point_box":
        prompts["input_boxes"] = [[[float(v) for v in b]] for b in boxes.tolist()]
    inputs = proc(images=arrays, **prompts, return_tensors="pt", do_rescale=False)
    with torch.no_grad():
        out = model(**inputs, multimask_output=True)
    reference = torch.stack(
        [
            c[0]
            for c in proc.image_processor.post_process_masks(
                out.pred_masks, inputs["original_sizes"], inputs["reshaped_input_sizes"]
            )
        ]
    )
    agree = (ours == reference).float().mean()
    print(
        f"SAM candidates ({prompt}), tensor preprocessing vs SamProcessor: {100 * float(agree):.2f} % of pixels agree"
    )
    assert agree > 0.99
    # the rule and the guard were applied to those candidates
    expected, expected_found, expected_rejected = choose_mask(
        ours, centre, images, background, seg.config
    )
    assert torch.equal(masks, expected) and torch.equal(found, expected_found)
    assert torch.equal(seg.background_rejections, expected_rejected)
    for i in range(3):
        if found[i]:
            assert masks[i][centre[i, 1], centre[i, 0]]
            assert any(torch.equal(masks[i], ours[i, k]) for k in range(3))
        else:
            assert not masks[i].any()


def test_the_two_prompts_on_the_same_views(offline_models):
    """Both prompts on the same views: the box changes SAM's answer (so ``point`` really passes
    no box). The figures are printed; with random weights they say nothing about real mask
    quality (the tiny SAM's masks are noise), only that both paths run and are measured alike."""
    images, background, heads, centre, boxes = _tiny_sam_views()
    rows = {}
    for prompt in ("point", "point_box"):
        seg = SamSegmenter(SegmenterConfig(model=str(offline_models["sam"]), prompt=prompt))
        candidates = seg.candidates(images, centre, boxes)
        masks, found = seg(images, centre, boxes, background)
        rule, _ = select_mask(candidates, centre)  # the paper's rule without the guard

        def iou(m):
            return [
                f"{x:.3f}"
                for x in (
                    (m & heads).sum((1, 2)).float() / (m | heads).sum((1, 2)).clamp(min=1).float()
                )
            ]

        rows[prompt] = candidates
        print(
            f"{prompt:9s}: candidate sizes {candidates.flatten(2).sum(-1).tolist()}; the rule's choice: IoU with "
            f"the head {iou(rule)}; with the guard: found {found.tolist()}, background rejections "
            f"{seg.background_rejections.tolist()}, IoU {iou(masks)}"
        )
    assert not torch.equal(rows["point"], rows["point_box"])


def test_background_segmenter_on_rendered_heads(standin):
    t = prepare_template(standin.arrays)
    v = torch.as_tensor(t.enlarged_vertices, dtype=torch.float32)[None]
    f = torch.as_tensor(t.head.faces)
    renderer = Renderer()
    cam = renderer.camera([-30.0, -10.0, 0.0, 15.0, 30.0])
    shaded = renderer.shading(v, f, cam, size=256)
    alpha = shaded.alpha
    backgrounds = random_backgrounds(5, 256, 256, torch.Generator().manual_seed(3))
    images = composite(shaded.image, alpha, backgrounds)
    centre = torch.tensor([[128, 128]] * 5)
    masks, found = BackgroundSegmenter()(images, centre, torch.zeros(5, 4), backgrounds)
    truth = alpha[:, 0] > 0.5
    iou = (masks & truth).sum((1, 2)).float() / (masks | truth).sum((1, 2)).float()
    print(
        f"background segmenter IoU with the render coverage: {[round(x, 4) for x in iou.tolist()]}"
    )
    assert found.all() and (iou > 0.97).all()


def test_half_precision_sam_gives_the_float32_masks(offline_models):
    """The dtype plumbing (model weights, pixel values, prompts): float16 SAM's candidates
    agree with float32's except where the tiny model's logits sit at the threshold."""
    images = torch.rand(3, 3, 128, 128, generator=torch.Generator().manual_seed(0))
    centre = torch.tensor([[64, 64], [60, 70], [50, 50]])
    boxes = torch.tensor(
        [[10.0, 10.0, 110.0, 110.0], [5.0, 5.0, 120.0, 120.0], [20.0, 20.0, 100.0, 100.0]]
    )
    full = SamSegmenter(SegmenterConfig(model=str(offline_models["sam"]), dtype="float32"))
    half = SamSegmenter(SegmenterConfig(model=str(offline_models["sam"]), dtype="float16"))
    assert half.model.dtype == torch.float16 and full.model.dtype == torch.float32
    agree = (
        (half.candidates(images, centre, boxes) == full.candidates(images, centre, boxes))
        .float()
        .mean()
    )
    assert agree > 0.95


def test_implausible_masks_are_rejected():
    from optimizer.guidance.segment import plausible_masks

    H = W = 64
    coverage = torch.zeros(4, H, W, dtype=torch.bool)
    coverage[:, 16:48, 20:44] = True  # the render covers 768 of 4,096 pixels
    masks = coverage.clone()
    masks[1] = True  # the whole frame: SAM took the background
    masks[2, 8:56, 8:56] = True  # 2,304 pixels: three times the render's coverage
    masks[3, 12:52, 18:46] = True  # 1,120 pixels: the coverage and a decoder's blur around it
    ok = plausible_masks(masks, coverage, SegmenterConfig())
    assert ok.tolist() == [True, False, False, True]
    assert not plausible_masks(
        masks[:1], torch.zeros_like(coverage[:1]), SegmenterConfig()
    ).any()  # nothing rendered


class _WholeFrameOnView:
    """A real segmenter, except that view ``k`` comes back as the whole frame (fault
    injection: SAM picking the background)."""

    def __init__(self, inner, k):
        self.inner, self.k = inner, k
        self.needs_backgrounds = inner.needs_backgrounds

    def __call__(self, images, centre, boxes, backgrounds=None):
        masks, found = self.inner(images, centre, boxes, backgrounds)
        masks = masks.clone()
        masks[self.k] = True
        return masks, found


def test_an_implausible_view_falls_back_to_its_own_silhouette_and_is_counted(
    tmp_path, tiny_guidance
):
    from optimizer.train.loop import Trainer
    from tests.train.helpers import TargetMeshSegmenter, smoke_config

    def trainer(name, faulty):
        t = Trainer(
            smoke_config(tmp_path, **{"schedule.scheduled": False}),
            tmp_path / name,
            guidance=tiny_guidance,
        )
        with torch.no_grad():  # analytic masks: the avatar's own silhouette (the tiny VAE's decoded
            own = t.recipe.avatar.vertices()[
                0
            ]  # views are noise to a segmenter that looks at pixels)
        t.recipe._segmenter = (
            _WholeFrameOnView(TargetMeshSegmenter(t, own), 2)
            if faulty
            else TargetMeshSegmenter(t, own)
        )
        t.recipe.masks.refresh()
        return t

    faulty, plain = trainer("fallback", True), trainer("plain", False)
    masks = faulty.recipe.state.reference_masks
    assert (
        faulty.recipe.state.mask_fallbacks == 1
        and faulty.recipe.state.stability()["mask_fallbacks"] == 1
    )
    assert plain.recipe.state.mask_fallbacks == 0
    assert masks[2].float().mean() < 0.5  # not the whole frame
    # the avatar's own soft silhouette as the loss sees it: L_seg holds that view where it is
    assert torch.equal(masks[2], faulty.recipe.masks.own_silhouettes(masks.shape[-1])[2])
    assert any("1 an implausible one" in n for n in faulty.recipe.state.notes)
    for k in (0, 1, 3, 4):  # the other views keep their segmentation (as 0 / 1 values)
        assert torch.equal(masks[k], plain.recipe.state.reference_masks[k].to(masks.dtype))
    held = masks[2] > 0.5  # the fallback at the loss's level
    iou = (held & plain.recipe.state.reference_masks[2]).sum() / (
        held | plain.recipe.state.reference_masks[2]
    ).sum()
    # close to the silhouette the segmenter would have given: the smoke's 32 px soft silhouette
    # upsampled to the 128 px masks, at 0.5 (measured 2026-12-24: 0.899)
    assert iou > 0.85


class _HandBuiltCandidates:
    """A segmenter whose candidates per view are built by hand from the avatar's own
    silhouette: the silhouette, the frame outside it (background, but without the centre
    pixel: the rule never looks at it, so it is no rejection) and the whole frame (what a
    real SAM offers when it takes the background), chosen by the real rule and guard
    (:func:`choose_mask`)."""

    needs_backgrounds = True

    def __init__(self, trainer):
        self.trainer = trainer
        self.background_rejections = None

    def __call__(self, images, centre, boxes, backgrounds=None):
        tr = self.trainer
        with torch.no_grad():
            own = tr.recipe.avatar.vertices().expand(len(tr.recipe.mask_azimuths), -1, -1)
            silhouette = tr.recipe.renderer.rasterize(
                own,
                tr.recipe.avatar.head.faces,
                tr.recipe.renderer.camera(tr.recipe.mask_azimuths, 0.0),
                size=images.shape[-1],
            ).mask
        candidates = torch.stack([silhouette, ~silhouette, torch.ones_like(silhouette)], 1)
        masks, found, self.background_rejections = choose_mask(
            candidates, centre, images, backgrounds, tr.config.segment
        )
        self.silhouette = silhouette
        return masks, found


def test_background_rejections_are_counted_in_the_stability_counts_and_notes(tmp_path):
    """Through the trainer's mask refresh (with a decoder that keeps the background as it is:
    the composited latents' first channels, upsampled): per view the rule would take the whole
    frame; the guard rejects it and the silhouette is kept; the 5 rejections (one a view) reach
    the stability counts and a note, with no fallback."""
    from optimizer.train.loop import Trainer
    from tests.train.helpers import NoGuidance, smoke_config

    t = Trainer(
        # a mask background unlike the zero texture's latent, so that the hand-built
        # decoder's background differs from the head (a grey one would not)
        smoke_config(
            tmp_path, **{"schedule.scheduled": False, "run.mask_background": [0.1, 0.8, 0.8]}
        ),
        tmp_path / "guarded",
        guidance=NoGuidance(),
    )
    t.recipe._segmenter = _HandBuiltCandidates(t)
    t.recipe.masks.refresh()
    views = len(t.recipe.mask_azimuths)
    assert (
        t.recipe.state.mask_background_rejections == views
        and t.recipe.state.stability()["mask_background_rejections"] == views
    )
    assert t.recipe.state.mask_fallbacks == 0
    assert torch.equal(t.recipe.state.reference_masks, t.recipe._segmenter.silhouette)
    assert any(
        f"{views} were mostly background (segment.max_background_fraction)" in n
        for n in t.recipe.state.notes
    )

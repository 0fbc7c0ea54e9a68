import torch

from optimizer.guidance import BackgroundSegmenter, SamSegmenter, SegmenterConfig, select_mask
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
    candidates = torch.stack([torch.stack([head, hat, big_elsewhere]), torch.stack([wall, big_elsewhere, wall])])
    masks, found = select_mask(candidates, torch.tensor([[16, 16], [16, 16]]))
    assert found.tolist() == [True, False]
    assert torch.equal(masks[0], hat)
    assert not masks[1].any()


def test_sam_segmenter_on_the_tiny_model(offline_models):
    seg = SamSegmenter(SegmenterConfig(model=str(offline_models["sam"]), batch_size=2))
    g = torch.Generator().manual_seed(0)
    images = torch.rand(3, 3, 96, 96, generator=g)
    centre = torch.tensor([[48, 48], [40, 50], [60, 30]])
    boxes = torch.tensor([[20, 10, 80, 90]] * 3)
    masks, found = seg(images, centre, boxes)
    assert masks.shape == (3, 96, 96) and masks.dtype == torch.bool
    ours = seg.candidates(images, centre, boxes)
    assert ours.shape == (3, 3, 96, 96)
    # the tensor preprocessing matches transformers' SamProcessor path (PIL resize, its post-processing)
    proc, model = seg.processor, seg.model
    arrays = list(images.permute(0, 2, 3, 1).numpy())
    inputs = proc(images=arrays, input_points=[[[[float(x), float(y)]]] for x, y in centre.tolist()],
                  input_boxes=[[[float(v) for v in b]] for b in boxes.tolist()], return_tensors="pt", do_rescale=False)
    with torch.no_grad():
        out = model(**inputs, multimask_output=True)
    reference = torch.stack([c[0] for c in proc.image_processor.post_process_masks(
        out.pred_masks, inputs["original_sizes"], inputs["reshaped_input_sizes"])])
    agree = (ours == reference).float().mean()
    print(f"SAM candidates, tensor preprocessing vs SamProcessor: {100 * float(agree):.2f} % of pixels agree")
    assert agree > 0.99
    # the rule was applied to those candidates
    for i in range(3):
        c = ours[i]
        if found[i]:
            assert masks[i][centre[i, 1], centre[i, 0]]
            assert any(torch.equal(masks[i], c[k]) for k in range(3))
            sizes = [int(c[k].sum()) for k in range(3) if c[k][centre[i, 1], centre[i, 0]]]
            assert int(masks[i].sum()) == max(sizes)
        else:
            assert not masks[i].any()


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
    iou = ((masks & truth).sum((1, 2)).float() / (masks | truth).sum((1, 2)).float())
    print(f"background segmenter IoU with the render coverage: {[round(x, 4) for x in iou.tolist()]}")
    assert found.all() and (iou > 0.97).all()


def test_half_precision_sam_gives_the_float32_masks(offline_models):
    """The dtype plumbing (model weights, pixel values, prompts): float16 SAM's candidates
    agree with float32's except where the tiny model's logits sit at the threshold."""
    images = torch.rand(3, 3, 128, 128, generator=torch.Generator().manual_seed(0))
    centre = torch.tensor([[64, 64], [60, 70], [50, 50]])
    boxes = torch.tensor([[10.0, 10.0, 110.0, 110.0], [5.0, 5.0, 120.0, 120.0], [20.0, 20.0, 100.0, 100.0]])
    full = SamSegmenter(SegmenterConfig(model=str(offline_models["sam"]), dtype="float32"))
    half = SamSegmenter(SegmenterConfig(model=str(offline_models["sam"]), dtype="float16"))
    assert half.model.dtype == torch.float16 and full.model.dtype == torch.float32
    agree = (half.candidates(images, centre, boxes) == full.candidates(images, centre, boxes)).float().mean()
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
    assert not plausible_masks(masks[:1], torch.zeros_like(coverage[:1]), SegmenterConfig()).any()  # nothing rendered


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


def test_an_implausible_view_falls_back_to_the_render_coverage_and_is_counted(tmp_path, tiny_guidance):
    from optimizer.train.loop import Trainer
    from tests.train.helpers import TargetMeshSegmenter, smoke_config

    def trainer(name, faulty):
        t = Trainer(smoke_config(tmp_path, **{"schedule.scheduled": False}), tmp_path / name, guidance=tiny_guidance)
        with torch.no_grad():  # analytic masks: the avatar's own silhouette (the tiny VAE's decoded
            own = t.avatar.vertices()[0]  # views are noise to a segmenter that looks at pixels)
        t._segmenter = _WholeFrameOnView(TargetMeshSegmenter(t, own), 2) if faulty else TargetMeshSegmenter(t, own)
        t.refresh_masks()
        return t

    faulty, plain = trainer("fallback", True), trainer("plain", False)
    masks = faulty.state.reference_masks
    assert faulty.state.mask_fallbacks == 1 and faulty.state.stability()["mask_fallbacks"] == 1
    assert plain.state.mask_fallbacks == 0
    assert masks[2].float().mean() < 0.5  # not the whole frame: the render's coverage
    assert any("1 an implausible one" in n for n in faulty.state.notes)
    for k in (0, 1, 3, 4):  # the other views keep their segmentation
        assert torch.equal(masks[k], plain.state.reference_masks[k])
    iou = (masks[2] & plain.state.reference_masks[2]).sum() / (masks[2] | plain.state.reference_masks[2]).sum()
    assert iou > 0.9  # the coverage is close to the silhouette the segmenter would have given

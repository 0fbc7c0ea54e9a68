"""Expression presets fitted through a landmark embedding (diffhead_formats.expression_presets),
on the real FLAME topology with the FLAME site's 105-point embedding, and on the stand-in with
the embedding MediaPipe's face mesh builds on it (skipped without the detector)."""

import numpy as np
import pytest

from diffhead_formats.bundle import articulate
from diffhead_formats.expression_presets import (
    COEFFICIENT_LIMIT,
    EYE_LIDS,
    LIPS_INNER,
    PRESETS,
    Gap,
    LandmarkModel,
    Preset,
    fit_preset,
    fit_presets,
)
from optimizer.bundle.writer import landmarks_entry
from tests.blender_addon.engine_reference import head_rig


@pytest.fixture(scope="module")
def real(flame_partial_arrays, flame_partial_embedding):
    return head_rig(flame_partial_arrays), landmarks_entry(flame_partial_embedding)


@pytest.fixture(scope="module")
def standin_head(face_mesh):
    """The stand-in with the embedding the detector builds on its neutral geometry."""
    from optimizer.evaluate.landmarks import geometry_embedding
    from optimizer.head.standin import standin_head_arrays

    rig = head_rig(standin_head_arrays(0))
    embedding, why = geometry_embedding(rig, face_mesh)
    assert embedding is not None, why
    return rig, landmarks_entry(embedding)


def test_the_landmarks_are_affine_in_the_expression_at_a_fixed_jaw(real):
    """The fit's premise: with the pose fixed, blend shapes, regressed joints and skinning make
    the landmarks an affine function of the coefficients, so one linear solve per jaw angle is
    exact. Checked against the articulation itself at random coefficients."""
    rig, landmarks = real
    model = LandmarkModel(rig, landmarks)
    rng = np.random.default_rng(0)
    for degrees in (0.0, 12.5):
        base, basis = model.at_jaw(degrees)
        c = rng.normal(size=model.E) * 1.5
        pose = np.zeros((5, 3))
        pose[2, 0] = np.radians(degrees)
        posed = articulate(rig, c, pose)
        v = np.asarray(landmarks["vertices"])
        w = np.asarray(landmarks["barycentric"])
        truth = np.einsum("lkc,lk->lc", posed[v], w) * 1000
        assert np.abs(base + basis @ c - truth).max() < 1e-9


def test_every_preset_fits_within_the_sliders_and_neutral_is_the_rest(real):
    rig, landmarks = real
    fitted = {f.preset.name: f for f in fit_presets(rig, landmarks)}
    assert list(fitted) == [p.name for p in PRESETS] and len(fitted) == 12
    assert not fitted["neutral"].expression.any() and not fitted["neutral"].jaw.any()
    for f in fitted.values():
        assert np.abs(f.expression).max() <= COEFFICIENT_LIMIT + 1e-9
        assert 0.0 <= np.degrees(f.jaw[0]) <= f.preset.jaw_degrees[1] + 1e-9
        assert all(np.isfinite(t["residual_mm"]) and t["landmarks"] > 0 for t in f.targets)


def test_a_target_the_basis_can_reach_is_met(real):
    """A lip gap that a known coefficient vector gives is met by the fit (to 0.1 mm), whatever
    vector it picks: the solve finds what the basis can do."""
    rig, landmarks = real
    model = LandmarkModel(rig, landmarks)
    base, basis = model.at_jaw(0.0)
    i, j = model.index(LIPS_INNER[0]), model.index(LIPS_INNER[1])
    c = np.zeros(model.E)
    c[np.argmax(np.abs(basis[i, 1] - basis[j, 1]))] = 1.5
    gap = float((base + basis @ c)[i, 1] - (base + basis @ c)[j, 1])
    fitted = fit_preset(rig, landmarks, Preset("gap", "Gap", (Gap(*LIPS_INNER, gap),)))
    assert fitted.targets[0]["residual_mm"] < 0.1


def test_the_eyes_sides_are_the_heads_own(real, standin_head):
    """MediaPipe's "left" eye is the subject's left: +X on FLAME's mesh (the presets' blink
    left closes that one)."""
    for rig, landmarks in (real, standin_head):
        model = LandmarkModel(rig, landmarks)
        for side, sign in (("left", 1.0), ("right", -1.0)):
            for m in EYE_LIDS[side]:
                assert np.sign(model.neutral[model.index(m), 0]) == sign


def test_the_standins_basis_reaches_the_presets_it_has_components_for(standin_head):
    """The stand-in's named components (smile, frown, blinks, brow raise, pucker) reach their
    presets within 2 mm (measured 2026-12-25: smile 0.3, frown 0.2 and 0.9, blinks 0.1 and 0.2,
    brows 1.8 mm); what it has no component for (a lip gap: its mouth is one closed surface and
    its jaw bone moves no lip) is reported as a residual, not fitted away."""
    rig, landmarks = standin_head
    fitted = {f.preset.name: f for f in fit_presets(rig, landmarks)}
    for name in ("smile", "frown", "blink_left", "blink_right", "brows_up"):
        assert fitted[name].worst_residual_mm < 2.0, (name, fitted[name].targets)
    assert fitted["jaw_open"].targets[0]["residual_mm"] > 10.0  # the 20 mm gap is out of reach


def test_a_preset_whose_landmarks_the_embedding_lacks_is_reported_not_invented(real):
    rig, landmarks = real
    keep = [k for k, m in enumerate(landmarks["mediapipe"]) if m not in LIPS_INNER]
    partial = {key: [landmarks[key][k] for k in keep] for key in landmarks}
    fitted = fit_preset(rig, partial, Preset("gap", "Gap", (Gap(*LIPS_INNER, 10.0),)))
    assert fitted.targets[0]["landmarks"] == 0 and not np.any(fitted.expression)

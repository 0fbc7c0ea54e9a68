"""The expression presets seen by MediaPipe's face mesh: each preset fitted to a head's basis
(``diffhead_formats.expression_presets``), the posed head rendered painted from its embedding
(``optimizer.landmarks.painted``) from the front at 512 px, and the detector's points compared
with its points on the neutral render: the mouth corners' rise and outward move, the lips' gap,
each eye's aperture, the brows' rise, in mm (pixels at the landmark's depth). Beside each: what
the preset asked and what the fit's own 3D landmarks reach. Prints markdown tables
(docs/blender.md, "Expression presets") and writes a picture of the posed renders.

    python tests/tools/preset_check.py [--picture presets.png] [--head standin|flame|both]

The stand-in's embedding is built by the same detector on its neutral geometry; the real-topology
fixture's is the FLAME site's 105 points from ../shared (its basis is synthetic: 10 smooth random
fields, which no preset was made for).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path[:0] = [str(REPO), str(REPO / "blender_addon")]

from diffhead_formats.bundle import articulate  # noqa: E402
from diffhead_formats.expression_presets import (  # noqa: E402
    BROWS,
    EYE_LIDS,
    LIPS_INNER,
    MOUTH_CORNERS,
    fit_presets,
)
from optimizer.bundle.writer import landmarks_entry  # noqa: E402
from tests.blender_addon.engine_reference import head_rig  # noqa: E402

SIZE = 512
FOV = 30.0
RADIUS = 0.7


def heads(which: str, detect):
    from optimizer.evaluate.landmarks import geometry_embedding
    from optimizer.head.regions import derive_regions
    from optimizer.landmarks.embedding import load_landmark_embedding

    if which in ("standin", "both"):
        from optimizer.head.standin import standin_head_arrays

        a = standin_head_arrays(0)
        embedding, why = geometry_embedding(head_rig(a), detect)
        assert embedding is not None, why
        yield (
            "stand-in (its 24 named components)",
            a,
            embedding,
            derive_regions(a.v_template, a.faces),
        )
    if which in ("flame", "both"):
        sys.path.insert(0, str(REPO / "tests"))
        from conftest import FLAME_PARTIAL, real_flame_arrays

        data = dict(np.load(FLAME_PARTIAL))
        a = real_flame_arrays(data)
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "e.npz"
            np.savez(
                path, **{k: data[k] for k in ("lmk_face_idx", "lmk_b_coords", "landmark_indices")}
            )
            embedding = load_landmark_embedding(path, a.faces)
        yield "real FLAME topology (synthetic 10-component basis)", a, embedding, a.regions


def mm_per_px(depth_m: float) -> float:
    """Pixel size in mm at ``depth_m`` in front of the head's origin (the camera at 0.7 m)."""
    return 1000 * 2 * (RADIUS - depth_m) * np.tan(np.radians(FOV / 2)) / SIZE


def measures(points: np.ndarray, scale: float) -> dict:
    """From detected ``points (478, 2)`` px (rows down): the features in mm (y up)."""
    p = points * np.array([1.0, -1.0]) * scale
    c = p[list(MOUTH_CORNERS)]
    return {
        "corners_y": float(c[:, 1].mean()),
        "mouth_width": float(abs(c[1, 0] - c[0, 0])),
        "lip_gap": float(p[LIPS_INNER[0], 1] - p[LIPS_INNER[1], 1]),
        "eye_right": float(p[EYE_LIDS["right"][0], 1] - p[EYE_LIDS["right"][1], 1]),
        "eye_left": float(p[EYE_LIDS["left"][0], 1] - p[EYE_LIDS["left"][1], 1]),
        "brows_y": float(p[list(BROWS["right"] + BROWS["left"]), 1].mean()),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--head", choices=("standin", "flame", "both"), default="both")
    parser.add_argument("--picture", help="write the posed renders here (PNG, a row per head)")
    args = parser.parse_args()
    from PIL import Image

    from optimizer.landmarks.detector import FaceMeshDetector
    from optimizer.landmarks.painted import paint_face, painted_views

    rows = []
    with FaceMeshDetector() as detect:
        for title, a, embedding, regions in heads(args.head, detect):
            rig = head_rig(a)
            fitted = fit_presets(rig, landmarks_entry(embedding))
            albedo = paint_face(a.v_template, embedding, regions)
            depth = float(
                np.einsum("lkc,lk->lc", a.v_template[embedding.vertices], embedding.barycentric)[
                    :, 2
                ].mean()
            )
            scale = mm_per_px(depth)
            images, found = [], {}
            for f in fitted:
                posed = articulate(rig, f.expression, f.pose)
                image = painted_views(posed, a.faces, albedo, [(0.0, 0.0)], SIZE)[0]
                images.append(image)
                points = detect(image)
                found[f.preset.name] = None if points is None else measures(points, scale)
            neutral = found["neutral"]
            print(
                f"\n### {title}: {len(embedding.mediapipe)} landmarks, {a.exprdirs.shape[2]} components\n"
            )
            print(
                "| preset | jaw (deg) | asked | the fit reaches (3D) | MediaPipe sees (change from neutral, mm) |"
            )
            print("|---|---:|---|---|---|")
            for f in fitted:
                m = found[f.preset.name]
                asked = "; ".join(f"{t['target']}" for t in f.targets) or "rest"
                reach = (
                    "; ".join(f"{t['reached_mm']:.1f} of {t['asked_mm']:.1f}" for t in f.targets)
                    or "-"
                )
                if m is None or neutral is None:
                    seen = "no face found"
                else:
                    d = {k: m[k] - neutral[k] for k in m}
                    seen = (
                        f"corners up {d['corners_y']:+.1f}, mouth width {d['mouth_width']:+.1f}, "
                        f"lip gap {m['lip_gap']:.1f} ({d['lip_gap']:+.1f}), eyes R/L "
                        f"{m['eye_right']:.1f}/{m['eye_left']:.1f} ({d['eye_right']:+.1f}/{d['eye_left']:+.1f}), "
                        f"brows up {d['brows_y']:+.1f}"
                    )
                print(
                    f"| {f.preset.label} | {np.degrees(f.jaw[0]):.1f} | {asked} | {reach} | {seen} |"
                )
            rows.append(np.concatenate([im[96:416, 96:416] for im in images], 1))
    if args.picture:
        Image.fromarray(np.concatenate(rows, 0)).save(args.picture)
        print(f"\nwrote {args.picture}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

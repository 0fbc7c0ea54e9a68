"""``diffhead track`` against known answers: the stand-in head (or another FLAME-layout file)
rendered shaded under known neck and jaw rotations, gaze and expressions, as a folder of frames,
tracked, and compared with the truth: the rotations' errors in degrees and the tracked head's
per-vertex error in mm (camera space: the render's camera is 0.7 m in front of the head), with
and without temporal smoothing. Prints a markdown table (docs/tracking.md).

    python tests/tools/track_known_answer.py [--frames 24] [--flame FILE] [--smoothing 0,1]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from optimizer.tracking.fit import TrackConfig  # noqa: E402
from optimizer.tracking.run import head_and_embedding, track  # noqa: E402


def known_motion(T: int, E: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``(expression (T, E), pose (T, 5, 3))``: the neck turning up to 20 degrees and nodding up
    to 10, the jaw opening to 0.25 rad, the eyes looking about by 10 degrees, the first
    expression components swinging to +-1.5."""
    t = np.linspace(0, 2 * np.pi, T, endpoint=False)
    pose = np.zeros((T, 5, 3))
    pose[:, 1, 1] = np.radians(20) * np.sin(t)
    pose[:, 1, 0] = np.radians(10) * np.sin(2 * t + 0.5)
    pose[:, 2, 0] = 0.125 * (1 - np.cos(3 * t))
    pose[:, 3:, 1] = np.radians(10) * np.sin(t + 1.0)[:, None]
    expression = np.zeros((T, E))
    for k in range(min(3, E - 1)):
        expression[:, k + 1] = 1.5 * np.sin((k + 1) * t + k)
    return expression, pose


def render_frames(arrays, embedding, expression, pose, folder: Path, size: int = 512):
    """The posed head painted from its embedding (lips, brows, irises:
    ``optimizer/landmarks/painted.py``), from the front, a PNG per frame; returns the vertices."""
    from PIL import Image

    from optimizer.head.model import HeadModel
    from optimizer.landmarks.painted import paint_face, painted_views

    model = HeadModel(arrays, dtype=torch.float64)
    with torch.no_grad():
        vertices = model.vertices(
            expression=torch.as_tensor(expression), pose=torch.as_tensor(pose)
        ).numpy()
    albedo = paint_face(arrays.v_template, embedding, arrays.regions)
    folder.mkdir(parents=True, exist_ok=True)
    for k, v in enumerate(vertices):
        image = painted_views(v, arrays.faces, albedo, [(0.0, 0.0)], size)[0]
        Image.fromarray(image).save(folder / f"frame_{k:04d}.png")
    return vertices


def angle_degrees(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The geodesic angle between the rotations of axis-angles ``a`` and ``b`` ``(..., 3)``."""
    from diffhead_formats.bundle import axis_angle_to_matrix

    Ra, Rb = axis_angle_to_matrix(a), axis_angle_to_matrix(b)
    cos = (np.einsum("...ij,...ij->...", Ra, Rb) - 1) / 2
    return np.degrees(np.arccos(np.clip(cos, -1, 1)))


def compare(arrays, truth_vertices, truth_pose, path: Path) -> dict:
    from optimizer.head.model import HeadModel

    tracked = np.load(path)
    model = HeadModel(arrays, dtype=torch.float64)
    E = tracked["expression"].shape[1]
    with torch.no_grad():
        fitted = model.vertices(
            expression=torch.as_tensor(tracked["expression"], dtype=torch.float64),
            pose=torch.as_tensor(tracked["pose"], dtype=torch.float64),
        ).numpy()
    fitted = fitted + tracked["translation"][:, None].astype(np.float64)
    truth = truth_vertices - np.array([0.0, 0.0, 0.7])  # the render's camera, 0.7 m in front
    face = arrays.regions.get("face")
    error = np.linalg.norm(fitted - truth, axis=2) * 1000
    pose = tracked["pose"].reshape(-1, 5, 3).astype(np.float64)
    return {
        "neck_deg": float(angle_degrees(pose[:, 1], truth_pose[:, 1]).mean()),
        "jaw_deg": float(angle_degrees(pose[:, 2], truth_pose[:, 2]).mean()),
        "gaze_deg": float(angle_degrees(pose[:, 3:], truth_pose[:, 3:]).mean()),
        "vertex_mm_mean": float(error.mean()),
        "face_mm_mean": float(error[:, face].mean()) if face is not None else float("nan"),
        "vertex_mm_max": float(error.max()),
        "reprojection_px": float(np.nanmean(tracked["error_px"])),
        "expression_components": E,
    }


def fixture_bundle(folder: Path):
    """The real-topology fixture (tests/conftest.py's real_flame_arrays) written as a bundle with
    the FLAME site's embedding: ``(arrays, embedding, bundle folder)``."""
    from optimizer.landmarks.embedding import load_landmark_embedding
    from tests.blender_addon.engine_reference import write_head_arrays_bundle
    from tests.conftest import FLAME_PARTIAL, real_flame_arrays

    data = dict(np.load(FLAME_PARTIAL))
    arrays = real_flame_arrays(data)
    path = folder / "embedding.npz"
    np.savez(path, **{k: data[k] for k in ("lmk_face_idx", "lmk_b_coords", "landmark_indices")})
    embedding = load_landmark_embedding(path, arrays.faces)
    bundle = write_head_arrays_bundle(arrays, folder / "bundle", landmarks=embedding)
    return arrays, embedding, str(bundle)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=24)
    parser.add_argument("--flame", default=None)
    parser.add_argument(
        "--head",
        choices=("standin", "fixture"),
        default="standin",
        help="fixture: the real FLAME topology from ../shared with its synthetic basis and the "
        "FLAME site's 105-point embedding, tracked as a bundle (--bundle)",
    )
    parser.add_argument("--smoothing", default="0,1")
    parser.add_argument("--steps", type=int, default=120)
    args = parser.parse_args()
    from optimizer.landmarks.detector import FaceMeshDetector

    with FaceMeshDetector() as detector, tempfile.TemporaryDirectory() as tmp:
        bundle = None
        if args.head == "fixture":
            arrays, embedding, bundle = fixture_bundle(Path(tmp))
        else:
            arrays, embedding, _ = head_and_embedding(args.flame, None, detector)
        expression, pose = known_motion(args.frames, arrays.exprdirs.shape[2])
        truth = render_frames(arrays, embedding, expression, pose, Path(tmp) / "frames")
        rows = []
        for smoothing in (float(s) for s in args.smoothing.split(",")):
            out = Path(tmp) / f"track_{smoothing:g}.npz"
            config = TrackConfig(smoothing=smoothing, steps=args.steps, expression=10)
            result = track(str(Path(tmp) / "frames"), str(out), config, flame=args.flame,
                           fps=25, detector=detector, bundle=bundle)  # fmt: skip
            rows.append((smoothing, result, compare(arrays, truth, pose, out)))
    print(
        "\n| smoothing | neck (deg) | jaw (deg) | gaze (deg) | vertices mean / max (mm) | face (mm) | reprojection (px) | fit (frames/s) | detector (frames/s) |"
    )
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for smoothing, result, c in rows:
        print(
            f"| {smoothing:g} | {c['neck_deg']:.2f} | {c['jaw_deg']:.2f} | {c['gaze_deg']:.2f} | "
            f"{c['vertex_mm_mean']:.2f} / {c['vertex_mm_max']:.1f} | {c['face_mm_mean']:.2f} | "
            f"{c['reprojection_px']:.2f} | {result.fit_fps:.1f} | {result.detect_fps:.1f} |"
        )
    head = (
        "the real FLAME topology (fixture)"
        if args.head == "fixture"
        else args.flame or "the stand-in head"
    )
    print(f"\n{args.frames} frames of 512 px, {head}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

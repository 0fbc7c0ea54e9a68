"""Pictures and per-region figures of `diffhead track` on the astronaut photograph
(docs/tracking.md): the detected face-mesh points (green), the fitted head's embedded points
projected (red), and the fitted mesh's edges drawn over the photograph; the reprojection error
by landmark group, in pixels of the 512 px photograph.

    python tests/tools/track_pictures.py --out docs/images/tracking_astronaut.png
"""

from __future__ import annotations

import argparse
import importlib.resources
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[2]
sys.path[:0] = [str(REPO), str(REPO / "blender_addon")]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--image", help="default: scikit-image's astronaut.png")
    parser.add_argument("--out", required=True, help="the PNG to write")
    args = parser.parse_args()
    from PIL import Image, ImageDraw

    from optimizer.head.model import HeadModel
    from optimizer.landmarks.detector import FaceMeshDetector
    from optimizer.landmarks.embed import GROUPS
    from optimizer.landmarks.embedding import landmark_points
    from optimizer.tracking.fit import OVAL, Camera, TrackConfig
    from optimizer.tracking.run import head_and_embedding, track

    source = args.image or str(importlib.resources.files("skimage") / "data" / "astronaut.png")
    photo = Image.open(source).convert("RGB")
    with FaceMeshDetector() as detect, tempfile.TemporaryDirectory() as tmp:
        arrays, embedding, _ = head_and_embedding(None, None, detect, say=lambda line: None)
        out = Path(tmp) / "track.npz"
        config = TrackConfig()
        track(source, str(out), config, detector=detect, say=lambda line: None)
        detected = detect(np.asarray(photo))
        data = np.load(out)
    model = HeadModel(arrays, dtype=torch.float64)
    with torch.no_grad():
        vertices = model.vertices(
            expression=torch.as_tensor(data["expression"], dtype=torch.float64),
            pose=torch.as_tensor(data["pose"], dtype=torch.float64).reshape(1, 5, 3),
        )
        vertices = vertices + torch.as_tensor(data["translation"], dtype=torch.float64)[:, None]
        points = landmark_points(vertices, embedding)[0]
    camera = Camera.for_image(*photo.size, config.fov)
    projected = camera.project(points).numpy()
    mesh = camera.project(vertices[0]).numpy()
    drawing = photo.copy()
    draw = ImageDraw.Draw(drawing, "RGBA")
    faces = np.asarray(arrays.faces)
    normals = np.cross(
        vertices[0, faces[:, 1]] - vertices[0, faces[:, 0]],
        vertices[0, faces[:, 2]] - vertices[0, faces[:, 0]],
    )
    facing = (normals * -vertices[0, faces[:, 0]].numpy()).sum(1) > 0  # towards the camera
    for face in faces[facing]:
        corners = [tuple(mesh[i]) for i in face]
        draw.line(corners + corners[:1], fill=(80, 160, 255, 70), width=1)
    mediapipe = embedding.mediapipe
    errors = {}
    for k, m in enumerate(mediapipe):
        if m >= len(detected):
            continue
        d, p = detected[m], projected[k]
        draw.ellipse([d[0] - 2, d[1] - 2, d[0] + 2, d[1] + 2], fill=(40, 220, 40, 255))
        draw.ellipse([p[0] - 1.5, p[1] - 1.5, p[0] + 1.5, p[1] + 1.5], fill=(240, 40, 40, 255))
        errors[int(m)] = float(np.linalg.norm(d - p))
    side = Image.new("RGB", (photo.width * 2, photo.height))
    side.paste(photo, (0, 0))
    side.paste(drawing, (photo.width, 0))
    side.save(args.out, optimize=True)
    print("| group | points | mean (px) | max (px) |\n|---|---:|---:|---:|")
    fitted = [m for m in errors if m not in OVAL]
    for name, group in GROUPS.items():
        chosen = [errors[m] for m in group if m in errors]
        if chosen:
            print(f"| {name} | {len(chosen)} | {np.mean(chosen):.2f} | {np.max(chosen):.2f} |")
    print(f"| all fitted (no oval) | {len(fitted)} | {np.mean([errors[m] for m in fitted]):.2f} | "
          f"{np.max([errors[m] for m in fitted]):.2f} |")  # fmt: skip
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

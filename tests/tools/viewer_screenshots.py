"""The viewer's pictures for the docs: ``diffhead view`` of a bundle in headless Chromium.

    python tests/tools/viewer_screenshots.py BUNDLE --out docs/images [--sequence SEQ.npz]

Exports ``BUNDLE`` with ``diffhead export`` (a GLB with the sequence as its clip when one is
given, else a made-up one of 48 frames), serves it with the viewer's own server and saves two
screenshots of the whole page: ``viewer.png`` (studio light, mid-sequence, the sliders following
it) and ``viewer_wireframe.png`` (wireframe, grid and axes, flat light). Needs bpy, three.js
(``diffhead view --install-three``), Debian's chromium and playwright (the dev extra).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import threading
from pathlib import Path

import numpy as np


def talking_sequence(expression_count: int, path: Path, frames: int = 48) -> Path:
    """A smooth made-up clip: the first expression components and the jaw move, the head turns."""
    t = np.linspace(0.0, 2.0 * np.pi, frames, dtype=np.float64)
    expression = np.zeros((frames, expression_count), np.float32)
    for e in range(min(4, expression_count)):
        expression[:, e] = 1.5 * np.sin(t * (e + 1) + e)
    pose = np.zeros((frames, 15), np.float32)
    pose[:, 6] = 0.18 * (1.0 - np.cos(2 * t))  # the jaw opens and closes twice
    pose[:, 4] = 0.35 * np.sin(t)  # the neck turns
    np.savez(path, expression=expression, pose=pose, fps=np.float32(24))
    return path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("bundle")
    parser.add_argument("--out", default="docs/images")
    parser.add_argument("--sequence")
    parser.add_argument("--size", default="1280x760")
    args = parser.parse_args(argv)
    from playwright.sync_api import sync_playwright

    from diffhead_formats.bundle import load_avatar
    from optimizer.blender_export import export_bundle
    from optimizer.view.server import ViewerServer, resolve_three

    width, height = (int(x) for x in args.size.split("x"))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="diffhead-shots-") as tmp:
        sequence = (
            Path(args.sequence)
            if args.sequence
            else talking_sequence(load_avatar(args.bundle).num_expression, Path(tmp) / "talk.npz")
        )
        glb = Path(tmp) / f"{Path(args.bundle).name}.glb"
        export_bundle(args.bundle, glb, "glb", sequence=str(sequence))
        server = ViewerServer(glb, resolve_three(), sequence=sequence, port=0)
        threading.Thread(target=server.serve_forever, daemon=True).start()
        try:
            with sync_playwright() as p:
                browser = p.chromium.launch(
                    executable_path=shutil.which("chromium"),
                    args=["--use-angle=swiftshader", "--enable-unsafe-swiftshader"],
                )
                page = browser.new_page(viewport={"width": width, "height": height})
                page.goto(server.url)
                page.wait_for_function("() => window.diffhead && window.diffhead.ready")
                page.evaluate("() => window.diffhead.ready")
                page.select_option("#source", "sequence")
                page.evaluate("(t) => window.diffhead.showSequenceFrame(t)", 9)
                page.evaluate("() => window.diffhead.render()")
                page.screenshot(path=str(out / "viewer.png"))
                for box in ("#wireframe", "#grid", "#axes"):
                    page.check(box)
                page.select_option("#lighting", "flat")
                page.evaluate("() => window.diffhead.render()")
                page.screenshot(path=str(out / "viewer_wireframe.png"))
                browser.close()
        finally:
            server.shutdown()
            server.server_close()
    print(f"wrote {out / 'viewer.png'} and {out / 'viewer_wireframe.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

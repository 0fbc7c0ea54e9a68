"""Package the Blender add-on: ``python build_addon.py`` writes ``dist/diffhead-<version>.zip``.

The zip is a Blender 4.2+ extension (``blender_manifest.toml`` at its root) that also keeps
a legacy ``bl_info`` for older installs. The folder is packaged as it is (the shared layer
``diffhead_formats/`` is real files inside it, the same ones the optimiser imports); tests and
caches are left out.
"""

from __future__ import annotations

import argparse
import re
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent
ADDON = ROOT / "blender_addon"
EXCLUDE_DIRS = {"__pycache__", "tests"}


def addon_version() -> str:
    text = (ADDON / "blender_manifest.toml").read_text()
    match = re.search(r'^version\s*=\s*"([^"]+)"', text, re.M)
    if not match:
        raise SystemExit("blender_manifest.toml has no version")
    return match.group(1)


def build(out_dir: Path = ROOT / "dist") -> Path:
    out_dir.mkdir(parents=True, exist_ok=True)
    target = out_dir / f"diffhead-{addon_version()}.zip"
    tmp = target.with_suffix(".zip.tmp")
    with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as zf:
        for path in sorted(ADDON.rglob("*")):
            rel = path.relative_to(ADDON)
            if any(part in EXCLUDE_DIRS for part in rel.parts) or path.suffix in (
                ".pyc",
                ".blend1",
            ):
                continue
            if path.is_file():
                zf.writestr(str(rel), path.read_bytes())
    tmp.replace(target)
    return target


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(ROOT / "dist"))
    args = parser.parse_args(argv)
    print(build(Path(args.out)))
    return 0


if __name__ == "__main__":
    sys.exit(main())

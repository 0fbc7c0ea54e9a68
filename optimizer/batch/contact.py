"""A batch's contact sheet: every finished avatar's preview in one picture, ``OUT/contact.png``.

Each tile is the avatar's ``previews/final.png`` (decoded views above, textureless below)
scaled to :data:`TILE_WIDTH` px, with its prompt and seed under it, in rows of about the
square root of the count, in the manifest's order. The PNG carries a text chunk that marks it
as the batch's own: a ``contact.png`` without it (the user's) is never replaced, and the
batch's own is rewritten only when its picture changes (a re-run that finds every avatar done
leaves the folder as it was).
"""

from __future__ import annotations

import math
from pathlib import Path

from ..atomic import atomic_write

__all__ = ["CONTACT_FILE", "TILE_WIDTH", "MAX_TILES", "write_contact_sheet"]

CONTACT_FILE = "contact.png"
TILE_WIDTH = 384
#: a sheet of at most this many avatars (the first in the manifest's order): 4,096 px a side
MAX_TILES = 100
_LABEL_HEIGHT = 16
_MARK = ("diffhead", "batch contact sheet")


def _ours(path: Path) -> bool:
    from PIL import Image

    try:
        with Image.open(path) as image:
            return image.text.get(_MARK[0]) == _MARK[1]
    except Exception:  # noqa: BLE001 - unreadable: not ours
        return False


def write_contact_sheet(out: str | Path, manifest) -> tuple[Path | None, str | None]:
    """Write ``out/contact.png`` from the done entries of ``manifest`` (``batch.manifest``);
    returns its path, or None and why not (no previews yet; a ``contact.png`` of the user's)."""
    from PIL import Image, ImageDraw, PngImagePlugin

    out = Path(out)
    target = out / CONTACT_FILE
    if target.exists() and not (target.is_file() and _ours(target)):
        return None, f"{target} exists and was not written by diffhead: left as it is"
    tiles = []
    for entry in manifest.entries:
        preview = out / entry.folder / "previews" / "final.png"
        if entry.status == "done" and preview.is_file():
            tiles.append((preview, f"{entry.prompt} (seed {entry.seed})"))
    if not tiles:
        return None, "no avatar has a preview yet"
    shown = tiles[:MAX_TILES]
    images = []
    for preview, label in shown:
        with Image.open(preview) as image:
            image = image.convert("RGB")
            height = max(1, round(image.height * TILE_WIDTH / image.width))
            images.append((image.resize((TILE_WIDTH, height), Image.LANCZOS), label))
    tile_height = max(image.height for image, _ in images) + _LABEL_HEIGHT
    columns = math.ceil(math.sqrt(len(images)))
    rows = math.ceil(len(images) / columns)
    sheet = Image.new("RGB", (columns * TILE_WIDTH, rows * tile_height), "white")
    draw = ImageDraw.Draw(sheet)
    for k, (image, label) in enumerate(images):
        x, y = (k % columns) * TILE_WIDTH, (k // columns) * tile_height
        sheet.paste(image, (x, y))
        draw.text((x + 4, y + image.height + 2), label[:60], fill="black")
    info = PngImagePlugin.PngInfo()
    info.add_text(*_MARK)
    info.add_text(
        "avatars", str(len(images)) + (f" of {len(tiles)}" if len(tiles) > len(shown) else "")
    )
    import io

    encoded = io.BytesIO()
    sheet.save(encoded, format="PNG", pnginfo=info)
    if target.is_file() and target.read_bytes() == encoded.getvalue():
        return target, None  # the same avatars as the sheet there: left as it is
    with atomic_write(target, "wb") as fh:
        fh.write(encoded.getvalue())
    return target, None

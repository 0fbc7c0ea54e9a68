"""Where things lie, and which avatar a folder holds (standard library only).

The file names of a bundle, of the run folder beside it and of a batch; the run-folder rule;
the one answer to "is this folder this avatar's bundle?" that the optimiser's output policy,
the batch's "done" and the add-on's "already generated" all give. ``docs/bundle.md`` describes
the files.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from .constants import FORMAT
from .jsontext import loads as json_loads

__all__ = [
    "META_FILE",
    "ARRAYS_FILE",
    "TEXTURE_FILE",
    "LATENT_FILE",
    "STATE_FILE",
    "PREVIEWS_DIR",
    "RUN_SUFFIX",
    "CHECKPOINT_FILE",
    "MANIFEST_FILE",
    "run_folder",
    "bundle_meta",
    "bundle_identity",
    "is_bundle_of",
    "check_avatar_folder",
]

#: a bundle's files (``docs/bundle.md``)
META_FILE = "avatar.json"
ARRAYS_FILE = "avatar.npz"
TEXTURE_FILE = "texture.png"
LATENT_FILE = "texture_latent.npy"
STATE_FILE = "avatar_state.pt"
PREVIEWS_DIR = "previews"
#: the run folder ``OUT.run/`` beside bundle ``OUT``: its checkpoint, previews, lock
RUN_SUFFIX = ".run"
CHECKPOINT_FILE = "checkpoint.pt"
#: a batch's record, in its output folder
MANIFEST_FILE = "manifest.json"


def run_folder(out: str | os.PathLike) -> Path:
    """The run folder of bundle ``out``: ``OUT.run`` beside it (checkpoint, previews, lock)."""
    out = Path(out)
    return out.with_name(out.name + RUN_SUFFIX)


def bundle_meta(folder: str | os.PathLike) -> dict[str, Any] | None:
    """The ``avatar.json`` of the diffhead bundle at ``folder`` (a dict with our ``format``), or
    None when ``folder`` is not one."""
    try:
        meta = json_loads((Path(folder) / META_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return meta if isinstance(meta, dict) and meta.get("format") == FORMAT else None


def bundle_identity(meta: dict) -> tuple[str, object]:
    """``(prompt, seed)`` of a bundle's ``avatar.json``: what makes it one avatar."""
    config = meta.get("config") if isinstance(meta, dict) else None
    run = config.get("run") if isinstance(config, dict) else None
    return str(meta.get("prompt", "")) if isinstance(meta, dict) else "", run.get(
        "seed"
    ) if isinstance(run, dict) else None


def is_bundle_of(folder: str | os.PathLike, prompt: str, seed: int) -> bool:
    """``folder`` holds the finished bundle of exactly ``prompt`` and ``seed``."""
    meta = bundle_meta(folder)
    return meta is not None and bundle_identity(meta) == (prompt, seed)


def check_avatar_folder(folder: str | os.PathLike, prompt: str, seed: int) -> bool:
    """May a run of ``prompt`` and ``seed`` write ``folder``? False when nothing is there (it
    may), True when it already holds this avatar's bundle (nothing to do); ``ValueError``, naming
    the folder and what it holds, for anything else, which a run must not replace: another
    avatar's bundle or a user's files."""
    folder = Path(folder)
    if not (folder.exists() or folder.is_symlink()):
        return False
    meta = bundle_meta(folder)
    if meta is None:
        raise ValueError(
            f"{folder} exists and is not a diffhead bundle (no readable {META_FILE} of format "
            f"{FORMAT!r}): not replaced; move it or choose another output folder"
        )
    held = bundle_identity(meta)
    if held != (prompt, seed):
        raise ValueError(
            f"{folder} holds the avatar of {held[0]!r} (seed {held[1]}), not {prompt!r} (seed {seed}): "
            "not replaced; choose another output folder"
        )
    return True

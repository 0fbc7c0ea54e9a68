"""Writing an avatar bundle: its metadata assembled from a finished run, and the atomic write.

The format itself (what a reader checks) is the shared layer's ``diffhead_formats.bundle``;
every bundle written here is read back with that reader before it replaces anything.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from diffhead_formats.bundle import RIG_KEYS, BundleError, read_bundle, validate_rig
from diffhead_formats.constants import FORMAT, SD1_LATENT_TO_RGB, VERSION
from diffhead_formats.layout import ARRAYS_FILE, LATENT_FILE, META_FILE, PREVIEWS_DIR, TEXTURE_FILE

from ..guidance.prompts import full_prompt

__all__ = ["bundle_metadata", "write_bundle", "landmarks_entry", "add_landmarks"]


def bundle_metadata(
    config,
    rig: dict[str, np.ndarray],
    joint_names,
    iterations: int,
    bake: dict[str, Any],
    stability: dict[str, int],
    notes: list[str],
    landmarks=None,
    expression_names=None,
) -> dict[str, Any]:
    """``avatar.json``'s content (``docs/bundle.md``) but the format, version and file list that
    :func:`write_bundle` adds: ``config`` the run's ``TrainConfig``, ``rig`` its FLAME-layout
    arrays, ``bake`` the texture bake's settings and agreement, ``landmarks`` the run's landmark
    embedding on this mesh (:class:`~optimizer.landmarks.LandmarkEmbedding`) or None,
    ``expression_names`` what each expression component does where the head model names them."""
    from .. import __version__

    extra = {} if landmarks is None else {"landmarks": landmarks_entry(landmarks)}
    evaluation = _evaluation_of(config.guidance.model)
    if evaluation is not None:
        extra["evaluation"] = evaluation
    E = int(rig["shapedirs"].shape[2])  # the bundle's expression components
    if expression_names is not None and len(expression_names) >= E:
        extra["expression_names"] = [str(n) for n in list(expression_names)[:E]]
    return {
        **extra,
        "prompt": config.prompt,
        "full_prompt": full_prompt(config.guidance.prompt_prefix, config.prompt),
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "generator": f"diffhead {__version__}",
        "config": config.to_dict(),
        "counts": {
            "vertices": int(rig["v_template"].shape[0]),
            "faces": int(rig["f"].shape[0]),
            "uvs": int(rig["vt"].shape[0]),
            "expression_components": int(rig["shapedirs"].shape[2]),
            "joints": int(rig["kintree_table"].shape[1]),
            "iterations": int(iterations),
        },
        "joint_names": list(joint_names),
        "units": "metres",
        "up": "+Y",
        "forward": "+Z",
        "latent_to_rgb": [list(r) for r in SD1_LATENT_TO_RGB],
        "texture_bake": bake,
        "stability": stability,
        "notes": list(notes),
    }


def landmarks_entry(landmarks) -> dict[str, list]:
    """``avatar.json``'s ``landmarks`` of a :class:`~optimizer.landmarks.LandmarkEmbedding`."""
    return {
        "mediapipe": np.asarray(landmarks.mediapipe).tolist(),
        "vertices": np.asarray(landmarks.vertices).tolist(),
        "barycentric": [[round(float(x), 9) for x in row] for row in landmarks.barycentric],
    }


def add_landmarks(folder: str | os.PathLike, landmarks) -> Path:
    """Write a landmark embedding on the bundle's own vertices into its ``avatar.json``
    (replacing one it had), atomically, and read the bundle back; returns the file's path."""
    from ..atomic import atomic_write

    bundle = read_bundle(folder)
    meta = {**bundle.meta, "landmarks": landmarks_entry(landmarks)}
    path = bundle.folder / META_FILE
    text = json.dumps(meta, indent=2)
    json.loads(text)
    with atomic_write(path, "w") as fh:
        fh.write(text)
    try:
        read_bundle(bundle.folder)
    except BundleError:  # never leave a bundle we could not read back
        with atomic_write(path, "w") as fh:
            fh.write(json.dumps(bundle.meta, indent=2))
        raise
    return path


def _evaluation_of(model: str) -> dict[str, str] | None:
    """The CLIP and candidate prompts that the guidance model's folder names for scoring its
    avatars (``guidance.loading.evaluation_hint``; the world's models name theirs), so that
    ``diffhead evaluate BUNDLE`` needs no ``--clip``. A broken hint costs the hint, never
    the finished run's bundle."""
    from ..guidance.loading import ModelLoadError, evaluation_hint

    try:
        return evaluation_hint(model)
    except ModelLoadError:
        return None


def _write_bundle_files(
    tmp: Path,
    rig: dict[str, np.ndarray],
    texture_rgb: np.ndarray | None,
    texture_latent: np.ndarray | None,
    previews: dict[str, np.ndarray] | None,
    avatar_state: dict[str, Any] | None,
) -> dict[str, Any]:
    """The bundle's files but ``avatar.json``, into the folder ``tmp``; returns its ``files`` entry."""
    from PIL import Image

    files: dict[str, Any] = {"rig": ARRAYS_FILE}
    np.savez(tmp / ARRAYS_FILE, **rig)
    if texture_rgb is not None:
        Image.fromarray(texture_rgb).save(tmp / TEXTURE_FILE)
        files["texture"] = TEXTURE_FILE
    if texture_latent is not None:
        np.save(tmp / LATENT_FILE, texture_latent.astype(np.float32))
        files["texture_latent"] = LATENT_FILE
    if avatar_state is not None:
        from .avatar_state import STATE_FILE, write_avatar_state

        write_avatar_state(tmp / STATE_FILE, avatar_state)
        files["avatar_state"] = STATE_FILE
    names = []
    if previews:
        (tmp / PREVIEWS_DIR).mkdir()
        for name, image in previews.items():
            Image.fromarray(image).save(tmp / PREVIEWS_DIR / f"{name}.png")
            names.append(f"{PREVIEWS_DIR}/{name}.png")
    files["previews"] = names
    return files


def write_bundle(
    folder: str | os.PathLike,
    meta: dict[str, Any],
    rig: dict[str, np.ndarray],
    texture_rgb: np.ndarray | None,
    texture_latent: np.ndarray | None,
    previews: dict[str, np.ndarray] | None = None,
    avatar_state: dict[str, Any] | None = None,
    notes: list[str] | None = None,
) -> Path:
    """Write a bundle atomically and recoverably: assembled in a marked temporary sibling
    folder, read back, then renamed into place.

    ``folder`` may be absent, an empty folder or a diffhead bundle (replaced only once the new
    one is complete); anything else is refused (:class:`~optimizer.outputs.OutputError`), never
    deleted. Replacing takes two renames (old aside as ``.NAME.XXXX.old``, new in); a process
    killed between them leaves both marked, and the next write (or run) puts the old one back
    (:func:`~optimizer.outputs.recover_leftovers`). What the user kept in the old bundle (files
    the format does not name) is then moved into the new one
    (:func:`~optimizer.outputs.retire_old_bundle`), and what could not be is named in ``notes``. ``texture_rgb`` is ``(H, W, 3)`` uint8;
    previews are ``name -> (H, W, 3)`` uint8 images; ``avatar_state`` the trainable state
    (:func:`~optimizer.bundle.avatar_state.avatar_state`) for ``diffhead edit``.
    """
    from ..outputs import (
        MARKER,
        check_bundle_target,
        recover_leftovers,
        remove_marked,
        retire_old_bundle,
    )

    folder = Path(folder)
    # float32 on disk (as FLAME ships), integer arrays as int64
    rig = {
        k: np.ascontiguousarray(rig[k], dtype=np.float32 if rig[k].dtype.kind == "f" else np.int64)
        for k in RIG_KEYS
    }
    validate_rig(rig, "bundle being written")
    if texture_latent is not None and not np.isfinite(texture_latent).all():
        raise BundleError("refusing to write a bundle with a non-finite latent texture")
    folder.parent.mkdir(parents=True, exist_ok=True)
    recover_leftovers(folder)
    check_bundle_target(folder, flag="bundle folder")
    tmp = Path(tempfile.mkdtemp(dir=folder.parent, prefix=f".{folder.name}.", suffix=".tmp"))
    (tmp / MARKER).touch()  # first: whatever is left of this folder is known to be ours
    tmp.chmod(0o755)  # mkdtemp makes it private; a bundle is an ordinary folder
    old = None
    try:
        files = _write_bundle_files(tmp, rig, texture_rgb, texture_latent, previews, avatar_state)
        meta = {**meta, "format": FORMAT, "version": VERSION, "files": files}
        (tmp / META_FILE).write_text(json.dumps(meta, indent=2))
        read_bundle(tmp)  # never leave a bundle we could not read back
        if folder.exists():
            old = Path(
                tempfile.mkdtemp(dir=folder.parent, prefix=f".{folder.name}.", suffix=".old")
            )
            old.rmdir()
            (
                folder / MARKER
            ).touch()  # marked before it is set aside, so that it can be found and restored
            os.replace(folder, old)
        os.replace(tmp, folder)
        tmp = None
        (folder / MARKER).unlink()
    except BaseException:
        if tmp is not None and old is not None and old.exists() and not folder.exists():
            os.replace(old, folder)  # the new one never arrived: the old one back
            (folder / MARKER).unlink(missing_ok=True)
            old = None
        if folder.is_dir():
            (folder / MARKER).unlink(missing_ok=True)
        if tmp is not None:
            remove_marked(tmp)
        raise
    finally:
        if old is not None and old.exists() and folder.exists():
            kept = retire_old_bundle(old, folder)
            if notes is not None:
                notes += kept
    return folder

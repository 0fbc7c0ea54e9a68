"""Where models come from: a local folder (``save_pretrained`` layout) or a hub id.

Users name models the way diffusers / transformers do: a Hugging Face hub id, downloaded
on first use into the hub cache, or a local folder. Both go through the same
``from_pretrained`` calls; what this module adds is checking a folder before loading, and
turning the libraries' errors (no network, offline mode, missing files) into one message
that says what was looked for and how to supply it.
"""

from __future__ import annotations

import functools
import os
import socket
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar
from urllib.parse import urlsplit

__all__ = [
    "EVALUATION_FILE",
    "ModelLoadError",
    "evaluation_hint",
    "check_model_folder",
    "check_hub_reachable",
    "hub_reachable",
    "load_component",
]

T = TypeVar("T")


class ModelLoadError(RuntimeError):
    """A model could not be loaded; the message names it and says how to provide it."""


def check_model_folder(source: str, required: tuple[str, ...], kind: str) -> Path | None:
    """If ``source`` is a local path, check it holds ``required`` entries; return it (else None).

    A hub id (``owner/name``) returns None: it is resolved by the libraries.
    """
    path = Path(source).expanduser()
    if not path.exists():
        if source.count("/") == 1 and not source.startswith((".", "/", "~")):
            return None  # owner/name: a hub id
        raise ModelLoadError(
            f"{kind} model folder '{source}' does not exist. Pass a folder written with "
            f"save_pretrained (holding {', '.join(required)}) or a Hugging Face hub id."
        )
    if not path.is_dir():
        raise ModelLoadError(
            f"{kind} model '{source}' is a file; expected a folder holding {', '.join(required)}"
        )
    missing = [name for name in required if not (path / name).exists()]
    if missing:
        raise ModelLoadError(
            f"{kind} model folder '{path}' is incomplete: missing {', '.join(missing)} "
            f"(a complete folder holds {', '.join(required)}; write one with save_pretrained)"
        )
    return path


#: how long to wait for the hub before saying it cannot be reached
HUB_CONNECT_TIMEOUT_S = 3.0


@functools.cache
def hub_reachable(endpoint: str, timeout: float = HUB_CONNECT_TIMEOUT_S) -> bool:
    """Does a TCP connection to ``endpoint`` (the hub's URL) open within ``timeout``? Asked
    once per process and endpoint."""
    url = urlsplit(endpoint)
    port = url.port or (443 if url.scheme == "https" else 80)
    try:
        with socket.create_connection((url.hostname or "", port), timeout=timeout):
            return True
    except OSError:
        return False


def _in_hub_cache(repo_id: str) -> bool:
    """Is some snapshot of ``repo_id`` in the hub cache (a model downloaded before)?"""
    from huggingface_hub import constants

    snapshots = Path(constants.HF_HUB_CACHE) / f"models--{repo_id.replace('/', '--')}" / "snapshots"
    return snapshots.is_dir() and any(snapshots.iterdir())


def check_hub_reachable(source: str, kind: str) -> None:
    """A hub id that is not in the cache needs the hub: refused at once (:class:`ModelLoadError`)
    when it cannot be reached, instead of after the libraries' retries (about 45 s
    before the same error). Offline mode, local folders and cached models pass."""
    if Path(source).expanduser().exists() or os.environ.get("HF_HUB_OFFLINE", "") not in ("", "0"):
        return
    from huggingface_hub import constants

    if _in_hub_cache(source) or hub_reachable(constants.ENDPOINT):
        return
    raise ModelLoadError(
        f"the {kind} model '{source}' is not in the hub cache ({constants.HF_HUB_CACHE}) and the hub "
        f"({constants.ENDPOINT}) cannot be reached from here (no connection within {HUB_CONNECT_TIMEOUT_S:g} s). "
        f"Download it where there is network (e.g. `huggingface-cli download {source} --local-dir DIR`) and "
        "pass the folder instead, or use the offline models of `diffhead make-offline-assets DIR` (the README's "
        "Quick start)."
    )


def load_component(source: str, kind: str, loader: Callable[[], T]) -> T:
    """Run ``loader`` (a ``from_pretrained`` call) and explain failures.

    A hub id the hub cannot serve is refused first (:func:`check_hub_reachable`). Network and
    cache failures (offline, no such repository, missing files) become a
    :class:`ModelLoadError` that says where the model was looked for.
    """
    check_hub_reachable(source, kind)
    try:
        return loader()
    except ModelLoadError:
        raise
    except (OSError, ValueError) as exc:  # huggingface_hub errors derive from these
        offline = os.environ.get("HF_HUB_OFFLINE", "") not in ("", "0")
        cache = (
            os.environ.get("HF_HUB_CACHE") or os.environ.get("HF_HOME") or "~/.cache/huggingface"
        )
        where = (
            f"the local folder '{source}'"
            if Path(source).expanduser().exists()
            else f"the Hugging Face hub id '{source}' (cache: {cache}{'; HF_HUB_OFFLINE is set' if offline else ''})"
        )
        raise ModelLoadError(
            f"could not load the {kind} model from {where}: {type(exc).__name__}: {str(exc).splitlines()[0]}\n"
            f"Without network access, download it where there is one (e.g. `huggingface-cli download {source} "
            f"--local-dir DIR`) and pass the folder instead, or use the offline models of "
            f"`diffhead make-offline-assets DIR`."
        ) from None


#: the file a Stable Diffusion folder may carry to say how its avatars are scored: the CLIP
#: that reads its images and the candidate prompts it knows, as paths inside the folder
#: (the miniature world's models ship one: their CLIP reads no other words)
EVALUATION_FILE = "evaluation.json"


def evaluation_hint(model: str) -> dict[str, str] | None:
    """``{"clip": DIR, "candidates": FILE}`` (absolute paths) from ``model``'s
    :data:`EVALUATION_FILE` when ``model`` is a local folder that has one, else None; a
    file that names paths outside the folder, or paths that are not there, is refused."""
    import json

    folder = Path(model).expanduser()
    path = folder / EVALUATION_FILE
    if not path.is_file():
        return None
    try:
        hint = json.loads(path.read_text(encoding="utf-8")[:10_000])
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise ModelLoadError(f"{path}: not a readable evaluation file ({exc})") from None
    out = {}
    for key, want_dir in (("clip", True), ("candidates", False)):
        name = hint.get(key) if isinstance(hint, dict) else None
        target = (folder / name).resolve() if isinstance(name, str) else None
        if target is None or folder.resolve() not in target.parents:
            raise ModelLoadError(f"{path}: '{key}' must name a path inside {folder}, got {name!r}")
        if not (target.is_dir() if want_dir else target.is_file()):
            raise ModelLoadError(f"{path}: '{key}' names {target}, which is not there")
        out[key] = str(target)
    return out

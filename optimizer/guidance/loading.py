"""Where models come from: a local folder (``save_pretrained`` layout) or a hub id.

Users name models the way diffusers / transformers do: a Hugging Face hub id, downloaded
on first use into the hub cache, or a local folder. Both go through the same
``from_pretrained`` calls; what this module adds is checking a folder before loading, and
turning the libraries' errors (no network, offline mode, missing files) into one message
that says what was looked for and how to supply it.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Callable, TypeVar

__all__ = ["ModelLoadError", "check_model_folder", "load_component"]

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
        raise ModelLoadError(f"{kind} model folder '{source}' does not exist. Pass a folder written with "
                             f"save_pretrained (holding {', '.join(required)}) or a Hugging Face hub id.")
    if not path.is_dir():
        raise ModelLoadError(f"{kind} model '{source}' is a file; expected a folder holding {', '.join(required)}")
    missing = [name for name in required if not (path / name).exists()]
    if missing:
        raise ModelLoadError(f"{kind} model folder '{path}' is incomplete: missing {', '.join(missing)} "
                             f"(a complete folder holds {', '.join(required)}; write one with save_pretrained)")
    return path


def load_component(source: str, kind: str, loader: Callable[[], T]) -> T:
    """Run ``loader`` (a ``from_pretrained`` call) and explain failures.

    Network and cache failures (offline, no such repository, missing files) become a
    :class:`ModelLoadError` that says where the model was looked for.
    """
    try:
        return loader()
    except ModelLoadError:
        raise
    except (OSError, ValueError) as exc:  # huggingface_hub errors derive from these
        offline = os.environ.get("HF_HUB_OFFLINE", "") not in ("", "0")
        cache = os.environ.get("HF_HUB_CACHE") or os.environ.get("HF_HOME") or "~/.cache/huggingface"
        where = (f"the local folder '{source}'" if Path(source).expanduser().exists()
                 else f"the Hugging Face hub id '{source}' (cache: {cache}{'; HF_HUB_OFFLINE is set' if offline else ''})")
        raise ModelLoadError(
            f"could not load the {kind} model from {where}: {type(exc).__name__}: {str(exc).splitlines()[0]}\n"
            f"Without network access, download it where there is one (e.g. `huggingface-cli download {source} "
            f"--local-dir DIR`) and pass the folder instead, or use the offline models of "
            f"`diffhead make-offline-assets DIR`."
        ) from None

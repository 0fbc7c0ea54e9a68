"""Names and numbers both halves must agree on (standard library only)."""

from __future__ import annotations

import hashlib
import re

__all__ = [
    "FORMAT",
    "VERSION",
    "JOINT_NAMES",
    "SD1_LATENT_TO_RGB",
    "prompt_slug",
    "avatar_folder_name",
]

#: the bundle's ``avatar.json`` "format" and "version"
FORMAT = "diffhead-avatar"
VERSION = 1
#: FLAME's joints, in its kinematic-tree order
JOINT_NAMES = ("root", "neck", "jaw", "left_eye", "right_eye")
#: Stable Diffusion 1.x: rgb ~= scaled latent @ this (4, 3) matrix, RGB in about [-1, 1]
SD1_LATENT_TO_RGB = (
    (0.298, 0.207, 0.208),
    (0.187, 0.286, 0.173),
    (-0.158, 0.189, 0.264),
    (-0.184, -0.271, -0.473),
)


def prompt_slug(prompt: str, limit: int = 48) -> str:
    """The readable part of a file name for a prompt: lower-case, ``_`` for each run of other
    characters than ASCII letters and digits, at most ``limit`` characters ("a, zombie" and
    "A Zombie!" are both ``a_zombie``); ``avatar`` when nothing is left."""
    return re.sub(r"[^A-Za-z0-9]+", "_", prompt).strip("_").lower()[:limit].rstrip("_") or "avatar"


def avatar_folder_name(prompt: str, seed: int) -> str:
    """One avatar per folder: ``<slug>-<8 hex>``, the hex the start of SHA-256 of the exact
    prompt and seed. "a zombie" and "A Zombie!" share the slug but not the folder; the same
    prompt and seed always give the same folder (so Start / a batch rerun resumes or keeps it)."""
    digest = hashlib.sha256(f"{prompt}\0{int(seed)}".encode()).hexdigest()[:8]
    return f"{prompt_slug(prompt)}-{digest}"

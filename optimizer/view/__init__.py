"""``diffhead view``: a local web page that shows a GLB with three.js and drives it from FLAME
parameters (``server.py`` serves it; ``static/`` holds the page and its JavaScript)."""

from .server import (
    PINNED_THREE,
    ViewerError,
    ViewerServer,
    default_three_dir,
    export_glb,
    install_three,
    resolve_three,
)

__all__ = [
    "PINNED_THREE",
    "ViewerError",
    "ViewerServer",
    "default_three_dir",
    "export_glb",
    "install_three",
    "resolve_three",
]

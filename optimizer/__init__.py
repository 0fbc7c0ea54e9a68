"""diffhead: text in, an animatable FLAME head avatar out.

The public entry points live here; see docs/cli.md for the command line.
"""

from diffhead_formats.bundle import load_avatar

__version__ = "0.1.0"

__all__ = ["HeadModel", "load_avatar", "load_head_model", "__version__"]


def __getattr__(name: str):
    """The head model's entry points, imported on first use: they need torch, which ``diffhead
    --help`` and the torch-free commands should not wait for (importing torch made --help take 8.6 s)."""
    if name in ("HeadModel", "load_head_model"):
        from . import head

        return getattr(head, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

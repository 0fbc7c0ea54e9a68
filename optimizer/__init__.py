"""diffhead: text in, an animatable FLAME head avatar out.

The public entry points live here; see README.md for the command line.
"""

from diffhead_formats.bundle import load_avatar

from .head import HeadModel, load_head_model

__version__ = "0.1.0"

__all__ = ["HeadModel", "load_avatar", "load_head_model", "__version__"]

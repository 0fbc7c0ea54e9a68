"""The avatar bundle: format (torch-free), texture baking and writing."""

from .format import FORMAT, VERSION, Bundle, BundleError, load_avatar, read_bundle, write_bundle

__all__ = ["FORMAT", "VERSION", "Bundle", "BundleError", "load_avatar", "read_bundle", "write_bundle"]

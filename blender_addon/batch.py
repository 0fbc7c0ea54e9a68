"""The add-on's command line under its first name: ``python -m blender_addon.batch ...`` runs
:mod:`.command_line` (scripts, the README's commands and ``diffhead export`` called it so)."""

from __future__ import annotations

from .command_line import export_bundle, generate, import_bundle, main, render_png, save_blend

__all__ = ["main", "export_bundle", "generate", "import_bundle", "render_png", "save_blend"]

if __name__ == "__main__":
    raise SystemExit(main())

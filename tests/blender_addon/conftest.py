import pytest


@pytest.fixture
def blender():
    """bpy with an empty scene and the add-on registered (as the VRM add-on's tests do)."""
    bpy = pytest.importorskip("bpy")
    import blender_addon

    bpy.ops.wm.read_homefile(use_empty=True)
    blender_addon.register()
    yield bpy
    blender_addon.unregister()

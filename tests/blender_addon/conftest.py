import pytest
import torch


@pytest.fixture(scope="session")
def smoke_bundle(tmp_path_factory, tiny_guidance):
    """A bundle from the optimiser (smoke sizes), geometry moved off the template so that
    identity and offsets are really baked in."""
    from optimizer.train.loop import Trainer
    from tests.train.helpers import smoke_config

    tmp = tmp_path_factory.mktemp("bundle")
    trainer = Trainer(smoke_config(tmp), tmp / "zombie", guidance=tiny_guidance)
    with torch.no_grad():
        trainer.avatar.beta.normal_(0, 1, generator=torch.Generator().manual_seed(0))
        trainer.avatar.features.normal_(0, 0.5, generator=torch.Generator().manual_seed(1))
    return trainer.write_bundle()


@pytest.fixture
def blender():
    """bpy with an empty scene and the add-on registered (as the VRM add-on's tests do)."""
    bpy = pytest.importorskip("bpy")
    import blender_addon

    bpy.ops.wm.read_homefile(use_empty=True)
    blender_addon.register()
    yield bpy
    blender_addon.unregister()

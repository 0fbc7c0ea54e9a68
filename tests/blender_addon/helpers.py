"""What several add-on test modules share: the repository and importing a bundle."""

from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def import_avatar(bpy, folder):
    result = bpy.ops.diffhead.import_avatar(directory=str(folder))
    arm = next(o for o in bpy.data.objects if o.type == "ARMATURE")
    mesh = next(o for o in bpy.data.objects if o.type == "MESH")
    return result, arm, mesh


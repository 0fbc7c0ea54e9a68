"""A picture of the imported rig with its controls (issue 27): docs/images/blender_rig_controls.png.

The bpy module draws no viewport, so the controls are drawn the way the viewport would: each
joint's custom shape, placed by its bone's evaluated pose matrix, made into a thin tube (a
curve with a bevel) in the bone's colour, beside the head it poses; a Workbench render.

    PYTHONPATH=$PWD:$PWD/blender_addon python tests/tools/render_rig_picture.py BUNDLE --out docs/images/blender_rig_controls.png
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

#: sRGB-ish colours of Blender's default bone colour sets used by the controls
PALETTE = {
    "THEME01": (0.85, 0.15, 0.1),
    "THEME03": (0.2, 0.7, 0.2),
    "THEME04": (0.15, 0.35, 0.95),
    "THEME06": (0.65, 0.2, 0.85),
    "THEME09": (0.95, 0.8, 0.1),
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("bundle")
    parser.add_argument("--out", required=True)
    parser.add_argument("--size", type=int, default=640)
    args = parser.parse_args(argv)

    import bpy
    import numpy as np

    import blender_addon
    from blender_addon.rig.animation import set_pose

    bpy.ops.wm.read_homefile(use_empty=True)
    blender_addon.register()
    assert bpy.ops.diffhead.import_avatar(directory=args.bundle) == {"FINISHED"}
    arm = bpy.context.view_layer.objects.active
    with bpy.context.temp_override(object=arm, active_object=arm):
        bpy.ops.diffhead.add_eye_target()
    target = next(o for o in bpy.data.objects if o.name.endswith("_eye_target"))
    target.location.x += 0.25  # the gaze to one side
    pose = np.zeros((5, 3))
    pose[2, 0], pose[1, 1] = 0.3, 0.35  # the jaw open, the neck turned
    set_pose(arm, np.zeros(len(arm.pose.bones["expressions"]["diffhead_expression"])), pose)
    bpy.context.view_layer.update()
    evaluated = arm.evaluated_get(bpy.context.evaluated_depsgraph_get())
    for pb in arm.pose.bones:
        if pb.custom_shape is None:
            continue
        world = arm.matrix_world @ evaluated.pose.bones[pb.name].matrix
        curve = bpy.data.curves.new(f"tube_{pb.name}", "CURVE")
        curve.dimensions, curve.bevel_depth = "3D", 0.0015
        mesh = pb.custom_shape.data
        for a, b in (e.vertices for e in mesh.edges):
            spline = curve.splines.new("POLY")
            spline.points.add(1)
            for point, index in zip(spline.points, (a, b)):
                point.co = (*(world @ mesh.vertices[index].co), 1.0)
        tube = bpy.data.objects.new(f"tube_{pb.name}", curve)
        tube.color = (*PALETTE.get(pb.bone.color.palette, (1.0, 1.0, 1.0)), 1.0)
        bpy.context.scene.collection.objects.link(tube)
    scene = bpy.context.scene
    camera = bpy.data.objects.new("camera", bpy.data.cameras.new("camera"))
    scene.collection.objects.link(camera)
    camera.location = (0.32, -0.62, 0.02)
    camera.rotation_euler = (math.pi / 2, 0.0, math.radians(27))
    camera.data.lens = 55
    scene.camera = camera
    scene.render.engine = "BLENDER_WORKBENCH"
    scene.display.shading.color_type = "OBJECT"
    scene.display.shading.show_xray = False
    for obj in scene.objects:
        if obj.type == "MESH" and obj.parent == arm:
            obj.color = (0.78, 0.74, 0.7, 1.0)
    scene.render.resolution_x = scene.render.resolution_y = args.size
    scene.render.filepath = str(Path(args.out).resolve())
    bpy.ops.render.render(write_still=True)
    blender_addon.unregister()
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

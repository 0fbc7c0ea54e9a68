"""Blender alone, no add-on: ``Object.shape_key_remove`` on a driven key, then evaluation.

The reduction of a flaky segfault (docs/blender.md: "remove a driven shape key as the panel
does"). ``Object.shape_key_remove`` frees the key block's driver F-curve but, unlike
``Object.shape_key_add`` and the panel's ``object.shape_key_remove`` operator, does not tag the
depsgraph's relations for a rebuild; the next evaluation reads the freed F-curve
(``BKE_animsys_eval_driver`` -> ``RNA_path_resolve_property`` -> ``rna_path_parse``, SIGSEGV).
Whether it crashes depends on what reuses the freed memory. Measured beside two busy loops on
a 2-core machine: bpy 4.5.18, 9 of 20 runs crashed (one with Blender's own "Code marked as
unreachable" in ``BKE_animsys_eval_driver``); bpy 5.0.1, 3 of 60 (the add-on's rig, with its
300 drivers, about one run in two). Run: ``python tests/tools/blender_shape_key_remove_crash.py``
in a loop; ``--driver-first`` removes the driver through ``drivers.remove`` first, which does
tag the relations: 0 of 20 crashed on each version.
"""

import sys

import bpy

bpy.ops.wm.read_homefile(use_empty=True)
bpy.ops.mesh.primitive_uv_sphere_add(segments=96, ring_count=48)
mesh = bpy.context.object
bpy.ops.object.armature_add()
armature = bpy.context.object
mesh.shape_key_add(name="Basis")
for k in range(60):
    fcurve = mesh.shape_key_add(name=f"K{k:02d}").driver_add("value")
    for name in "wxyz":
        variable = fcurve.driver.variables.new()
        variable.name = name
        variable.type = "TRANSFORMS"
        variable.targets[0].id = armature
        variable.targets[0].bone_target = "Bone"
        variable.targets[0].transform_type = f"ROT_{name.upper()}"
        variable.targets[0].rotation_mode = "QUATERNION"
    fcurve.driver.expression = "2*(x*y - w*z)"
bpy.context.view_layer.update()  # the depsgraph is built, with the drivers in it
key = mesh.data.shape_keys
if "--driver-first" in sys.argv[1:]:
    key.animation_data.drivers.remove(key.animation_data.drivers.find('key_blocks["K05"].value'))
mesh.shape_key_remove(key.key_blocks["K05"])
for frame in range(20):
    bpy.context.scene.frame_set(frame)
print("survived")

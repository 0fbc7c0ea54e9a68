"""Rig building: the imported avatar as a Blender armature and mesh, and posing it.

- :mod:`.build`: the armature, mesh, material, shape keys and drivers from a bundle (bpy);
- :mod:`.drivers_math`: FLAME's conventions as driver expressions and joint offsets (bpy-free);
- :mod:`.animation`: finding an avatar's rig, setting a pose, keyframing a FLAME sequence.
"""

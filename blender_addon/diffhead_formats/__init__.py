"""diffhead's shared layer: what the optimiser and the Blender add-on exchange.

Both halves import these modules, under this one name (the add-on as its subpackage
``.diffhead_formats``, the optimiser as the top-level ``diffhead_formats`` that ``pip install``
maps to this folder). They use only numpy and the standard library (never torch, never bpy;
``tests/diffhead_formats/test_imports.py`` checks it), and only relative imports among
themselves, so that they work under either name. The files live inside ``blender_addon/``
because Blender's own extension build packages that folder and nothing outside it.

- :mod:`.constants`: format name and version, FLAME joint names, the latent-to-RGB matrix,
  the avatar folder naming rule (standard library only: no numpy);
- :mod:`.protocol`: the optimiser's progress events, error prefix and exit codes
  (standard library only);
- :mod:`.jsontext`: JSON text from files anyone may have written (deep nesting included;
  standard library only);
- :mod:`.layout`: the file names of a bundle, its run folder and a batch; which avatar a folder
  holds (standard library only);
- :mod:`.processes` and :mod:`.child`: the optimiser as a child process, started, read, stopped
  (the one client the add-on's jobs, the batch and the Blender batch use; standard library only);
- :mod:`.manifest`: a batch's ``manifest.json`` as both halves read it (standard library only);
- :mod:`.bundle`: the avatar bundle (read, validate, write, articulate);
- :mod:`.sequence`: FLAME parameter sequence files;
- :mod:`.npz`: bounded ``.npy`` / ``.npz`` reading (only the members a format names, each
  header checked before its data is read), which those two and the optimiser's FLAME reader use;
- :mod:`.engine_rig`: the exported rig as an engine drives it (the description a GLB / FBX
  carries, the per-frame joint translations).

Nothing is imported here, so that ``constants`` and ``protocol`` load without numpy.
"""

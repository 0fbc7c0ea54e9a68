"""The add-on's operators: import an avatar or a sequence, pose, export, and generate.

The work is elsewhere (``rig``, ``export``, ``generation``); an operator checks its input,
calls it and reports. Their idnames are in ``names``, for the panels and menus.
"""

from __future__ import annotations

import time
from pathlib import Path

import bpy
from bpy.props import StringProperty
from bpy_extras.io_utils import ExportHelper, ImportHelper

from . import generation, names
from .diffhead_formats.bundle import BundleError, read_bundle
from .diffhead_formats.layout import ARRAYS_FILE, META_FILE
from .generation import State
from .jobs import check_python
from .properties import preferences


class _OnAvatar:
    """Operators that need an imported avatar selected (its mesh or armature)."""

    @classmethod
    def poll(cls, context):
        from .rig.animation import find_rig

        if find_rig(context.object) is None:
            cls.poll_message_set(SELECT_AN_AVATAR)
            return False
        return True


#: why an operator on an avatar is greyed out (the tooltip of a disabled button, F3's message)
SELECT_AN_AVATAR = "Select an imported diffhead avatar (its mesh or armature)"
JOB_RUNNING = "A generation is running: wait for it or cancel it first"


def _no_job_running(cls) -> bool:
    """Whether a new job may start (an ended job is finished by the operator); says why not."""
    if State.job is not None and State.job.running:
        cls.poll_message_set(JOB_RUNNING)
        return False
    return True


def bundle_folder(filepath: str, directory: str) -> Path:
    """The bundle an import names: a folder, or a file in it (``avatar.json``, the file that a
    drop or the file browser gives), else ``directory``. Raises ``ValueError`` naming the file."""
    if filepath:
        path = Path(bpy.path.abspath(filepath))
        if path.is_dir():
            return path
        if path.name in (META_FILE, ARRAYS_FILE):
            return path.parent
        if path.exists():
            raise ValueError(
                f"{path}: not a bundle's avatar.json: choose a bundle folder or the avatar.json in it"
            )
        if not directory:
            raise ValueError(f"{path}: no such bundle folder or file")
    if not directory:
        raise ValueError("choose a bundle folder (or the avatar.json in it)")
    return Path(bpy.path.abspath(directory))


def drop_refusal(filepath: str) -> str | None:
    """Why a dropped file is not ours to import (None: it is a bundle's ``avatar.json``).
    Blender matches a FileHandler by extension alone, and its ``poll_drop`` does not see the
    file, so the handler is offered for every ``.json``; the import declines the rest."""
    path = Path(filepath)
    if path.name != META_FILE:
        return f"{path.name} is not an avatar bundle's avatar.json: nothing imported"
    if not (path.parent / ARRAYS_FILE).is_file():
        return f"{path}: no avatar.npz beside it, so not an avatar bundle: nothing imported"
    return None


class DIFFHEAD_OT_import_avatar(bpy.types.Operator, ImportHelper):
    """Import a diffhead avatar bundle (its folder, or the avatar.json in it) as a rigged FLAME head"""

    bl_idname = names.OP_IMPORT_AVATAR
    bl_label = "Import diffhead Avatar"
    bl_options = {"REGISTER", "UNDO"}

    filename_ext = ".json"
    filter_glob: StringProperty(default=META_FILE, options={"HIDDEN"})
    directory: StringProperty(name="Bundle folder", subtype="DIR_PATH", options={"SKIP_SAVE"})
    pack_images: bpy.props.BoolProperty(
        name="Pack Texture",
        default=True,
        description="Keep the texture inside the .blend (off: link the bundle's "
        "texture.png, which changes when the bundle moves or is regenerated)",
    )

    #: the dropped files (the FileHandler's; ImportHelper.invoke_popup reads it)
    files: bpy.props.CollectionProperty(
        type=bpy.types.OperatorFileListElement, options={"HIDDEN", "SKIP_SAVE"}
    )

    def invoke(self, context, event):
        if self.properties.is_property_set("filepath"):  # dropped on the 3D view (the FileHandler)
            refusal = drop_refusal(self.filepath)
            if (
                refusal is not None
            ):  # Blender offers the handler for every .json: decline the others
                self.report({"WARNING"}, f"diffhead: {refusal}")
                return {"CANCELLED"}
            if hasattr(
                ImportHelper, "invoke_popup"
            ):  # the options, as Blender's importers show on a drop
                return self.invoke_popup(context)
            return self.execute(context)
        return ImportHelper.invoke(self, context, event)

    def execute(self, context):
        from .rig.build import build_avatar

        start = time.perf_counter()
        try:  # validate everything before touching the scene
            folder = bundle_folder(self.filepath, self.directory)
            bundle = read_bundle(folder)
        except (BundleError, ValueError) as exc:
            self.report({"ERROR"}, f"diffhead: {exc}")
            return {"CANCELLED"}
        view_layer = context.view_layer
        active, selected = view_layer.objects.active, list(context.selected_objects)
        mode = active.mode if active is not None else "OBJECT"
        if active is not None and mode != "OBJECT":
            bpy.ops.object.mode_set(mode="OBJECT")
        try:  # into the active collection; a failure removes everything made (build_avatar)
            arm, mesh, how = build_avatar(
                bundle, pack_images=self.pack_images, parent_collection=context.collection
            )
        except Exception as exc:
            view_layer.objects.active = active
            for obj in view_layer.objects:
                obj.select_set(obj in selected)
            if active is not None and mode != "OBJECT":
                bpy.ops.object.mode_set(mode=mode)
            self.report(
                {"ERROR"},
                f"diffhead: importing {folder} failed, the scene is unchanged: "
                f"{type(exc).__name__}: {exc}",
            )
            return {"CANCELLED"}
        for obj in context.selected_objects:
            obj.select_set(False)
        mesh.select_set(True)
        arm.select_set(True)
        context.view_layer.objects.active = arm
        self.report(
            {"INFO"},
            f"diffhead: imported '{bundle.prompt}' ({len(bundle.rig['v_template'])} vertices, "
            f"{bundle.num_expression} expressions; {how}) in {time.perf_counter() - start:.1f} s",
        )
        return {"FINISHED"}


class DIFFHEAD_OT_import_sequence(_OnAvatar, bpy.types.Operator):
    """Keyframe a FLAME parameter sequence (.npz: expression (T, E), pose (T, 15)) on the active avatar as an Action named after the file, from the current frame"""

    bl_idname = names.OP_IMPORT_SEQUENCE
    bl_label = "Import FLAME Sequence"
    bl_options = {"REGISTER", "UNDO"}

    filepath: StringProperty(name="Sequence", subtype="FILE_PATH")
    filter_glob: StringProperty(default="*.npz", options={"HIDDEN"})
    use_nla: bpy.props.BoolProperty(
        name="As NLA Strip",
        default=False,
        description="Put the clip on an NLA track of its own at the current frame, "
        "leaving the active action as it is (off: the clip becomes the "
        "active action and the previous one is stashed)",
    )

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        from .diffhead_formats.sequence import load_sequence
        from .rig.animation import find_rig, keyframe_sequence

        rig = find_rig(context.object)
        if rig is None:
            self.report(
                {"ERROR"}, "diffhead: select an imported avatar (its mesh or armature) first"
            )
            return {"CANCELLED"}
        try:
            sequence = load_sequence(self.filepath)
        except ValueError as exc:
            self.report({"ERROR"}, f"diffhead: {exc}")
            return {"CANCELLED"}
        try:
            report = keyframe_sequence(
                rig, sequence, context.scene, context.window_manager, as_strip=self.use_nla
            )
        except ValueError as exc:  # more frames at the scene's rate than a sequence may have
            self.report({"ERROR"}, f"diffhead: {exc}")
            return {"CANCELLED"}
        self.report({"INFO"}, "diffhead: " + report)
        return {"FINISHED"}


class DIFFHEAD_OT_animate_from_video(_OnAvatar, bpy.types.Operator):
    """Track a face in a video (or an image, or a folder of frames) with the optimiser's tracker, a separate process, and key it on the active avatar as an NLA strip at the current frame"""

    bl_idname = names.OP_ANIMATE_FROM_VIDEO
    bl_label = "Animate from Video"

    filepath: StringProperty(name="Video", subtype="FILE_PATH")
    filter_glob: StringProperty(
        default="*.mp4;*.mov;*.avi;*.mkv;*.webm;*.m4v;*.png;*.jpg;*.jpeg", options={"HIDDEN"}
    )
    smoothing: bpy.props.FloatProperty(
        name="Smoothing",
        default=0.0,
        min=0.0,
        soft_max=10.0,
        description="Temporal smoothing of the fit (0: none): the weight of each parameter's "
        "squared change between frames",
    )

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        from .rig.animation import find_rig

        def request():
            track = generation.track_request(context, find_rig(context.object), self.filepath)
            track.smoothing = self.smoothing
            return track

        result = _start_job(self, request)
        job = State.job  # None once a background wait has finished it
        if result == {"FINISHED"}:
            self.report(
                {"INFO"},
                f"diffhead: {State.status}"
                if job is None
                else f"diffhead: tracking {job.request.video} into {job.request.out}",
            )
        return result


class DIFFHEAD_OT_reset_pose(_OnAvatar, bpy.types.Operator):
    """Set the neutral expression and the rest pose"""

    bl_idname = names.OP_RESET_POSE
    bl_label = "Reset Pose"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        from .rig.animation import find_rig, get_expression, set_pose

        rig = find_rig(context.object)
        if rig is None:
            return {"CANCELLED"}
        set_pose(rig, [0.0] * len(get_expression(rig)), [[0.0] * 3] * 5)
        return {"FINISHED"}


class DIFFHEAD_OT_apply_preset(_OnAvatar, bpy.types.Operator):
    """Set the avatar's expression and jaw to one of its presets (fitted to its own expression basis at import)"""

    bl_idname = names.OP_APPLY_PRESET
    bl_label = "Apply Expression Preset"
    bl_options = {"REGISTER", "UNDO"}

    preset: StringProperty(name="Preset", description="the preset's name (smile, viseme_aa, ...)")
    key: bpy.props.BoolProperty(
        name="Key",
        default=False,
        description="also key the expression and the jaw at the current frame",
    )

    def execute(self, context):
        from .rig.animation import find_rig
        from .rig.presets import apply_preset

        rig = find_rig(context.object)
        try:
            label = apply_preset(
                rig, self.preset, context.scene.frame_current if self.key else None
            )
        except ValueError as exc:
            self.report({"ERROR"}, f"diffhead: {exc}")
            return {"CANCELLED"}
        self.report(
            {"INFO"}, f"diffhead: {rig.name} set to '{label}'" + (" and keyed" if self.key else "")
        )
        return {"FINISHED"}


class DIFFHEAD_OT_remove_driven_keys(_OnAvatar, bpy.types.Operator):
    """Delete the animation's keys on the rig's driven helper and deform bones (MCH-, DEF-), which Bake Action writes with Only Selected off: their drivers override them, but other tools read them"""

    bl_idname = names.OP_REMOVE_DRIVEN_KEYS
    bl_label = "Remove Driven-Bone Keys"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        from .rig.animation import find_rig, remove_driven_bone_keys

        count = remove_driven_bone_keys(find_rig(context.object))
        self.report({"INFO"}, f"diffhead: removed {count} F-curves of driven bones")
        return {"FINISHED"}


class DIFFHEAD_OT_add_eye_target(_OnAvatar, bpy.types.Operator):
    """Add an empty in front of the face that the eyes look at (a Damped Track on each eye; move the empty to aim the gaze)"""

    bl_idname = names.OP_ADD_EYE_TARGET
    bl_label = "Add Eye Target"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        from .rig.animation import find_rig
        from .rig.controls import add_eye_target

        target = add_eye_target(find_rig(context.object))
        self.report({"INFO"}, f"diffhead: the eyes look at {target.name}")
        return {"FINISHED"}


class DIFFHEAD_OT_pose_correctives(_OnAvatar, bpy.types.Operator):
    """Turn FLAME's pose correctives on or off (off: faster playback while animating; the exports include them either way)"""

    bl_idname = names.OP_POSE_CORRECTIVES
    bl_label = "Pose Correctives"
    bl_options = {"REGISTER", "UNDO"}

    enable: bpy.props.BoolProperty(name="Enable", default=True)

    def execute(self, context):
        from .rig.animation import find_rig
        from .rig.build import set_pose_correctives

        count = set_pose_correctives(find_rig(context.object), self.enable)
        self.report(
            {"INFO"}, f"diffhead: {count} pose correctives {'on' if self.enable else 'off'}"
        )
        return {"FINISHED"}


class DIFFHEAD_OT_random_pose(_OnAvatar, bpy.types.Operator):
    """Set a random, plausible expression and pose"""

    bl_idname = names.OP_RANDOM_POSE
    bl_label = "Random Pose"
    bl_options = {"REGISTER", "UNDO"}

    seed: bpy.props.IntProperty(name="Seed", default=0)

    def execute(self, context):
        import numpy as np

        from .rig.animation import find_rig, get_expression, random_pose, set_pose

        rig = find_rig(context.object)
        if rig is None:
            return {"CANCELLED"}
        expression, pose = random_pose(
            np.random.default_rng(self.seed or None), len(get_expression(rig))
        )
        set_pose(rig, expression, pose)
        return {"FINISHED"}


class DIFFHEAD_OT_export_avatar(_OnAvatar, bpy.types.Operator, ExportHelper):
    """Export the active avatar: rigged GLB or FBX (morph targets, five-joint skin), or the posed mesh as OBJ"""

    bl_idname = names.OP_EXPORT_AVATAR
    bl_label = "Export diffhead Avatar"

    filter_glob: StringProperty(default="*.glb;*.fbx;*.obj", options={"HIDDEN"})
    file_format: bpy.props.EnumProperty(
        name="Format",
        items=(
            ("glb", "GLB", "glTF binary: mesh, texture, morph targets, skin (Unity, Unreal, web)"),
            ("fbx", "FBX", "FBX with the same content, through Blender's exporter"),
            ("obj", "OBJ", "the mesh as posed now, with its material and texture"),
        ),
        default="glb",
    )
    correctives: bpy.props.BoolProperty(
        name="Pose correctives",
        default=True,
        description="GLB/FBX: include FLAME's pose correctives as morph targets",
    )
    use_scene_animation: bpy.props.BoolProperty(
        name="Scene Animation",
        default=True,
        description="GLB/FBX: carry the rig's animation over the scene's frame range (its action, NLA strips, "
        "drivers), one key per frame, when it has one (without it a keyed face exports at rest)",
    )
    sequence: StringProperty(
        name="FLAME sequence",
        subtype="FILE_PATH",
        default="",
        description="GLB/FBX: a FLAME parameter sequence (.npz) to carry as the file's animation "
        "instead of the scene's",
    )
    #: on, as in Blender's own exporters: the file browser has already asked "replace?" (scripts
    #: that must not replace pass ``overwrite=False``; the batch command line asks for --overwrite)
    overwrite: bpy.props.BoolProperty(
        name="Overwrite",
        default=True,
        description="Replace a file of the export's name (off: an existing file is refused)",
    )

    @property
    def filename_ext(self) -> str:
        """ExportHelper's extension: the chosen format's."""
        return f".{self.file_format}"

    def invoke(self, context, event):
        """The file browser, at ``<the .blend's folder, else home>/<avatar name>.<format>``."""
        from .rig.animation import avatar_mesh, find_rig

        if not self.filepath:
            mesh = avatar_mesh(find_rig(context.object))
            folder = Path(bpy.path.abspath("//")) if bpy.data.filepath else Path.home()
            self.filepath = str(folder / f"{mesh.name if mesh else 'avatar'}{self.filename_ext}")
        return ExportHelper.invoke(self, context, event)

    def _path_format(self) -> str | None:
        """The export format the path's extension names (``.fbx`` -> ``"fbx"``), or None."""
        from .export import FORMATS

        suffix = Path(self.filepath or "").suffix.lower().lstrip(".")
        return suffix if suffix in FORMATS else None

    def check(self, context):
        """The file browser's name with the format's extension (so its "file exists" warning is
        right); until a format is chosen, the format follows the name's extension."""
        from .export import export_target

        if not self.filepath or self.filepath.endswith(("/", "\\")):
            return False
        named = self._path_format()
        if named and not self.properties.is_property_set("file_format"):
            self.file_format = named
        fixed = str(export_target(self.filepath, self.file_format, ""))
        if fixed != self.filepath:
            self.filepath = fixed
            return True
        return False

    def execute(self, context):
        from .export import check_replaceable, export_avatar, export_target
        from .rig.animation import avatar_mesh, find_rig

        rig = find_rig(context.object)
        mesh = avatar_mesh(rig)
        if mesh is None:
            self.report(
                {"ERROR"}, "diffhead: select an imported avatar (its mesh or armature) first"
            )
            return {"CANCELLED"}
        filepath = self.filepath or "//"
        # the path's extension names the format (a script's `filepath="anim.fbx"` writes FBX);
        # a format given as well must agree with it
        fmt, named = self.file_format, self._path_format()
        if named and named != fmt:
            if self.properties.is_property_set("file_format"):
                self.report(
                    {"ERROR"},
                    f"diffhead: the path {filepath} names {named.upper()} but the format is "
                    f"{fmt.upper()}: change one of them",
                )
                return {"CANCELLED"}
            fmt = named
        path = export_target(
            bpy.path.abspath(filepath) + ("/" if filepath.endswith(("/", "\\")) else ""),
            fmt,
            mesh.name,
        )  # a folder: the file named after the avatar
        try:  # the batch's rule too (`--overwrite`)
            check_replaceable(path, self.overwrite, "turn on Overwrite")
        except FileExistsError as exc:
            self.report({"ERROR"}, f"diffhead: {exc}")
            return {"CANCELLED"}
        # (Edit / Pose Mode and context overrides: export_avatar runs in a context of its own)
        active, selected = context.view_layer.objects.active, list(context.selected_objects)
        try:
            sequence = None
            if self.sequence:
                from .diffhead_formats.sequence import load_sequence

                sequence = load_sequence(bpy.path.abspath(self.sequence))
            elif self.use_scene_animation and fmt != "obj" and is_animated(rig):
                from .rig.animation import sample_sequence

                sequence, _ = sample_sequence(rig, context.scene)
            result = export_avatar(rig, mesh, fmt, path, self.correctives, sequence)
        except (RuntimeError, OSError, ValueError) as exc:
            self.report({"ERROR"}, f"diffhead: export failed: {exc}")
            return {"CANCELLED"}
        finally:
            for obj in context.view_layer.objects:
                obj.select_set(obj in selected)
            context.view_layer.objects.active = active
        from .rig.animation import (
            driven_bone_keys_warning,
            linked_duplicate_warning,
            rest_scale_warning,
        )

        for warning in (
            *result.warnings,
            linked_duplicate_warning(rig),
            rest_scale_warning(rig),
            driven_bone_keys_warning(rig),
        ):
            if warning:
                self.report({"WARNING"}, f"diffhead: {warning}")
        self.report({"INFO"}, f"diffhead: wrote {result.path}")
        return {"FINISHED"}


def _has_animation(obj) -> bool:
    """An action that plays (``rig.animation.playing_actions``) on ``obj`` or an object it is
    parented to."""
    from .rig.animation import playing_actions

    while obj is not None:
        if playing_actions(obj):
            return True
        obj = obj.parent
    return False


def is_animated(rig) -> bool:
    """Whether the rig moves over the scene's frames: its own action or NLA strips, or an
    animated object one of its bones' constraints follows (an eye target keyed alone moves the
    gaze, and an export must carry it)."""
    if _has_animation(rig):
        return True
    return any(
        not getattr(c, "mute", False) and _has_animation(getattr(c, "target", None))
        for pb in rig.pose.bones
        for c in pb.constraints
        if getattr(c, "target", None) is not rig
    )


class DIFFHEAD_OT_export_sequence(_OnAvatar, bpy.types.Operator, ExportHelper):
    """Write the active avatar's animation as a FLAME sequence (.npz: expression (T, E), pose (T, 15), the scene's fps), the file Import FLAME Sequence and `diffhead render --sequence` read"""

    bl_idname = names.OP_EXPORT_SEQUENCE
    bl_label = "Export FLAME Sequence"

    filename_ext = ".npz"
    filter_glob: StringProperty(default="*.npz", options={"HIDDEN"})
    use_scene_range: bpy.props.BoolProperty(
        name="Scene Frame Range",
        default=True,
        description="Export the scene's frame range (off: the range below)",
    )
    frame_start: bpy.props.IntProperty(name="Start", default=1)
    frame_end: bpy.props.IntProperty(name="End", default=250)
    overwrite: bpy.props.BoolProperty(
        name="Overwrite",
        default=True,
        description="Replace a file of this name (off: an existing file is refused)",
    )

    def execute(self, context):
        from .diffhead_formats.sequence import write_sequence
        from .rig.animation import find_rig, sample_sequence

        rig = find_rig(context.object)
        if rig is None:
            self.report(
                {"ERROR"}, "diffhead: select an imported avatar (its mesh or armature) first"
            )
            return {"CANCELLED"}
        if not self.filepath:
            self.report({"ERROR"}, "diffhead: name the sequence file to write")
            return {"CANCELLED"}
        from .export import check_replaceable

        path = Path(bpy.path.ensure_ext(bpy.path.abspath(self.filepath), ".npz"))
        try:
            check_replaceable(path, self.overwrite, "turn on Overwrite")
        except FileExistsError as exc:
            self.report({"ERROR"}, f"diffhead: {exc}")
            return {"CANCELLED"}
        scene = context.scene
        start, end = (None, None) if self.use_scene_range else (self.frame_start, self.frame_end)
        try:
            sequence, how = sample_sequence(rig, scene, start, end)
            path.parent.mkdir(parents=True, exist_ok=True)
            write_sequence(path, sequence)
        except (ValueError, OSError) as exc:
            self.report({"ERROR"}, f"diffhead: {exc}")
            return {"CANCELLED"}
        self.report(
            {"INFO"},
            f"diffhead: wrote {len(sequence)} frames at {sequence.fps:g} fps "
            f"({sequence.expression.shape[1]} expression components, from {how}) to {path}",
        )
        return {"FINISHED"}


def _drop_target(context) -> bool:
    """Drops that import: on the 3D view, or on the outliner's view layer."""
    area = context.area
    return area is not None and (
        area.type == "VIEW_3D"
        or (area.type == "OUTLINER" and area.spaces.active.display_mode == "VIEW_LAYER")
    )


class DIFFHEAD_FH_avatar(bpy.types.FileHandler):
    """Drag a bundle's avatar.json onto the 3D view (or the outliner) to import the avatar."""

    bl_idname = "DIFFHEAD_FH_avatar"
    bl_label = "diffhead Avatar"
    bl_import_operator = names.OP_IMPORT_AVATAR
    bl_file_extensions = ".json"

    @classmethod
    def poll_drop(cls, context):
        return _drop_target(context)


class DIFFHEAD_OT_check_python(bpy.types.Operator):
    """Check that the optimiser's Python imports diffhead and torch"""

    bl_idname = names.OP_CHECK_PYTHON
    bl_label = "Check Optimiser Python"

    def execute(self, context):
        prefs = preferences(context)
        ok, message = check_python(prefs.python if prefs else "")
        self.report({"INFO" if ok else "ERROR"}, f"diffhead: {message}")
        return {"FINISHED"} if ok else {"CANCELLED"}


class DIFFHEAD_OT_generate(bpy.types.Operator):
    """Generate an avatar for the prompt with the optimiser (a separate process), then import it"""

    bl_idname = names.OP_GENERATE
    bl_label = "Generate Avatar"

    @classmethod
    def poll(cls, context):
        return _no_job_running(cls)

    def execute(self, context):
        return _start_job(self, lambda: generation.prepare(context))


class DIFFHEAD_OT_edit_avatar(bpy.types.Operator):
    """Edit the selected avatar with a new prompt (diffhead edit, a separate process), then import the new avatar"""

    bl_idname = names.OP_EDIT
    bl_label = "Edit with Prompt"

    @classmethod
    def poll(cls, context):
        from .rig.animation import find_rig

        rig = find_rig(context.object)
        if rig is None:
            cls.poll_message_set(SELECT_AN_AVATAR)
            return False
        if names.BUNDLE_PROPERTY not in rig:
            cls.poll_message_set(
                "The selected avatar does not name the bundle it was imported from"
            )
            return False
        return _no_job_running(cls)

    def execute(self, context):
        from .rig.animation import find_rig

        return _start_job(self, lambda: generation.prepare(context, find_rig(context.object)))


def _start_job(operator, make_request) -> set[str]:
    """Start the job ``make_request()`` returns (Generate, an edit, a track): followed by its
    timer, or waited for in background mode."""
    if not generation.settle():
        operator.report({"ERROR"}, "diffhead: a job is already running")
        return {"CANCELLED"}
    try:
        request = make_request()
    except ValueError as exc:  # no optimiser Python, a bundle in the way, no video
        operator.report({"ERROR"}, f"diffhead: {exc}")
        return {"CANCELLED"}
    generation.start(request)
    if bpy.app.background:
        generation.wait()
        if State.error:
            operator.report({"ERROR"}, f"diffhead: {State.error}")
            return {"CANCELLED"}
        return {"FINISHED"}
    generation.watch()
    return {"FINISHED"}


class DIFFHEAD_OT_cancel(bpy.types.Operator):
    """Stop the running optimiser (its process group); the checkpoint is kept for resuming"""

    bl_idname = names.OP_CANCEL
    bl_label = "Cancel Generation"

    @classmethod
    def poll(cls, context):
        if State.job is None:
            cls.poll_message_set("No generation is running")
            return False
        return True

    def execute(self, context):
        job = State.job
        if generation.settle() or job.cancelling:  # no job (left), or SIGTERM sent: once is enough
            return {"CANCELLED"}
        job.request_cancel()
        State.status = job.cancel_message
        if not bpy.app.background:
            generation.watch()  # the timer finishes the job once the checkpoint is written
        self.report({"INFO"}, f"diffhead: {job.cancel_message}")
        return {"FINISHED"}

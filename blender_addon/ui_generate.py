"""Generating from the UI: settings, preferences, the Start / Cancel operators and the panel.

The optimiser runs as a child process (``jobs.OptimiserJob``); a ``bpy.app.timers`` callback
on the main thread reads its progress, updates the panel (progress, phase, ETA, latest
preview) and imports the bundle when it is done. In background mode (batch), Start waits.
Cancel sends SIGTERM once and the panel shows "saving checkpoint..." until the optimiser has
checkpointed at its next iteration boundary; only a child still running ``cancel_wait_s``
later (max(60 s, 5 x its slowest iteration)) is killed, and the panel says the run may be lost.
"""

from __future__ import annotations

import bpy
from bpy.props import EnumProperty, IntProperty, PointerProperty, StringProperty

from .diffhead_formats.constants import avatar_folder_name
from .diffhead_formats.protocol import CANCELLED_RETURNCODES, NOTE, PROGRESS
from .jobs import GenerateRequest, OptimiserJob, check_python, existing_avatar

PRESETS = [("paper", "Paper", "the paper's 20,000 iterations"), ("fast", "Fast", "5,000 iterations"),
           ("smoke", "Smoke", "tiny sizes, for a quick check")]
DEVICES = [("auto", "Auto", ""), ("cuda", "CUDA", ""), ("cpu", "CPU", "")]


class State:
    """The one job the UI runs at a time (module state: bpy data must not hold Python objects)."""

    job: OptimiserJob | None = None
    status: str = ""
    error: str = ""
    progress: float = 0.0
    preview: str = ""


def preferences(context):
    addon = context.preferences.addons.get(__package__)
    return addon.preferences if addon is not None else None


class DiffheadPreferences(bpy.types.AddonPreferences):
    bl_idname = __package__

    python: StringProperty(name="Optimiser Python", subtype="FILE_PATH",
                           description="Interpreter of the environment where diffhead (and torch) is installed")
    flame: StringProperty(name="FLAME model", subtype="FILE_PATH", description="Empty: the built-in stand-in head")
    model: StringProperty(name="Diffusion model", default="",
                          description="Hub id or folder; empty: stable-diffusion-v1-5/stable-diffusion-v1-5")
    sam: StringProperty(name="Segment Anything", default="",
                        description="Hub id or folder; empty: facebook/sam-vit-huge")
    device: EnumProperty(name="Device", items=DEVICES, default="auto")
    output: StringProperty(name="Output folder", subtype="DIR_PATH", default="//diffhead_avatars/")

    def draw(self, context):
        layout = self.layout
        for name in ("python", "flame", "model", "sam", "device", "output"):
            layout.prop(self, name)
        layout.operator("diffhead.check_python", icon="CHECKMARK")


class DiffheadSettings(bpy.types.PropertyGroup):
    prompt: StringProperty(name="Prompt", default="a zombie")
    preset: EnumProperty(name="Preset", items=PRESETS, default="fast")
    seed: IntProperty(name="Seed", default=0, min=0)
    iterations: IntProperty(name="Iterations", default=0, min=0, description="0: the preset's")
    model: StringProperty(name="Model", description="Override the preferences' diffusion model")
    sam: StringProperty(name="SAM", description="Override the preferences' Segment Anything model")
    flame: StringProperty(name="FLAME", subtype="FILE_PATH", description="Override the preferences' FLAME model")
    output: StringProperty(name="Output", subtype="DIR_PATH", description="Override the preferences' output folder")
    device: EnumProperty(name="Device", items=[("", "Preferences", "")] + DEVICES, default="")


class DIFFHEAD_OT_check_python(bpy.types.Operator):
    """Check that the optimiser's Python imports diffhead and torch"""

    bl_idname = "diffhead.check_python"
    bl_label = "Check Optimiser Python"

    def execute(self, context):
        prefs = preferences(context)
        ok, message = check_python(prefs.python if prefs else "")
        self.report({"INFO" if ok else "ERROR"}, f"diffhead: {message}")
        return {"FINISHED"} if ok else {"CANCELLED"}


def _request(context) -> GenerateRequest:
    s = context.scene.diffhead
    prefs = preferences(context)
    python = prefs.python if prefs else ""
    if not python:
        raise ValueError("set the optimiser's Python in the add-on preferences (Edit > Preferences > Add-ons > diffhead)")
    output = bpy.path.abspath(s.output or (prefs.output if prefs else "//diffhead_avatars/"))
    import os

    name = avatar_folder_name(s.prompt, s.seed)  # one avatar per folder: prompt and seed
    return GenerateRequest(prompt=s.prompt, out=os.path.join(output, name), python=python, preset=s.preset,
                           seed=s.seed, iterations=s.iterations, model=s.model or (prefs.model if prefs else ""),
                           sam=s.sam or (prefs.sam if prefs else ""),
                           flame=bpy.path.abspath(s.flame or (prefs.flame if prefs else "")),
                           device=s.device or (prefs.device if prefs else "auto"))


def _finish(job: OptimiserJob) -> None:
    if job.killed:
        State.error = job.cancel_message
        State.status = "killed"
    elif job.returncode == 0 and job.bundle:
        State.status = f"done: {job.bundle}"
        bpy.ops.diffhead.import_avatar(directory=job.bundle)
    elif job.returncode in CANCELLED_RETURNCODES:
        State.status = "cancelled (the checkpoint is kept: Start with the same settings resumes it)"
    else:
        State.error = job.error or f"the optimiser exited with code {job.returncode}"
        State.status = "failed"
    State.job = None


def _apply(events, job: OptimiserJob | None = None) -> None:
    for event in events:
        if event.get("event") == PROGRESS:
            State.progress = event["iteration"] / max(event["total"], 1)
            State.status = (f"{event['phase']} {event['iteration']}/{event['total']}, "
                            f"{event['it_per_s']:.1f} it/s, ETA {event['eta_s'] / 60:.1f} min")
            if event.get("preview"):
                State.preview = event["preview"]
        elif event.get("event") == NOTE:
            State.status = event["message"]
    if job is not None and job.cancelling:  # the saving state stays visible over the progress lines
        State.status = job.cancel_message


def _poll_timer():
    job = State.job
    if job is None:
        return None
    _apply(job.poll(), job)  # poll() also SIGKILLs a child still running past the Cancel wait
    if preview := State.preview:
        _show_preview(preview)
    for window in bpy.context.window_manager.windows:
        for area in window.screen.areas:
            if area.type == "VIEW_3D":
                area.tag_redraw()
    if not job.running and job.returncode is not None:
        _finish(job)
        return None
    return 0.5


def _show_preview(path: str) -> None:
    image = bpy.data.images.get("diffhead_preview")
    if image is None or image.filepath != path:
        try:
            if image is not None:
                bpy.data.images.remove(image)
            image = bpy.data.images.load(path, check_existing=False)
            image.name = "diffhead_preview"
            image.preview_ensure()
        except RuntimeError:
            pass


class DIFFHEAD_OT_generate(bpy.types.Operator):
    """Generate an avatar for the prompt with the optimiser (a separate process), then import it"""

    bl_idname = "diffhead.generate"
    bl_label = "Start"

    def execute(self, context):
        if State.job is not None:
            self.report({"ERROR"}, "diffhead: a job is already running")
            return {"CANCELLED"}
        try:
            request = _request(context)
        except ValueError as exc:
            self.report({"ERROR"}, f"diffhead: {exc}")
            return {"CANCELLED"}
        import os

        try:
            if existing_avatar(request.out, request.prompt, request.seed):
                raise ValueError(f"{request.out} already holds this prompt's avatar (seed {request.seed}): import it "
                                 "(diffhead Avatar > Import), or change the seed for another")
        except ValueError as exc:  # never replace a bundle, this prompt's or another's
            self.report({"ERROR"}, f"diffhead: {exc}")
            return {"CANCELLED"}
        if os.path.isdir(request.out + ".run"):
            request.extra.append("--resume")
        State.job, State.error, State.status, State.progress, State.preview = OptimiserJob(request), "", "starting", 0.0, ""
        State.job.start()
        if bpy.app.background:
            State.job.wait()
            _apply(State.job.poll())
            job = State.job
            _finish(job)
            if State.error:
                self.report({"ERROR"}, f"diffhead: {State.error}")
                return {"CANCELLED"}
            return {"FINISHED"}
        bpy.app.timers.register(_poll_timer, first_interval=0.5)
        return {"FINISHED"}


class DIFFHEAD_OT_cancel(bpy.types.Operator):
    """Stop the running optimiser (its process group); the checkpoint is kept for resuming"""

    bl_idname = "diffhead.cancel"
    bl_label = "Cancel"

    def execute(self, context):
        job = State.job
        if job is None or job.cancelling:  # SIGTERM once: a second one changes nothing
            return {"CANCELLED"}
        job.request_cancel()
        State.status = job.cancel_message
        self.report({"INFO"}, f"diffhead: {job.cancel_message}")
        return {"FINISHED"}


class DIFFHEAD_PT_generate(bpy.types.Panel):
    bl_label = "diffhead Generate"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "diffhead"

    def draw(self, context):
        layout = self.layout
        s = context.scene.diffhead
        for name in ("prompt", "preset", "seed", "iterations", "model", "sam", "flame", "output", "device"):
            layout.prop(s, name)
        row = layout.row()
        row.enabled = State.job is None
        row.operator(DIFFHEAD_OT_generate.bl_idname, icon="PLAY")
        if State.job is not None:
            layout.progress(factor=State.progress, text=State.status or "running")
            row = layout.row()
            row.enabled = not State.job.cancelling
            row.operator(DIFFHEAD_OT_cancel.bl_idname, icon="CANCEL")
            if State.job.cancelling:
                layout.label(text=State.job.cancel_message, icon="FILE_TICK")
        elif State.status:
            layout.label(text=State.status)
        if State.error:
            box = layout.box()
            for line in State.error.splitlines()[-4:]:
                box.label(text=line, icon="ERROR")
        image = bpy.data.images.get("diffhead_preview")
        if image is not None and image.preview is not None:
            layout.template_icon(icon_value=image.preview.icon_id, scale=8)


CLASSES = (DiffheadPreferences, DiffheadSettings, DIFFHEAD_OT_check_python, DIFFHEAD_OT_generate,
           DIFFHEAD_OT_cancel, DIFFHEAD_PT_generate)


def register():
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.Scene.diffhead = PointerProperty(type=DiffheadSettings)


def unregister():
    if State.job is not None:
        State.job.cancel()  # blocking: the checkpoint is written before the add-on goes
    if bpy.app.timers.is_registered(_poll_timer):
        bpy.app.timers.unregister(_poll_timer)
    del bpy.types.Scene.diffhead
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)

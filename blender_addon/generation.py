"""Generating from the UI: the bpy side of the optimiser job (the job itself is ``jobs``, bpy-free).

The optimiser runs as a child process (``jobs.OptimiserJob``); a ``bpy.app.timers`` callback
on the main thread reads its progress, updates the panel (progress, phase, ETA, latest
preview) and imports the bundle when it is done. In background mode (batch), Start waits.
Cancel sends SIGTERM once and the panel shows "saving checkpoint..." until the optimiser has
checkpointed (it abandons the iteration in progress and saves the last boundary's state,
within about a second); only a child still running ``cancel_wait_s``
later (max(60 s, 5 x its slowest iteration)) is killed, and the panel says the run may be lost.

The Start and Cancel operators are in ``operators``, the panel in ``panels``; this module
holds what they share: the job's :class:`State`, the request built from the settings, the
timer, and what happens when the job ends.
"""

from __future__ import annotations

import os

import bpy

from .diffhead_formats.constants import avatar_folder_name
from .diffhead_formats.layout import (
    META_FILE,
    bundle_identity,
    bundle_meta,
    check_avatar_folder,
    run_folder,
)
from .diffhead_formats.protocol import CANCELLED_RETURNCODES, NOTE, PROGRESS, STAGE, duration_text
from .jobs import GenerateRequest, OptimiserJob, TrackRequest
from .names import PREVIEW_IMAGE
from .properties import DEFAULT_OUTPUT, FROM_PREFERENCES, preferences, settings

POLL_INTERVAL_S = 0.5


class State:
    """The one job the UI runs at a time (module state: bpy data must not hold Python objects)."""

    job: OptimiserJob | None = None
    status: str = ""
    error: str = ""
    progress: float = 0.0
    preview: str = ""


def build_request(context) -> GenerateRequest:
    """The job for the scene's settings, the preferences filling what they leave empty."""
    s = settings(context)
    prefs = preferences(context)
    python = prefs.python if prefs else ""
    if not python:
        raise ValueError(
            "set the optimiser's Python in the add-on preferences (Edit > Preferences > Add-ons > diffhead)"
        )
    output = output_folder(s.output or (prefs.output if prefs else DEFAULT_OUTPUT))
    name = avatar_folder_name(s.prompt, s.seed)  # one avatar per folder: prompt and seed
    return GenerateRequest(
        prompt=s.prompt,
        out=os.path.join(output, name),
        python=python,
        preset=s.preset,
        seed=s.seed,
        iterations=s.iterations,
        model=s.model or (prefs.model if prefs else ""),
        sam=s.sam or (prefs.sam if prefs else ""),
        flame=bpy.path.abspath(s.flame or (prefs.flame if prefs else "")),
        device=(s.device if s.device != FROM_PREFERENCES else prefs.device if prefs else "auto"),
        offline=not online_access(),
    )


def output_folder(setting: str) -> str:
    """The absolute folder of an output setting. A ``//`` path is relative to the saved .blend;
    an unsaved file has no folder (Blender would take the working directory, wherever Blender
    was started from), so there it is relative to :data:`UNSAVED_OUTPUT_ROOT` in the home folder."""
    if setting.startswith("//") and not bpy.data.filepath:
        return os.path.join(os.path.expanduser("~"), UNSAVED_OUTPUT_ROOT, setting[2:])
    return bpy.path.abspath(setting)


#: where ``//`` output folders go while the .blend is unsaved (``~/diffhead/diffhead_avatars/`` by default)
UNSAVED_OUTPUT_ROOT = "diffhead"


def build_edit_request(context, rig) -> GenerateRequest:
    """The edit of ``rig``'s avatar with the scene's edit prompt: ``diffhead edit`` of the bundle
    the rig was imported from, into ``<output>/<slug>-<hash>`` of the new prompt and the source's
    seed, models and device as for Start."""
    from .names import BUNDLE_PROPERTY

    s = settings(context)
    source = str(rig.get(BUNDLE_PROPERTY, ""))
    meta = bundle_meta(source) if source else None
    if meta is None:
        raise ValueError(
            f"the avatar's bundle {source!r} is not there any more: import it again from its folder"
        )
    if not s.edit_prompt.strip():
        raise ValueError("type the edit's prompt first")
    try:
        seed = int(bundle_identity(meta)[1])
    except (ValueError, TypeError):
        raise ValueError(
            f"{source}/{META_FILE} has no run seed: not a bundle diffhead can edit"
        ) from None
    request = build_request(context)
    name = avatar_folder_name(s.edit_prompt, seed)
    return GenerateRequest(
        prompt=s.edit_prompt,
        out=os.path.join(os.path.dirname(request.out), name),
        python=request.python,
        seed=seed,
        iterations=s.iterations,
        model=request.model,
        sam=request.sam,
        device=request.device,
        offline=request.offline,
        edit_source=source,
        keep="" if s.edit_keep == "NONE" else s.edit_keep.lower(),
    )


def online_access() -> bool:
    """Blender's "Allow Online Access" (Preferences > System); off, the optimiser is started offline."""
    return bool(getattr(bpy.app, "online_access", True))


def prepare(context, rig=None) -> GenerateRequest:
    """:func:`build_request` (with ``rig``, :func:`build_edit_request`), refused (``ValueError``)
    when its folder holds a bundle, this prompt's or another's; ``--resume`` when a run of it
    was cancelled (its ``.run`` folder)."""
    request = build_request(context) if rig is None else build_edit_request(context, rig)
    if check_avatar_folder(request.out, request.prompt, request.seed):  # never replace a bundle
        raise ValueError(
            f"{request.out} already holds this prompt's avatar (seed {request.seed}): import it "
            "(diffhead Avatar > Import), or change the seed for another"
        )
    if run_folder(request.out).is_dir():
        request.extra.append("--resume")
    return request


def start(request: GenerateRequest) -> None:
    """Start the job (the state of the previous one cleared)."""
    State.job, State.error, State.status, State.progress, State.preview = (
        OptimiserJob(request),
        "",
        "starting",
        0.0,
        "",
    )
    State.job.start()


def wait() -> None:
    """Background mode: wait for the job, then finish it as the timer would."""
    State.job.wait()
    apply_events(State.job.poll())
    finish(State.job)


def watch() -> None:
    """The UI: follow the job from a timer on the main thread. The timer is persistent: opening
    another file keeps following the job (a plain timer was dropped with the old file, the job
    orphaned and Start refused until Blender restarted); the result goes into the open file."""
    if not bpy.app.timers.is_registered(poll_timer):
        bpy.app.timers.register(poll_timer, first_interval=POLL_INTERVAL_S, persistent=True)


def settle() -> bool:
    """Finish a job whose process has ended but that no timer has finished yet (True when there
    is no job left): Start and Cancel never stay stuck on a job that is gone."""
    job = State.job
    if job is None:
        return True
    if job.running:
        return False
    apply_events(job.poll(), job)
    if job.returncode is None and job.started:
        job.wait()  # it has ended: let the reader threads drain its last lines
        apply_events(job.poll(), job)
    finish(job)
    return True


def stop() -> None:
    """When the add-on goes (disabled, or Blender quitting: Blender disables every add-on
    first, and ``registration`` does at interpreter exit for the bpy module): ask a running job
    to stop, clear it and remove the timer. Not blocking (waiting for the
    checkpoint froze Blender for up to a minute with no feedback): the optimiser, in its own
    process group, abandons its iteration, writes its checkpoint and exits by itself,
    also once Blender has gone (a closed progress pipe is a request to stop too); the console
    says so."""
    job = State.job
    if job is not None:
        running = job.running
        job.request_cancel()
        State.job = None
        State.status = "stopped with the add-on" + (
            f": {job.cancel_message}" if job.cancel_message else ""
        )
        if running:
            print(
                f"diffhead: the add-on is going: the running generation (process {job.pid}) was asked to stop; it "
                "writes its checkpoint and exits by itself (Start with the same settings resumes it)",
                flush=True,
            )
    if bpy.app.timers.is_registered(poll_timer):
        bpy.app.timers.unregister(poll_timer)


def import_as_an_undo_step(folder: str, label: str) -> None:
    """Import a finished job's bundle as an undo step of its own, leaving the user's mode, active
    object and selection as they were (the import runs from a timer: done plainly, one Ctrl+Z
    took the user's next action and the avatar together, and it left Edit or Sculpt Mode and
    replaced the selection when the job ended, whatever the user was doing)."""
    view_layer = bpy.context.view_layer
    active, selected = view_layer.objects.active, [o for o in view_layer.objects if o.select_get()]
    mode = active.mode if active is not None else "OBJECT"
    try:
        bpy.ops.diffhead.import_avatar(
            directory=folder
        )  # in Object Mode (it leaves the user's mode)
    finally:
        _push_undo(label)  # the avatar, made in Object Mode: a step of the global undo
        for obj in view_layer.objects:
            obj.select_set(obj in selected)
        view_layer.objects.active = active
        if active is not None and mode != "OBJECT" and active.name in view_layer.objects:
            with bpy.context.temp_override(active_object=active, object=active):
                bpy.ops.object.mode_set(mode=mode)


def _push_undo(label: str) -> None:
    """One undo step named ``label``; from a timer the context may have no window: the first one's."""
    if bpy.ops.ed.undo_push.poll():
        bpy.ops.ed.undo_push(message=label)
        return
    windows = bpy.context.window_manager.windows
    if windows:
        with bpy.context.temp_override(window=windows[0]):
            if bpy.ops.ed.undo_push.poll():
                bpy.ops.ed.undo_push(message=label)


def finish(job: OptimiserJob) -> None:
    """The job has ended: import its bundle (a track: key its sequence on the avatar), or say
    why there is none."""
    if isinstance(job.request, TrackRequest):
        _finish_track(job)
    elif job.killed:
        State.error = job.cancel_message
        State.status = "killed"
    elif job.returncode == 0 and job.bundle:
        State.status = f"done: {job.bundle}"
        import_as_an_undo_step(job.bundle, "Import Generated Avatar")
    elif job.returncode in CANCELLED_RETURNCODES:
        State.status = "cancelled (the checkpoint is kept: Start with the same settings resumes it)"
    else:
        State.error = job.error or f"the optimiser exited with code {job.returncode}"
        State.status = "failed"
    State.job = None


def _finish_track(job: OptimiserJob) -> None:
    """Animate from Video has ended: the sequence keyed on its avatar as an NLA strip at the
    current frame (the avatar's own action stays), or why not."""
    request = job.request
    if job.returncode == 0 and job.sequence:
        from .diffhead_formats.sequence import load_sequence
        from .rig.animation import keyframe_sequence

        rig = bpy.data.objects.get(request.rig)
        if rig is None:
            State.error = f"the avatar {request.rig!r} is gone; the sequence is in {job.sequence}"
            State.status = "failed"
        else:
            scene = bpy.context.scene
            report = keyframe_sequence(rig, load_sequence(job.sequence), scene, as_strip=True)
            _push_undo("Animate from Video")
            State.status = f"done: {report}"
    elif job.returncode in CANCELLED_RETURNCODES or job.cancel_requested_at is not None:
        State.status = "tracking cancelled; nothing was written"
    else:
        State.error = job.error or f"the tracker exited with code {job.returncode}"
        State.status = "failed"
    State.job = None


def track_request(context, rig, video: str) -> TrackRequest:
    """Animate from Video's job for ``rig``: its bundle's head, the sequence beside the video
    (``<video>.track.npz``, or ``.track-2.npz`` ... where that exists: nothing is replaced)."""
    from .names import BUNDLE_PROPERTY

    prefs = preferences(context)
    python = prefs.python if prefs else ""
    if not python:
        raise ValueError(
            "set the optimiser's Python in the add-on preferences (Edit > Preferences > Add-ons > diffhead)"
        )
    bundle = rig.get(BUNDLE_PROPERTY, "")
    if not bundle or not os.path.isfile(os.path.join(bundle, META_FILE)):
        raise ValueError(
            f"{rig.name}'s bundle ({bundle or 'unknown'}) is not there any more: the tracker "
            "fits the avatar's own head and expression basis from it"
        )
    video = bpy.path.abspath(video)
    if not os.path.exists(video):
        raise ValueError(f"no such video, image or folder: {video}")
    stem = os.path.splitext(video.rstrip(os.sep))[0]
    out, n = f"{stem}.track.npz", 2
    while os.path.exists(out):
        out, n = f"{stem}.track-{n}.npz", n + 1
    return TrackRequest(video=video, bundle=bundle, out=out, rig=rig.name, python=python)


def apply_events(events, job: OptimiserJob | None = None) -> None:
    """The panel's progress and status from the optimiser's events."""
    for event in events:
        if event.get("event") == PROGRESS:
            State.progress = event["iteration"] / max(event["total"], 1)
            State.status = (
                f"{event['phase']} {event['iteration']}/{event['total']}, "
                f"{event['it_per_s']:.1f} it/s, ETA {duration_text(event.get('eta_s'))}"
            )
            if event.get("preview"):
                State.preview = event["preview"]
        elif event.get("event") in (NOTE, STAGE):
            State.status = event["message"]
    if job is not None and job.cancelling:  # the saving state stays visible over the progress lines
        State.status = job.cancel_message


def poll_timer():
    """The ``bpy.app.timers`` callback: seconds to the next call, None when the job has ended."""
    job = State.job
    if job is None:
        return None
    apply_events(job.poll(), job)  # poll() also SIGKILLs a child still running past the Cancel wait
    if preview := State.preview:
        show_preview(preview)
    for window in bpy.context.window_manager.windows:
        for area in window.screen.areas:
            if area.type == "VIEW_3D":
                area.tag_redraw()
    if not job.running and job.returncode is not None:
        finish(job)
        return None
    return POLL_INTERVAL_S


def preview_image():
    """The image the panel shows the latest preview in (None before the first)."""
    return bpy.data.images.get(PREVIEW_IMAGE)


def show_preview(path: str) -> None:
    image = preview_image()
    if image is None or image.filepath != path:
        try:
            if image is not None:
                bpy.data.images.remove(image)
            image = bpy.data.images.load(path, check_existing=False)
            image.name = PREVIEW_IMAGE
            image.preview_ensure()
        except RuntimeError:
            pass

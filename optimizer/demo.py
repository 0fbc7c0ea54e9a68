"""``diffhead demo OUT``: the whole product offline, in four steps, with no download.

The miniature world's small trained models (``docs/toy_world.md``: a diffusion model trained
here on renders of coloured stand-in heads, some wearing a hat) and its ``toy`` preset turn
one of the world's prompts, "a blue person wearing a hat", into a bundle; then a turntable
video of it and, where bpy is installed in a clone of the repository, the bundle imported into
a saved ``.blend`` (rendered at a non-neutral expression) and exported as GLB. Real avatars of
any prompt need the real Stable Diffusion and SAM weights and a GPU.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from diffhead_formats.protocol import EXIT_FAILED, NOTE, PROGRESS, duration_text, error_line

__all__ = ["run_demo", "DEMO_PROMPT", "DEMO_NAME"]

#: the demo's prompt (one of the miniature world's) and the name of its files
DEMO_PROMPT = "a blue person wearing a hat"
DEMO_NAME = "blue_hat"


def run_demo(out: Path) -> int:
    from .train.config import build_config
    from .train.loop import Trainer

    print(
        "demo: the miniature world's small trained models (docs/toy_world.md), no downloads; they know only"
    )
    print(
        "      the world's prompts (coloured heads, hats, hair): real avatars need Stable Diffusion, SAM and a GPU"
    )
    from . import cpu_threads

    if cpu_threads.chosen:  # how the CPU threads wait, chosen before torch loaded
        print(f"      {cpu_threads.chosen}")
    config = build_config(DEMO_PROMPT, "toy", overrides={"run.device": "cpu"})
    print(
        f"[1] prompt {DEMO_PROMPT!r}, the toy preset ({config.schedule.iterations} iterations, "
        f"{config.render.render_size} px renders), the stand-in head"
    )

    def report(event: dict) -> None:
        if event.get("event") == PROGRESS and event["iteration"] % 50 == 0:
            print(
                f"    iteration {event['iteration']}/{event['total']} ({event['phase']}), "
                f"{event['it_per_s']:.1f} it/s, ETA {duration_text(event.get('eta_s'))}"
            )
        elif event.get("event") == NOTE:
            print(f"    {event['message']}")

    start = time.perf_counter()
    bundle = Trainer(config, out / DEMO_NAME, progress=report).run()
    print(
        f"[2] avatar bundle written to {bundle} in {time.perf_counter() - start:.0f} s "
        f"(previews in {bundle / 'previews'})"
    )
    video = write_turntable(bundle, out / f"{DEMO_NAME}_turntable.mp4")
    print(f"    wrote {video}")
    return _demo_blender(bundle, out)


def write_turntable(bundle_dir: Path, out: Path, seconds: float = 4.8, size: int = 256) -> Path:
    """A turntable of the baked texture beside the textureless render (lit from the camera),
    on the CPU, over what the avatar was trained to be seen from (``trained_sweep_views``:
    the paper's front range, or the whole circle for a ``quality`` bundle)."""
    import torch

    from diffhead_formats.bundle import read_bundle

    from .bundle.renders import BundleViews, trained_sweep_views
    from .video import VideoConfig, render_frames, write_video

    config = VideoConfig(
        size=size,
        fps=25.0,
        texture="baked",
        geometry=True,
        background=1.0,
        light_follows_camera=True,
    )
    bundle = read_bundle(bundle_dir)
    frames = int(round(seconds * config.fps))
    views = trained_sweep_views(frames, bundle.num_expression, bundle.meta["config"]["run"])
    video = render_frames(
        BundleViews(bundle, config.size, torch.device("cpu")), views, config, None
    )
    return write_video(video, out, config.fps, len(views), None)


def _demo_blender(bundle: Path, out: Path) -> int:
    """The demo's last step: the bundle imported into a saved .blend, and a render of it."""
    from .blender_export import ExportError, blender_problem, export_bundle, run_blender_batch
    from .clips import SAMPLE, resolve_sequence

    problem = blender_problem()
    if problem is not None:
        print(f"[3] skipped the Blender step: {problem}")
        return 0
    blend, png, glb = out / f"{DEMO_NAME}.blend", out / f"{DEMO_NAME}.png", out / f"{DEMO_NAME}.glb"
    try:
        # --overwrite: a re-run of the demo replaces its own results, as it does the bundle and the video
        run_blender_batch("import", bundle, "--out", blend, "--render", png, "--overwrite")
        print(
            f"[3] imported into Blender as a rigged head: {blend}; rendered at a non-neutral expression: {png}"
        )
        # the shipped clip as the GLB's animation: the rig moves in any engine at once
        export_bundle(bundle, glb, "glb", sequence=resolve_sequence(SAMPLE, bundle), overwrite=True)
    except ExportError as exc:
        print(error_line(f"the Blender step failed: {exc}"), file=sys.stderr)
        return EXIT_FAILED
    print(f"[4] exported for other tools (Unity, Unreal, three.js), with the sample clip: {glb}")
    for line in next_steps(out):
        print(line)
    return 0


def next_steps(out: Path) -> list[str]:
    """What a user runs after the demo: another prompt of the world, the viewer, an export,
    each written as the user started diffhead (``next_steps.invocation``); the README's Next
    steps give the same."""
    from .next_steps import invocation

    run = invocation()
    return [
        "next:",
        f'  {run} generate "a red person with white hair" --preset toy --out {out / "red"}   # another of the '
        "world's prompts, about 2 minutes",
        f"  {run} view {out / DEMO_NAME}                  # the avatar in the browser (once: {run} view "
        "--install-three)",
        f"  {run} export {out / DEMO_NAME} --out {out / (DEMO_NAME + '.fbx')}"
        "   # GLB, FBX or OBJ for an engine",
        "  real avatars of any prompt: docs/real_use.md (FLAME, Stable Diffusion, SAM, a GPU)",
    ]

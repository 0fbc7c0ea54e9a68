"""The command line's grammar (bpy-free and torch-free: ``diffhead --help`` loads no model library).

One table of the flags that only name settings (:data:`SETTING_FLAGS`: generate takes them all,
edit and batch the ones they list), one ``--device`` (:func:`add_device_option`), one small
function per command that adds its flags, and :func:`build_parser`. The handlers, what each
command does, are :mod:`optimizer.cli`'s.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import re
import sys

__all__ = [
    "DEVICE_HELP",
    "device_name",
    "add_device_option",
    "add_overwrite_option",
    "positive_int",
    "non_negative_int",
    "finite_float",
    "SettingFlag",
    "SETTING_FLAGS",
    "EDIT_FLAGS",
    "BATCH_FLAGS",
    "add_setting_flags",
    "setting_overrides",
    "build_parser",
    "DefaultsHelpFormatter",
]


#: what --device takes everywhere (``optimizer.device.resolve_device``)
DEVICE_HELP = "auto (CUDA when there is a GPU), cpu, cuda or cuda:N"


def device_name(text: str) -> str:
    """``--device``'s type: auto, cpu, cuda or cuda:N (argparse names a wrong one)."""
    if text in ("auto", "cpu", "cuda") or re.fullmatch(r"cuda:\d+", text):
        return text
    raise argparse.ArgumentTypeError(f"{text!r}: expected {DEVICE_HELP}")


def _bounded_int(low: int):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r}: expected a whole number") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"{text!r}: must be at least {low}")
        return value

    parse.__name__ = f"whole number >= {low}"
    return parse


#: argparse types: whole numbers of at least 1 / 0, and a finite number
positive_int = _bounded_int(1)
non_negative_int = _bounded_int(0)


def finite_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a number") from None
    if value != value or value in (float("inf"), float("-inf")):
        raise argparse.ArgumentTypeError(f"{text!r}: expected a finite number")
    return value


def add_overwrite_option(parser: argparse.ArgumentParser, what: str) -> None:
    parser.add_argument("--overwrite", action="store_true", help=f"replace an existing {what}")


def add_device_option(
    parser: argparse.ArgumentParser, default: str | None = "auto", help: str = DEVICE_HELP
) -> None:
    """The one ``--device`` (``default`` None: the config's or the source bundle's)."""
    parser.add_argument("--device", type=device_name, default=default, help=help)


@dataclasses.dataclass(frozen=True)
class SettingFlag:
    """A flag that is only a name for one setting (``key``, given as ``KEY=VALUE`` to
    ``build_config``); ``options`` are add_argument's besides the help."""

    name: str
    key: str
    help: str
    options: tuple = ()


#: the flags of generate that name settings, the one table (edit and batch take some of them)
SETTING_FLAGS = {
    flag.name: flag
    for flag in (
        SettingFlag(
            "flame", "inputs.flame", "FLAME .pkl/.npz (default: the built-in stand-in head)"
        ),
        SettingFlag("uv", "inputs.uv", "head_template.obj or FLAME_texture.npz"),
        SettingFlag("masks", "inputs.masks", "FLAME_masks.pkl"),
        SettingFlag(
            "sequence",
            "inputs.sequence",
            "FLAME parameter sequence .npz to sample expressions and poses from",
        ),
        SettingFlag("model", "guidance.model", "Stable Diffusion hub id or folder"),
        SettingFlag(
            "controlnet",
            "guidance.controlnet",
            "landmark ControlNet hub id or folder (e.g. "
            "CrucibleAI/ControlNetMediaPipeFace; needs --landmarks)",
        ),
        SettingFlag(
            "landmarks",
            "inputs.landmarks",
            "FLAME -> MediaPipe landmark embedding .npz (mediapipe_landmark_embedding.npz)",
        ),
        SettingFlag(
            "sam",
            "segment.model",
            "Segment Anything hub id or folder (or, with --segmenter unet, the U-Net's folder)",
        ),
        SettingFlag(
            "segmenter",
            "segment.kind",
            "reference-mask segmenter: sam, background, unet (a segmentation U-Net's folder, "
            "such as the miniature world's own) or selfie (MediaPipe's, in the landmark "
            "detector: diffhead landmarks --install-detector)",
            (("choices", ("sam", "background", "unet", "selfie")),),
        ),
        SettingFlag(
            "seed",
            "run.seed",
            "the run's random seed (another seed, another avatar)",
            (("type", int),),
        ),
        SettingFlag("device", "run.device", DEVICE_HELP, (("type", device_name),)),
    )
}
#: edit's: the source bundle gives the rest
EDIT_FLAGS = ("model", "sam", "segmenter", "seed", "device")
#: batch's: every avatar's settings (the seed and a sequence are a row's)
BATCH_FLAGS = tuple(name for name in SETTING_FLAGS if name not in ("sequence", "seed"))


def add_setting_flags(parser: argparse.ArgumentParser, names, suffix: str = "") -> None:
    """``--NAME`` for each of ``names`` (:data:`SETTING_FLAGS`), its help ending in ``suffix``."""
    for name in names:
        flag = SETTING_FLAGS[name]
        parser.add_argument(f"--{name}", help=flag.help + suffix, **dict(flag.options))


def setting_overrides(args: argparse.Namespace, names) -> list[str]:
    """``KEY=VALUE`` (JSON) of each flag of ``names`` that was given."""
    return [
        f"{SETTING_FLAGS[name].key}={json.dumps(getattr(args, name))}"
        for name in names
        if getattr(args, name) is not None
    ]


def _add_make_offline_assets(sub, commands) -> None:
    p = sub.add_parser(
        "make-offline-assets", help="write the stand-in head and tiny offline models to DIR"
    )
    p.add_argument("dir", help="a new or empty folder (or an earlier one of this command's)")
    add_overwrite_option(p, "folder of this command's (what else it holds stays)")
    p.set_defaults(func=commands.cmd_make_offline_assets)


def _add_template(sub, commands) -> None:
    p = sub.add_parser(
        "template", help="prepare the optimiser's template from a head model and write it as OBJ"
    )
    p.add_argument("head", help="FLAME .pkl / .npz, or DIR/head.pkl from make-offline-assets")
    p.add_argument("--uv", help="head_template.obj or FLAME_texture.npz")
    p.add_argument("--masks", help="FLAME_masks.pkl")
    p.add_argument("--out", required=True, help="output .obj")
    p.add_argument("--base", action="store_true", help="write the un-enlarged base instead")
    p.add_argument("--enlarge-strength", type=finite_float, default=1.0)
    add_overwrite_option(p, "--out file (never the head model itself)")
    p.set_defaults(func=commands.cmd_template)


def _add_generate(sub, commands) -> None:
    from .train.presets import ABLATIONS, PRESETS

    p = sub.add_parser("generate", help="optimise an avatar for a prompt and write its bundle")
    p.add_argument("prompt")
    p.add_argument(
        "--out",
        required=True,
        help="bundle folder to write: new, empty, or this prompt and seed's bundle (replaced atomically "
        "at the end); anything else is refused",
    )
    add_setting_flags(p, SETTING_FLAGS)
    p.add_argument(
        "--preset",
        choices=tuple(PRESETS),
        help="the settings to start from (default: paper, the paper's 20,000 iterations; on a CPU "
        "name it to run it: toy and smoke take minutes)",
    )
    p.add_argument("--config", help="JSON file of settings (same sections as the saved config)")
    p.add_argument(
        "--set",
        action="append",
        metavar="SECTION.KEY=VALUE",
        help="override one setting (JSON value)",
    )
    p.add_argument(
        "--ablate", action="append", choices=sorted(ABLATIONS), help="the paper's ablations"
    )
    p.add_argument(
        "--iterations", type=int, help="iterations (the preset's schedule is scaled to it)"
    )
    p.add_argument("--resume", action="store_true", help="continue from OUT.run/checkpoint.pt")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace a bundle of another prompt or seed at --out, and discard a pending checkpoint "
        "(never anything that is not diffhead's)",
    )
    p.add_argument(
        "--progress",
        choices=("bar", "json"),
        default="bar",
        help="a progress bar on stderr, or one JSON object per line on stdout",
    )
    p.set_defaults(func=commands.cmd_generate, computes=True)


def _add_edit(sub, commands) -> None:
    from .train.presets import EDIT_FRACTION

    p = sub.add_parser(
        "edit",
        help="continue an avatar with a new prompt into a new bundle (the source is unchanged)",
    )
    p.add_argument("bundle", help="the avatar to edit (a bundle written with its avatar_state.pt)")
    p.add_argument("prompt", help='the new prompt, e.g. "a zombie wearing a hat"')
    p.add_argument("--out", required=True, help="the new bundle's folder (never the source)")
    p.add_argument(
        "--keep",
        choices=("geometry", "texture"),
        help="freeze one half: geometry (texture iterations only) or texture (geometry iterations only)",
    )
    p.add_argument(
        "--iterations",
        type=int,
        help=f"iterations (default: {EDIT_FRACTION:g} of the source run's, its schedule scaled)",
    )
    add_setting_flags(p, EDIT_FLAGS, suffix=" (default: the source's)")
    p.add_argument(
        "--set",
        action="append",
        metavar="SECTION.KEY=VALUE",
        help="override one setting (JSON value)",
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue an interrupted edit from OUT.run/checkpoint.pt",
    )
    p.add_argument("--overwrite", action="store_true", help="as for generate")
    p.add_argument("--progress", choices=("bar", "json"), default="bar")
    p.set_defaults(func=commands.cmd_edit, computes=True)


def _add_batch(sub, commands) -> None:
    from .train.presets import PRESETS

    p = sub.add_parser(
        "batch", help="many avatars, one bundle each, on this machine or a Ray cluster (resumable)"
    )
    p.add_argument(
        "prompts",
        help="prompts file: text (one a line, # comments), JSON or CSV with prompt, seed and "
        "settings per row",
    )
    p.add_argument(
        "--out", required=True, help="folder of the bundles (DIR/<slug>-<seed>/) and manifest.json"
    )
    p.add_argument("--preset", choices=tuple(PRESETS))
    seeds = p.add_mutually_exclusive_group()
    seeds.add_argument("--seeds", type=int, help="N avatars per prompt, seeds 0..N-1")
    seeds.add_argument(
        "--seed", type=int, help="the seed of every prompt without its own (default 0)"
    )
    p.add_argument(
        "--set", action="append", metavar="SECTION.KEY=VALUE", help="a setting for every avatar"
    )
    p.add_argument(
        "--engine",
        choices=("local", "ray"),
        default="local",
        help="local: one avatar after another, no Ray needed; ray: one Ray task per avatar",
    )
    p.add_argument(
        "--address", help="ray: the cluster (auto, or ray://HOST:PORT); default: a local Ray"
    )
    p.add_argument(
        "--gpus-per-avatar",
        type=float,
        help="ray: GPUs a task asks for (default: 0 with --device cpu or on a cluster without GPUs, else 1); "
        "a request no node of the cluster can meet is refused before anything runs",
    )
    p.add_argument(
        "--report-pending-after",
        type=float,
        default=120.0,
        metavar="SECONDS",
        help="ray: when avatars have waited this long for Ray resources with none running, say what they "
        "wait for and what the cluster has free (again after each further wait as long)",
    )
    p.add_argument(
        "--max-retries",
        type=int,
        default=2,
        help="times an avatar whose optimiser or worker died is resumed from its checkpoint",
    )
    p.add_argument("--progress", choices=("bar", "json"), default="bar")
    add_setting_flags(p, BATCH_FLAGS, suffix=" (every avatar)")
    p.add_argument("--config", help="JSON file of settings, as for generate (every avatar)")
    p.add_argument("--iterations", type=int, help="iterations, as for generate (every avatar)")
    p.set_defaults(func=commands.cmd_batch)


def _add_bench(sub, commands) -> None:
    from .train.presets import PRESETS

    p = sub.add_parser("bench", help="per-stage timings and peak memory")
    add_device_option(p)
    p.add_argument("--json", action="store_true", help="print JSON")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument(
        "--size",
        choices=("tiny", "sd15"),
        default="tiny",
        help="the guidance model: the tiny offline one, or SD 1.5's architecture with random weights",
    )
    p.add_argument(
        "--stages",
        default="iteration",
        help="comma-separated: iteration (the training loop), render, guidance, targets (the GPU check: "
        "paper and fast presets, and the compiled UNet on CUDA, against the speed targets of docs/performance.md), precision (the "
        "CFG-100 SDS gradient in float16 / bfloat16 against float32, --repeats draws)",
    )
    p.add_argument(
        "--preset", default="paper", choices=tuple(PRESETS), help="iteration: the preset to time"
    )
    p.add_argument(
        "--set",
        action="append",
        metavar="SECTION.KEY=VALUE",
        help='iteration: override one setting of the preset (JSON value), e.g. guidance.compile="reduce-overhead"',
    )
    p.set_defaults(func=commands.cmd_bench)


def _add_render(sub, commands) -> None:
    p = sub.add_parser("render", help="a video of a bundle: a FLAME sequence or a turntable")
    p.add_argument("bundle")
    p.add_argument("--out", required=True, help="output .mp4")
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument(
        "--sequence",
        help="FLAME parameter sequence .npz (expression (T, E), pose (T, 15)), or 'sample': "
        "the shipped clip of talking and blinking",
    )
    what.add_argument("--turntable", action="store_true", help="the neutral head turning around")
    p.add_argument("--frames", type=int, help="number of frames (turntable: 120; sequence: all)")
    p.add_argument("--fps", type=float, help="frame rate (default: the sequence's, else 25)")
    p.add_argument(
        "--size", type=int, default=512, help="frame height in pixels (a multiple of 16)"
    )
    p.add_argument(
        "--texture",
        choices=("baked", "decoded"),
        default="baked",
        help="baked: texture.png, no model needed; decoded: the latent texture through the VAE "
        "(the paper's renders; needs the Stable Diffusion model)",
    )
    p.add_argument(
        "--model",
        help="Stable Diffusion hub id or folder for --texture decoded (default: the bundle's)",
    )
    p.add_argument(
        "--geometry", action="store_true", help="add the textureless render side by side"
    )
    p.add_argument("--png-dir", help="also write every frame as PNG into this folder")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace an existing file at --out that diffhead did not write (never a folder)",
    )
    p.add_argument("--azimuth", type=float, default=0.0, help="sequence: camera azimuth in degrees")
    p.add_argument(
        "--sway", type=float, default=0.0, help="sequence: camera swing amplitude in degrees"
    )
    p.add_argument("--elevation", type=float, default=0.0)
    p.add_argument(
        "--sweep", type=float, default=360.0, help="turntable: degrees turned over the clip"
    )
    p.add_argument("--background", type=float, default=1.0, help="background grey level in [0, 1]")
    add_device_option(p)
    p.set_defaults(func=commands.cmd_render, computes=True)


def _add_evaluate(sub, commands) -> None:
    p = sub.add_parser("evaluate", help="CLIP R-Precision of bundles (the paper's Table 1)")
    p.add_argument(
        "bundles", nargs="+", help="bundle folders; each is scored against its own prompt"
    )
    p.add_argument(
        "--clip",
        action="append",
        metavar="ID|DIR",
        help="CLIP model (repeat for several; the table averages them). Default: the one "
        "the bundles record (avatars of the toy preset record the world's CLIP and its "
        "candidate prompts, optimizer/toy_world/weights/sd/clip and candidates.txt)",
    )
    p.add_argument("--renders", type=int, default=100, help="renders per bundle and look")
    p.add_argument("--size", type=int, default=224, help="render size in pixels")
    p.add_argument(
        "--texture",
        choices=("baked", "decoded"),
        default="decoded",
        help="the Color renders: decoded (default, the paper's): the latent texture through the "
        "Stable Diffusion VAE; baked: texture.png, no model needed",
    )
    p.add_argument(
        "--model",
        help="Stable Diffusion hub id or folder for the VAE of --texture decoded "
        "(default: the bundle's)",
    )
    p.add_argument(
        "--sequence",
        help="draw expressions and poses from this FLAME sequence (default: the built-in "
        "talking-like prior)",
    )
    p.add_argument("--prompts", help="text file of extra candidate prompts, one per line")
    p.add_argument(
        "--candidates",
        help="text file of the candidate prompts, one per line, in place of the paper's "
        "head prompts and the DreamFusion gallery (default: the list the bundles record, "
        "else the paper's)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", help="write the full report as JSON here")
    p.add_argument("--markdown", help="write the table as Markdown here")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace existing --json / --markdown files that diffhead did not write (never a folder)",
    )
    add_device_option(p)
    p.set_defaults(func=commands.cmd_evaluate, computes=True)


def _add_export(sub, commands) -> None:
    p = sub.add_parser(
        "export",
        help="a bundle as a rigged GLB or FBX for an engine (with a FLAME sequence as its "
        "animation), or a posed OBJ, through Blender's module (bpy)",
    )
    p.add_argument("bundle", help="bundle folder")
    p.add_argument("--out", required=True, help="the file to write (.glb, .fbx or .obj)")
    p.add_argument(
        "--format", choices=("glb", "fbx", "obj"), help="default: the one --out's name ends in"
    )
    p.add_argument(
        "--sequence",
        help="glb/fbx: a FLAME parameter sequence .npz carried as the file's animation, or "
        "'sample': the shipped clip of talking and blinking",
    )
    p.add_argument(
        "--expression", metavar="E0,E1,...", help="obj: expression coefficients (default: all 0)"
    )
    p.add_argument(
        "--pose",
        metavar="15 VALUES",
        help="obj: axis-angle radians of root, neck, jaw, left_eye, "
        "right_eye, comma-separated (default: all 0)",
    )
    p.add_argument(
        "--no-correctives",
        action="store_true",
        help="glb/fbx: leave out the pose-corrective morph targets",
    )
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    p.add_argument(
        "--python",
        default=sys.executable,
        help="a Python with bpy (Blender's module) if this one has none",
    )
    p.add_argument("--verbose", action="store_true", help="show Blender's own output (on stderr)")
    p.set_defaults(func=commands.cmd_export)


def _add_view(sub, commands) -> None:
    p = sub.add_parser(
        "view",
        help="a local web page that shows a bundle or GLB with three.js, driven by FLAME "
        "parameters",
    )
    p.add_argument(
        "source", nargs="?", help="bundle folder (exported to a temporary GLB; needs bpy) or a .glb"
    )
    p.add_argument("--port", type=int, default=8765, help="port on 127.0.0.1 (0: any free one)")
    p.add_argument(
        "--host",
        default="127.0.0.1",
        help="only 127.0.0.1 is accepted: the page serves local files",
    )
    p.add_argument(
        "--sequence",
        help="FLAME parameter sequence .npz the page can play, or 'sample': the shipped clip",
    )
    p.add_argument(
        "--three",
        help="a node_modules/three folder (default: $DIFFHEAD_THREE_DIR, else "
        "~/.cache/diffhead/web/node_modules/three)",
    )
    p.add_argument(
        "--install-three",
        action="store_true",
        help="npm install the pinned three.js into ~/.cache/diffhead/web (once)",
    )
    p.add_argument("--no-open", action="store_true", help="do not open a browser")
    p.set_defaults(func=commands.cmd_view)


def add_detector_python_option(p) -> None:
    """``--detector-python``: the Python MediaPipe's face mesh runs in (embed, track)."""
    p.add_argument(
        "--detector-python",
        help="a Python with mediapipe (default: $DIFFHEAD_DETECTOR_PYTHON, else the one "
        "`diffhead landmarks --install-detector` made)",
    )


def _add_landmarks(sub, commands) -> None:
    p = sub.add_parser(
        "landmarks",
        help="MediaPipe's trained face mesh beside diffhead: install it, and embed its "
        "468 landmarks on any head (the file --landmarks reads)",
    )
    p.add_argument(
        "--install-detector",
        action="store_true",
        help="make the detector's own virtual environment (mediapipe==0.10.14, numpy 2) in "
        "~/.cache/diffhead/detector (once)",
    )
    p.set_defaults(func=commands.cmd_landmarks)
    lm = p.add_subparsers(dest="landmarks_command")
    t = lm.add_parser(
        "embed",
        help="render the neutral head from several views, detect the landmarks, back-project "
        "them onto the mesh and write the embedding .npz",
    )
    t.add_argument("--flame", help="FLAME .pkl/.npz (default: the built-in stand-in head)")
    t.add_argument(
        "--bundle",
        metavar="DIR",
        help="embed on an avatar bundle's neutral head and write the embedding into its "
        "avatar.json (what the Blender add-on's expression presets and `diffhead evaluate` "
        "read); a bundle that has one already needs --overwrite",
    )
    t.add_argument(
        "--out",
        help="the embedding .npz to write (lmk_face_idx, lmk_b_coords, "
        "landmark_indices, as the FLAME site's); needed without --bundle",
    )
    t.add_argument("--size", type=positive_int, default=512, help="render size in pixels")
    t.add_argument(
        "--held-out",
        action="append",
        metavar="AZ,EL",
        help="a view to score the embedding in, degrees (repeat; default 20,0 -20,0 10,-5)",
    )
    t.add_argument(
        "--ringnet",
        help="RingNet's flame_static_embedding.pkl: report the 3D distances to its points "
        "(FLAME topology only)",
    )
    t.add_argument(
        "--compare",
        metavar="EMB.npz",
        help="another MediaPipe embedding of this head (e.g. the FLAME "
        "site's): report the 3D distances at the points both hold",
    )
    t.add_argument("--json", help="write the report here")
    t.add_argument(
        "--picture", help="write a PNG: the detected points on a render, and the embedding's"
    )
    add_detector_python_option(t)
    add_overwrite_option(t, "--out, --json or --picture file (never an input)")
    t.set_defaults(landmarks_func=commands.cmd_landmarks_embed)


def _add_toy_world(sub, commands) -> None:
    p = sub.add_parser(
        "toy-world",
        help="the miniature world (optimizer/toy_world, docs/toy_world.md): train its "
        "models, check its prior, measure the method in it",
    )
    toy = p.add_subparsers(dest="toy_command", required=True)
    t = toy.add_parser(
        "train",
        help="train the world's VAE, then its UNet and text encoder, then a CLIP model (in "
        "DIR/clip), into a Stable Diffusion pipeline folder DIR (deterministic given "
        "--seed and the step counts)",
    )
    t.add_argument(
        "dir",
        help="the pipeline folder to write: new, empty, or with --overwrite an earlier toy-world "
        "output (replaced at the end); checkpoints go to DIR.train/",
    )
    t.add_argument("--seed", type=int, default=0)
    t.add_argument(
        "--world",
        choices=("coarse", "fine"),
        default="coarse",
        help="the world's size: coarse (the shipped one: 128 px images, 16 x 16 latents) or fine "
        "(256 px, 32 x 32 latents, a four-level UNet; docs/toy_world.md)",
    )
    t.add_argument(
        "--minutes",
        type=finite_float,
        help="choose the step counts that take about this long on the reference CPU (fixed numbers, so "
        "the result does not depend on the machine's speed)",
    )
    t.add_argument(
        "--images", type=positive_int, help="world images rendered for training (default 2048)"
    )
    t.add_argument("--vae-steps", type=non_negative_int)
    t.add_argument("--unet-steps", type=non_negative_int)
    t.add_argument("--clip-steps", type=non_negative_int)
    t.add_argument("--segmenter-steps", type=non_negative_int)
    t.add_argument(
        "--segmenter-images",
        type=positive_int,
        help="world images decoded for the segmenter's training (default 1024)",
    )
    t.add_argument(
        "--threads",
        type=positive_int,
        default=1,
        help="torch CPU threads (default 1: see optimizer/toy_world/fit_models.py)",
    )
    t.add_argument("--resume", action="store_true", help="continue from DIR.train/checkpoint.pt")
    add_overwrite_option(t, "DIR of this command's (what else you keep in it stays)")
    t.set_defaults(func=commands.cmd_toy_world_train)
    t = toy.add_parser(
        "segmenter",
        help="train the world's segmenter alone (the last phase of train) on the VAE of a "
        "finished model folder DIR, into DIR/segmenter",
    )
    t.add_argument("dir", help="a toy-world train output (holds toy_world.json and vae/)")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--steps", type=non_negative_int, help="training steps (default 1000)")
    t.add_argument(
        "--images", type=positive_int, help="world images decoded for training (default 1024)"
    )
    t.add_argument("--threads", type=positive_int, default=1, help="torch CPU threads")
    add_overwrite_option(t, "DIR/segmenter")
    t.set_defaults(func=commands.cmd_toy_world_segmenter)
    from .train.presets import TOY_WORLD_MODEL

    t = toy.add_parser(
        "check",
        help="the prior checked first: sample world prompts with StableDiffusionPipeline "
        "and classify the samples with the world's CLIP (DIR/clip)",
    )
    t.add_argument(
        "--model",
        default=str(TOY_WORLD_MODEL),
        help="the world's pipeline folder (default: the shipped one)",
    )
    t.add_argument("--samples", type=positive_int, default=8, help="samples per prompt")
    t.add_argument("--steps", type=positive_int, default=25, help="sampling steps (PNDM)")
    t.add_argument("--guidance-scale", type=finite_float, default=7.5)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--json", help="write the report (per prompt and per attribute) here")
    t.add_argument("--grid", help="write a PNG of the samples, a row per prompt")
    add_overwrite_option(t, "--json or --grid file")
    t.add_argument(
        "--landmarks",
        action="store_true",
        help="also count the samples, renders and VAE round trips in which MediaPipe's face mesh finds "
        "a face (diffhead landmarks --install-detector)",
    )
    t.set_defaults(func=commands.cmd_toy_world_check)
    t = toy.add_parser(
        "measure",
        help="the world's measurements (docs/toy_world.md): generate avatars with the toy "
        "preset, evaluate them with the world's CLIP, measure face colour and crown "
        "height; continues where an earlier run into OUT stopped",
    )
    t.add_argument("out", help="folder for the avatars, logs and measurements.json")
    t.add_argument(
        "--groups",
        help="comma-separated groups (default all: main, the ablations no_seg, no_schedule, "
        "no_shading, and csd, nfsd, mask_silhouette, quality, and anchor: loss.anchor, beyond the "
        "paper)",
    )
    t.add_argument(
        "--seeds",
        type=positive_int,
        default=2,
        help="seeds of the main group (the others use the first, except with --prompts geometry)",
    )
    t.add_argument(
        "--prompts",
        choices=("main", "geometry"),
        default="main",
        help="main: six colour prompts held in and out; geometry: four colours each bald, with "
        "the hat and with the tall hat, every group on every seed, the ablations on the "
        "tall-hat prompts only (anchor on all)",
    )
    t.add_argument(
        "--jobs",
        type=positive_int,
        default=2,
        help="avatars generated at once (one thread each; at most the CPUs this process may use)",
    )
    t.add_argument(
        "--renders",
        type=positive_int,
        default=100,
        help="evaluation renders per avatar and look",
    )
    t.add_argument("--model", help="the world's pipeline folder (default: the shipped one)")
    t.add_argument(
        "--no-edit", action="store_true", help="skip the one diffhead edit (blue to red)"
    )
    t.add_argument(
        "--iterations",
        type=positive_int,
        help="iterations per avatar, the schedule scaled (default: the toy "
        "preset's 400; fewer for a quick look, not for the table)",
    )
    t.set_defaults(func=commands.cmd_toy_world_measure)


def _add_sample_clip(sub, commands) -> None:
    p = sub.add_parser(
        "sample-clip",
        help="write the sample clip (talking, blinking, looking about) as a FLAME sequence .npz",
    )
    p.add_argument("--out", required=True, help="the .npz to write")
    p.add_argument(
        "--head",
        choices=("standin", "flame"),
        default="standin",
        help="the stand-in's named expressions (with blinks), or FLAME's pose and two leading "
        "components (default: standin)",
    )
    p.add_argument("--seconds", type=finite_float, default=6.0)
    p.add_argument("--fps", type=finite_float, default=25.0)
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=commands.cmd_sample_clip)


def _add_track(sub, commands) -> None:
    p = sub.add_parser(
        "track",
        help="track a face in a video, an image or a folder of frames into a FLAME sequence "
        ".npz (MediaPipe's face mesh, then a fit of the camera, neck, jaw, gaze and "
        "expression per frame; docs/tracking.md)",
    )
    p.add_argument("source", help="a video (.mp4, .mov, ...), an image, or a folder of images")
    p.add_argument("--out", required=True, help="the sequence .npz to write")
    head = p.add_mutually_exclusive_group()
    head.add_argument(
        "--bundle",
        metavar="DIR",
        help="track with an avatar's own head and expression basis (its coefficients then "
        "drive that avatar; its landmark embedding where it has one)",
    )
    head.add_argument("--flame", help="FLAME .pkl/.npz (default: the built-in stand-in head)")
    p.add_argument(
        "--landmarks",
        metavar="EMB.npz",
        help="the head's FLAME -> MediaPipe embedding (default: the bundle's, else built on "
        "the head with the detector, about 7 s)",
    )
    p.add_argument(
        "--fov",
        type=finite_float,
        default=30.0,
        help="the camera's vertical field of view, degrees",
    )
    p.add_argument(
        "--smoothing",
        type=finite_float,
        default=0.0,
        help="temporal smoothing: the weight of every parameter's squared change between "
        "frames (0: none; stored in the output)",
    )
    p.add_argument(
        "--expression",
        type=non_negative_int,
        default=50,
        help="expression components fitted (at most the head's)",
    )
    p.add_argument(
        "--identity",
        type=non_negative_int,
        default=0,
        help="identity components fitted once over all frames (a FLAME file's; 0: none)",
    )
    p.add_argument("--steps", type=positive_int, default=120, help="fit steps (Adam)")
    p.add_argument(
        "--fps",
        type=finite_float,
        help="frames per second of an image folder (a video's own is used)",
    )
    p.add_argument(
        "--max-frames",
        type=positive_int,
        default=90_000,
        help="refuse longer inputs (default 90,000)",
    )
    add_detector_python_option(p)
    p.add_argument(
        "--progress",
        choices=("bar", "json"),
        default="bar",
        help="json: one event a line on stdout (docs: the protocol's progress and done events)",
    )
    add_overwrite_option(p, "--out file")
    p.set_defaults(func=commands.cmd_track, computes=True)


def _add_demo(sub, commands) -> None:
    p = sub.add_parser("demo", help="the end-to-end offline demo")
    p.add_argument("out", nargs="?", default="demo-out")
    p.set_defaults(func=commands.cmd_demo, computes=True)


def build_parser(commands=None) -> argparse.ArgumentParser:
    """The ``diffhead`` parser; each command's ``func`` is its handler in ``commands`` (default:
    :mod:`optimizer.cli`, imported when called, so that this module stays torch-free and apart)."""
    from . import __version__

    if commands is None:
        commands = importlib.import_module("optimizer.cli")

    parser = argparse.ArgumentParser(
        prog="diffhead", description="Text in, an animatable FLAME head avatar out."
    )
    parser.add_argument("--version", action="version", version=f"diffhead {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    _add_make_offline_assets(sub, commands)
    _add_template(sub, commands)
    _add_generate(sub, commands)
    _add_edit(sub, commands)
    _add_batch(sub, commands)
    _add_bench(sub, commands)
    _add_render(sub, commands)
    _add_evaluate(sub, commands)
    _add_export(sub, commands)
    _add_view(sub, commands)
    _add_landmarks(sub, commands)
    _add_toy_world(sub, commands)
    _add_sample_clip(sub, commands)
    _add_track(sub, commands)
    _add_demo(sub, commands)
    for command in sub.choices.values():  # every option's default shown in --help
        command.formatter_class = DefaultsHelpFormatter
    return parser


class DefaultsHelpFormatter(argparse.HelpFormatter):
    """Help that ends with the option's default when it has a telling one (not None, not a flag's
    False) and its text does not already say it."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if (
            action.option_strings
            and default not in (None, False, argparse.SUPPRESS)
            and text
            and "default" not in text
            and not isinstance(default, list)
        ):
            text += " (default: %(default)s)"
        return text

"""The ``diffhead`` command line (also ``python -m optimizer``).

Subcommands (each parses its flags, builds its config and hands over; the work is elsewhere):

- ``make-offline-assets DIR``: the stand-in head (``DIR/head.pkl``) and tiny random-weight
  Stable Diffusion, Segment Anything and CLIP models and a TAESD-architecture tiny
  autoencoder (``DIR/sd``, ``DIR/sam``, ``DIR/clip``, ``DIR/taesd``),
  so everything runs without the licensed FLAME model or a model download;
- ``template HEAD --out FILE.obj``: load a head model, prepare the optimiser's template
  (subdivided, lower neck removed, enlarged) and write it as an OBJ with UVs;
- ``generate PROMPT --out DIR``: the optimisation, ending in an avatar bundle;
- ``edit BUNDLE PROMPT --out DIR``: the same run continued from a bundle's trained state
  with a new prompt, into a new bundle;
- ``render BUNDLE --out FILE.mp4 (--sequence FILE.npz | --turntable)``: a video of a bundle;
- ``evaluate BUNDLE... --clip ID``: CLIP R-Precision as in the paper (``optimizer/evaluate``);
- ``batch PROMPTS --out DIR``: many avatars, locally or on Ray (``optimizer/batch``);
- ``bench``: per-stage timings and peak memory (``optimizer/profiling/bench.py``);
- ``view BUNDLE_OR_GLB``: a local web page (127.0.0.1) that shows the head with three.js and drives
  it from FLAME parameters (``optimizer/view``);
- ``toy-world train DIR``: the miniature world's models (``optimizer/toy_world``);
- ``demo OUT``: the end-to-end offline run (``optimizer/demo.py``).

Errors about user input go to stderr with exit code 2; nothing half-written is left behind.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import re
import sys
from pathlib import Path

from diffhead_formats.layout import CHECKPOINT_FILE
from diffhead_formats.protocol import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_USAGE, NOTE, PROGRESS, ROLLBACK, error_line

__all__ = ["main"]


def _cmd_make_offline_assets(args: argparse.Namespace) -> int:
    from .guidance.offline_models import write_offline_models
    from .head.standin import write_standin_head

    out = Path(args.dir)
    path = write_standin_head(out / "head.pkl")
    print(f"wrote the stand-in head: {path}")
    for name, folder in write_offline_models(out).items():
        print(f"wrote the tiny random-weight {name} model: {folder}")
    return 0


def _load(args: argparse.Namespace):
    from .head import load_head_model

    return load_head_model(args.head, uv=args.uv, masks=args.masks)


def _describe_template(head, template) -> list[str]:
    t = template.head
    offsets = (template.enlarge ** 2).sum(1) ** 0.5
    return [
        f"head model: {head.num_vertices} vertices, {len(head.faces)} faces, "
        f"{head.num_shape} identity / {head.num_expression} expression components, joints {', '.join(head.joint_names)}",
        f"template:   {t.num_vertices} vertices, {len(t.faces)} faces, {len(t.uv_coords)} UVs "
        f"(lower neck removed, mouth closed by {int(template.cavity.sum())} cavity faces, "
        "4-way subdivided, eyeballs kept)",
        f"enlarged:   offsets mean {1e3 * offsets.mean():.1f} mm, max {1e3 * offsets.max():.1f} mm; "
        f"joint change from the lower-neck removal {template.joint_refit_error:.2g} m",
    ]


def _cmd_template(args: argparse.Namespace) -> int:
    from .head import TemplateConfig, prepare_template
    from .head.obj import write_obj

    head = _load(args)
    config = TemplateConfig(enlarge_strength=args.enlarge_strength)
    template = prepare_template(head.arrays, config)
    vertices = template.base_vertices if args.base else template.enlarged_vertices
    write_obj(args.out, vertices, template.head.faces, template.head.uv_coords, template.head.uv_faces)
    for line in _describe_template(head, template):
        print(line)
    print(f"wrote {args.out}")
    return 0


def _cmd_toy_world_train(args: argparse.Namespace) -> int:
    from .toy_world.train import main_train

    return main_train(args)


def _cmd_toy_world_check(args: argparse.Namespace) -> int:
    import json

    from .atomic import atomic_write
    from .toy_world.prior import PriorCheckConfig, check_prior, markdown, save_grid

    config = PriorCheckConfig(per_prompt=args.samples, steps=args.steps, guidance_scale=args.guidance_scale,
                              seed=args.seed)
    if args.landmarks:
        from .landmarks.detector import FaceMeshDetector

        with FaceMeshDetector() as detect:
            report = check_prior(args.model, config=config, detect=detect)
    else:
        report = check_prior(args.model, config=config)
    print(markdown(report))
    if args.json:
        with atomic_write(args.json, "w") as fh:
            json.dump({k: v for k, v in report.items() if k != "images"}, fh, indent=1)
    if args.grid:
        save_grid(report, args.grid)
    return 0


def _cmd_toy_world_measure(args: argparse.Namespace) -> int:
    from .toy_world.measure import GROUPS, markdown, measure, pictures, plan

    groups = tuple(args.groups.split(",")) if args.groups else tuple(GROUPS)
    unknown = [g for g in groups if g not in GROUPS]
    if unknown:
        raise ValueError(f"toy-world measure: unknown group(s) {', '.join(unknown)}; choose from {', '.join(GROUPS)}")
    seeds = tuple(range(args.seeds))
    result = measure(args.out, plan(seeds, groups=groups), jobs=args.jobs, renders=args.renders, model=args.model,
                     edit=not args.no_edit, iterations=args.iterations)
    if "main" in groups:
        pictures(args.out, result)
    print(markdown(result))
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from .demo import run_demo

    return run_demo(Path(args.out))


#: what --device takes everywhere (``optimizer.device.resolve_device``)
DEVICE_HELP = "auto (CUDA when there is a GPU), cpu, cuda or cuda:N"


def device_name(text: str) -> str:
    """``--device``'s type: auto, cpu, cuda or cuda:N (argparse names a wrong one)."""
    if text in ("auto", "cpu", "cuda") or re.fullmatch(r"cuda:\d+", text):
        return text
    raise argparse.ArgumentTypeError(f"{text!r}: expected {DEVICE_HELP}")


def add_device_option(parser: argparse.ArgumentParser, default: str | None = "auto", help: str = DEVICE_HELP) -> None:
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
SETTING_FLAGS = {flag.name: flag for flag in (
    SettingFlag("flame", "inputs.flame", "FLAME .pkl/.npz (default: the built-in stand-in head)"),
    SettingFlag("uv", "inputs.uv", "head_template.obj or FLAME_texture.npz"),
    SettingFlag("masks", "inputs.masks", "FLAME_masks.pkl"),
    SettingFlag("sequence", "inputs.sequence", "FLAME parameter sequence .npz to sample expressions and poses from"),
    SettingFlag("model", "guidance.model", "Stable Diffusion hub id or folder"),
    SettingFlag("controlnet", "guidance.controlnet", "landmark ControlNet hub id or folder (e.g. "
                "CrucibleAI/ControlNetMediaPipeFace; needs --landmarks)"),
    SettingFlag("landmarks", "inputs.landmarks", "FLAME -> MediaPipe landmark embedding .npz "
                "(mediapipe_landmark_embedding.npz)"),
    SettingFlag("sam", "segment.model", "Segment Anything hub id or folder"),
    SettingFlag("segmenter", "segment.kind", "reference-mask segmenter", (("choices", ("sam", "background")),)),
    SettingFlag("seed", "run.seed", "the run's random seed (another seed, another avatar)", (("type", int),)),
    SettingFlag("device", "run.device", DEVICE_HELP, (("type", device_name),)),
)}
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
    import json

    return [f"{SETTING_FLAGS[name].key}={json.dumps(getattr(args, name))}" for name in names
            if getattr(args, name) is not None]


def _generate_config(args: argparse.Namespace):
    """The run's config from the command line: everything is ``build_config``'s, the flags are
    only names for settings."""
    from .train.config import build_config, load_config_file

    overrides = list(args.set or []) + setting_overrides(args, SETTING_FLAGS)  # after --set: the flag wins
    file = load_config_file(args.config) if args.config else None
    return build_config(args.prompt, args.preset or DEFAULT_PRESET, file, overrides, ablate=args.ablate or (),
                        iterations=args.iterations)


#: generate's preset when none is given: the paper's run (on a CPU only when asked for by name)
DEFAULT_PRESET = "paper"
#: seconds an iteration at Stable Diffusion 1.5's size takes on a 2-core CPU (docs/performance.md,
#: The training loop: 7.6-8.5 s), for the refusal's estimate
CPU_SECONDS_PER_SD15_ITERATION = 8.0


def check_cpu_preset(args: argparse.Namespace, config) -> None:
    """Issue 28 #3: on a CPU the paper's 20,000 iterations at Stable Diffusion 1.5's size take
    days; a run that chose nothing (no preset, iterations or config file) is refused with the
    estimate and the way to run it anyway. Named, it runs."""
    from .device import resolve_device

    chose = args.preset is not None or args.iterations is not None or args.config is not None
    if chose or config.schedule.iterations < 10_000 or resolve_device(config.run.device).type != "cpu":
        return
    hours = config.schedule.iterations * CPU_SECONDS_PER_SD15_ITERATION / 3600
    raise ValueError(f"no --preset given: the default, the paper's {config.schedule.iterations:,} iterations, would "
                     f"take about {hours:.0f} hours on this CPU at Stable Diffusion 1.5's size (about "
                     f"{CPU_SECONDS_PER_SD15_ITERATION:g} s an iteration on a 2-core machine, more with its mask "
                     "refreshes); give --preset paper to run it anyway, or choose --preset toy (the miniature "
                     "world, minutes), smoke (a check) or fast, or run on a GPU (--device cuda)")


def _cmd_generate(args: argparse.Namespace) -> int:
    config = _generate_config(args)
    check_cpu_preset(args, config)
    return _train(config, args)


def _edit_config(args: argparse.Namespace):
    """The edit's config: the source bundle's own config (its head model, template, sizes,
    seed), the new prompt, the avatar state to start from, ``--keep`` as schedule and optimiser
    settings, then the flags and ``--set`` as for generate (the rules: ``train.config.edit_config``)."""
    from diffhead_formats.bundle import read_bundle

    from .bundle.avatar_state import STATE_FILE, read_avatar_state
    from .train.config import edit_config

    source = read_bundle(args.bundle)
    if Path(args.out).resolve() == source.folder.resolve():
        raise ValueError(f"--out {args.out} is the source bundle: an edit never changes its source; choose another folder")
    state_path = source.folder / STATE_FILE
    read_avatar_state(state_path)  # checked before anything loads: a clear refusal for older bundles
    base = dict(source.meta.get("config") or {})
    if not base:
        raise ValueError(f"{source.folder}: avatar.json has no 'config': cannot continue its run")
    return edit_config(args.prompt, base, state_path, args.keep, args.iterations,
                       setting_overrides(args, EDIT_FLAGS) + list(args.set or []))


def _cmd_edit(args: argparse.Namespace) -> int:
    return _train(_edit_config(args), args)


def _train(config, args: argparse.Namespace) -> int:
    """Run ``config`` into ``args.out`` (generate and edit): the output policy, resume, the
    progress bar or JSON events, the bundle."""
    from .outputs import clean_run_dir, run_dir_of
    from .train.checkpoint import check_outputs, check_resumable
    from .train.lifecycle import write_json_line
    from .train.loop import RunInterrupted, Trainer

    # the output policy before anything loads: a refusal comes in a second, not after the models
    check_outputs(args.out, config, resume=args.resume, overwrite=args.overwrite)
    if args.resume:
        check_resumable(args.out, config)
    bar = None  # made once the parts are loaded: an error while loading is then a line of its own
    if args.progress == "json":
        report = write_json_line
    else:
        def report(event: dict) -> None:
            if event.get("event") == PROGRESS:
                bar.n = event["iteration"]
                losses = event["losses"]
                bar.set_postfix_str(f"{event['phase']} sds {losses['sds']:.3g}"
                                    + (f" seg {losses['seg']:.3g}" if "seg" in losses else ""), refresh=False)
                bar.refresh()
            elif event.get("event") in (NOTE, ROLLBACK):  # stderr, with the bar (tqdm.write's default is stdout)
                bar.write(f"diffhead: {event.get('message') or event}", file=sys.stderr)
    run_dir = run_dir_of(Path(args.out))
    fresh = not run_dir.exists()
    try:
        trainer = Trainer(config, args.out, progress=report, overwrite=args.overwrite)
        if args.progress != "json":
            from tqdm import tqdm

            bar = tqdm(total=config.schedule.iterations, desc="diffhead", unit="it", file=sys.stderr)
            bar.n = trainer.state.iteration
        try:
            bundle = trainer.run(resume=args.resume)
        except RunInterrupted as exc:
            print(f"diffhead: {exc}; continue with --resume", file=sys.stderr)
            return EXIT_INTERRUPTED
        finally:
            if bar is not None:
                bar.close()
    except BaseException:
        # a run that failed before its first checkpoint (a model that would not load) has nothing
        # to resume: its fresh OUT.run goes (issue 28 #2: wizard.run/ stayed behind)
        if fresh and not (run_dir / CHECKPOINT_FILE).exists():
            clean_run_dir(run_dir)
        raise
    if args.progress != "json":
        print(f"wrote the avatar bundle {bundle}")
    return 0


#: generate options a batch passes to every avatar as options (the per-avatar ones, prompt, seed and --out,
#: are its own); its flags of :data:`BATCH_FLAGS` reach each avatar as ``--set`` after the batch's own
#: ``--set`` (the flag wins, as in generate) and before the row's settings (a row's own value wins)
BATCH_OPTIONS = (("preset", "--preset"), ("iterations", "--iterations"), ("config", "--config"))


def _key(override: str) -> str:
    return override.split("=", 1)[0].strip()


def _batch_common_arguments(args: argparse.Namespace) -> tuple[str, ...]:
    """The generate arguments every avatar of the batch gets, before its row's ``--set``."""
    from .batch.rows import set_arguments

    options = [a for name, flag in BATCH_OPTIONS if getattr(args, name) is not None
               for a in (flag, str(getattr(args, name)))]
    flags = setting_overrides(args, BATCH_FLAGS)
    return (*options, *set_arguments([*(args.set or []), *flags]))


def _check_row_applies(row, iterations: int | None) -> None:
    """Refuse (``ValueError``) a row setting that its avatar would not run with: the schedule
    lengths that the batch's ``--iterations`` sets after every ``--set``. (``run.seed`` is refused
    when the file is read; every other row setting comes last and is applied.)"""
    from .train.config import SCALED_SCHEDULE_KEYS

    scaled = {f"schedule.{k}" for k in ("iterations", *SCALED_SCHEDULE_KEYS)}
    clash = [_key(o) for o in row.overrides if _key(o) in scaled]
    if iterations is not None and clash:
        raise ValueError(f"setting {clash[0]}: the batch's --iterations {iterations} sets the schedule of every "
                         "avatar (it would override this); drop one of them")


def _batch_row_config(args: argparse.Namespace, row):
    """The config a row's avatar will run with, as its ``generate`` builds it from the batch's
    arguments (:func:`_batch_common_arguments`): the batch's ``--set`` and flags, the row's
    settings, its seed last."""
    import json

    from .train.config import build_config, load_config_file

    overrides = [*(args.set or []), *setting_overrides(args, BATCH_FLAGS), *row.overrides, f"run.seed={json.dumps(row.seed)}"]
    file = load_config_file(args.config) if args.config else None
    return build_config(row.prompt, args.preset or DEFAULT_PRESET, file, overrides, iterations=args.iterations)


def _cmd_batch(args: argparse.Namespace) -> int:
    from diffhead_formats.protocol import event_line

    from .batch.avatar_run import requested_device
    from .batch.engines import BatchInterrupted, BatchSettings, run_batch
    from .batch.rows import ROW_SEED_KEY, read_rows

    if args.seeds is not None and args.seed is not None:
        raise ValueError("--seeds and --seed: give one (N seeds 0..N-1 per prompt, or the one seed S)")
    if any(_key(o) == ROW_SEED_KEY for o in args.set or []):
        raise ValueError(f"--set {ROW_SEED_KEY}: each avatar's seed is its row's (--seed S, --seeds N, or a row's "
                         "\"seed\"); it names the avatar's folder and bundle")
    if not 0 < args.report_pending_after < float("inf"):
        raise ValueError(f"--report-pending-after {args.report_pending_after:g}: must be a number of seconds above 0")
    rows = read_rows(args.prompts, seeds=args.seeds, seed=args.seed)
    common = _batch_common_arguments(args)

    def check(row) -> None:
        """A row's settings as its optimiser will read them (ValueError: the row fails, unrun)."""
        from .head.flame_file import check_head_file_makes_bundle

        _check_row_applies(row, args.iterations)
        config = _batch_row_config(args, row)
        if config.inputs.flame is not None:  # read once for all the rows that share it
            check_head_file_makes_bundle(config.inputs.flame)

    settings = BatchSettings(out=args.out, args=common, engine=args.engine, address=args.address,
                             device=requested_device(common), gpus_per_avatar=args.gpus_per_avatar,
                             max_retries=args.max_retries, report_pending_after=args.report_pending_after)
    report = (lambda event: print(event_line(event), flush=True)) if args.progress == "json" else None
    try:
        manifest = run_batch(rows, settings, report, check)
    except BatchInterrupted as stop:
        stopped = [e for e in stop.manifest.entries if e.status == "interrupted"]
        print(f"diffhead batch: interrupted ({stop.signal_name}): {len(stopped)} avatars stopped at their checkpoints; "
              f"run the same command again to resume ({stop.manifest.path})", file=sys.stderr)
        return EXIT_INTERRUPTED
    failed = [e for e in manifest.entries if e.status != "done"]
    if args.progress != "json":
        print(f"diffhead batch: {len(manifest.entries) - len(failed)} of {len(manifest.entries)} avatars done "
              f"({manifest.path})")
    for e in failed:
        print(f"diffhead batch: '{e.prompt}' (seed {e.seed}) {e.status}: {e.error}", file=sys.stderr)
    return EXIT_FAILED if failed else 0


def _decoder(model: str | None, bundle, device: str):
    """The VAE decode function for ``bundle``: ``model``, else the model the bundle was trained with."""
    from .guidance.sds import load_vae, vae_decode

    source = model or bundle.meta.get("config", {}).get("guidance", {}).get("model")
    if not source:
        raise ValueError(f"{bundle.folder}: the bundle does not name its Stable Diffusion model; pass --model")
    vae = load_vae(source, device)
    return lambda latents: vae_decode(vae, latents)


def _cmd_render(args: argparse.Namespace) -> int:
    from diffhead_formats.bundle import read_bundle
    from diffhead_formats.sequence import load_sequence
    from .bundle.renders import BundleViews, sequence_views, turntable_views
    from .device import resolve_device
    from .video import VideoConfig, check_video_targets, render_frames, write_video

    check_video_targets(args.out, args.png_dir, args.overwrite)  # before anything loads
    config = VideoConfig(size=args.size, fps=args.fps or 25.0, texture=args.texture, geometry=args.geometry,
                         background=args.background)
    bundle = read_bundle(args.bundle)
    device = resolve_device(args.device)
    if args.turntable:
        views = turntable_views(args.frames or 120, bundle.num_expression, args.elevation, args.sweep)
    else:
        sequence = load_sequence(args.sequence)
        if args.fps is None and sequence.fps:
            config.fps = sequence.fps
        views = sequence_views(sequence.expression, sequence.pose, args.azimuth, args.sway, args.elevation)
        views = views[: args.frames] if args.frames else views
    decode = _decoder(args.model, bundle, device) if args.texture == "decoded" else None
    frames = render_frames(BundleViews(bundle, config.size, device), views, config, decode)
    out = write_video(frames, args.out, config.fps, len(views), args.png_dir, overwrite=args.overwrite)
    print(f"wrote {out} ({len(views)} frames at {config.fps:g} fps" + (f"; PNG frames in {args.png_dir}" if args.png_dir else "") + ")")
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from .evaluate.run import EvaluateConfig, check_report_targets, evaluate, write_report
    from .device import resolve_device

    check_report_targets(args.json, args.markdown, args.overwrite)  # before anything loads
    config = EvaluateConfig(clip_models=args.clip, renders=args.renders, size=args.size, seed=args.seed,
                            texture=args.texture, sequence=args.sequence, extra_prompts=args.prompts,
                            candidates=args.candidates)
    device = resolve_device(args.device)
    decoders = {}
    if args.texture == "decoded":
        from diffhead_formats.bundle import read_bundle

        decoders = {b: _decoder(args.model, read_bundle(b), device) for b in args.bundles}
    report = evaluate(args.bundles, config, device=device, decoders=decoders)
    print(write_report(report, args.json, args.markdown, overwrite=args.overwrite))
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from .profiling.bench import main as bench_main

    return bench_main(device=args.device, as_json=args.json, repeats=args.repeats, size=args.size,
                      stages=tuple(args.stages.split(",")), preset=args.preset, overrides=args.set)


def _cmd_landmarks(args: argparse.Namespace) -> int:
    from .landmarks.detector import install_detector

    if args.install_detector:
        print(f"diffhead landmarks: the detector is installed; its Python is {install_detector()}")
        if args.landmarks_command is None:
            return 0
    if args.landmarks_command is None:
        raise ValueError("diffhead landmarks: name a command (embed) or --install-detector")
    return args.landmarks_func(args)


def _view_degrees(text: str) -> tuple[float, float]:
    """``"AZ,EL"`` -> ``(azimuth, elevation)`` in degrees; a clear error naming the value."""
    try:
        azimuth, elevation = (float(x) for x in text.split(","))
    except ValueError:
        raise ValueError(f"--held-out takes AZIMUTH,ELEVATION in degrees (e.g. 20,0), got {text!r}") from None
    return azimuth, elevation


def _cmd_landmarks_embed(args: argparse.Namespace) -> int:
    import json

    from .atomic import atomic_write
    from .landmarks.detector import FaceMeshDetector
    from .landmarks.embed import EmbedConfig, embed_head, picture, summary_lines, write_embedding

    if args.flame is not None:
        from .head.flame_file import read_head_file

        arrays = read_head_file(args.flame)
    else:
        from .toy_world.world import standin_arrays

        arrays = standin_arrays()
    held_out = [_view_degrees(view) for view in args.held_out] if args.held_out else None
    with FaceMeshDetector(args.detector_python) as detect:
        embedding, result = embed_head(arrays.v_template, arrays.faces, detect, EmbedConfig(size=args.size),
                                       **({"held_out": held_out} if held_out else {}), ringnet=args.ringnet,
                                       compare=args.compare, report=print)
        write_embedding(args.out, embedding)
        if args.picture:
            picture(arrays.v_template, arrays.faces, embedding, detect, args.picture, size=args.size)
    for line in summary_lines(result):
        print(line)
    if args.json:
        with atomic_write(args.json, "w") as fh:
            json.dump({"head": args.flame or "stand-in", **result}, fh, indent=1)
    print(f"diffhead landmarks: wrote {args.out} (pass it as --landmarks)")
    return 0


def _cmd_view(args: argparse.Namespace) -> int:
    from .view.server import install_three, serve

    if args.install_three:
        print(f"diffhead view: three.js installed in {install_three()}")
        if args.source is None:
            return 0
    if args.source is None:
        raise ValueError("diffhead view: name a bundle folder or a .glb (or --install-three)")
    return serve(args.source, port=args.port, sequence=args.sequence, three_dir=args.three,
                 open_browser=not args.no_open, host=args.host)


def _cmd_export(args: argparse.Namespace) -> int:
    from .export import export_bundle

    result = export_bundle(args.bundle, args.out, args.format, sequence=args.sequence, expression=args.expression,
                           pose=args.pose, correctives=not args.no_correctives, overwrite=args.overwrite,
                           python=args.python, verbose=args.verbose)
    for warning in result.warnings:
        print(f"diffhead export: warning: {warning}", file=sys.stderr)
    print(f"diffhead export: wrote {', '.join(result.files)}")
    return 0


def _add_make_offline_assets(sub) -> None:
    p = sub.add_parser("make-offline-assets", help="write the stand-in head and tiny offline models to DIR")
    p.add_argument("dir")
    p.set_defaults(func=_cmd_make_offline_assets)


def _add_template(sub) -> None:
    p = sub.add_parser("template", help="prepare the optimiser's template from a head model and write it as OBJ")
    p.add_argument("head", help="FLAME .pkl / .npz, or DIR/head.pkl from make-offline-assets")
    p.add_argument("--uv", help="head_template.obj or FLAME_texture.npz")
    p.add_argument("--masks", help="FLAME_masks.pkl")
    p.add_argument("--out", required=True, help="output .obj")
    p.add_argument("--base", action="store_true", help="write the un-enlarged base instead")
    p.add_argument("--enlarge-strength", type=float, default=1.0)
    p.set_defaults(func=_cmd_template)


def _add_generate(sub) -> None:
    from .train.presets import ABLATIONS, PRESETS

    p = sub.add_parser("generate", help="optimise an avatar for a prompt and write its bundle")
    p.add_argument("prompt")
    p.add_argument("--out", required=True,
                   help="bundle folder to write: new, empty, or this prompt and seed's bundle (replaced atomically "
                        "at the end); anything else is refused")
    add_setting_flags(p, SETTING_FLAGS)
    p.add_argument("--preset", choices=tuple(PRESETS),
                   help="the settings to start from (default: paper, the paper's 20,000 iterations; on a CPU "
                        "name it to run it: toy and smoke take minutes)")
    p.add_argument("--config", help="JSON file of settings (same sections as the saved config)")
    p.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE", help="override one setting (JSON value)")
    p.add_argument("--ablate", action="append", choices=sorted(ABLATIONS), help="the paper's ablations")
    p.add_argument("--iterations", type=int, help="iterations (the preset's schedule is scaled to it)")
    p.add_argument("--resume", action="store_true", help="continue from OUT.run/checkpoint.pt")
    p.add_argument("--overwrite", action="store_true",
                   help="replace a bundle of another prompt or seed at --out, and discard a pending checkpoint "
                        "(never anything that is not diffhead's)")
    p.add_argument("--progress", choices=("bar", "json"), default="bar",
                   help="a progress bar on stderr, or one JSON object per line on stdout")
    p.set_defaults(func=_cmd_generate)


def _add_edit(sub) -> None:
    from .train.presets import EDIT_FRACTION

    p = sub.add_parser("edit", help="continue an avatar with a new prompt into a new bundle (the source is unchanged)")
    p.add_argument("bundle", help="the avatar to edit (a bundle written with its avatar_state.pt)")
    p.add_argument("prompt", help='the new prompt, e.g. "a zombie wearing a hat"')
    p.add_argument("--out", required=True, help="the new bundle's folder (never the source)")
    p.add_argument("--keep", choices=("geometry", "texture"),
                   help="freeze one half: geometry (texture iterations only) or texture (geometry iterations only)")
    p.add_argument("--iterations", type=int,
                   help=f"iterations (default: {EDIT_FRACTION:g} of the source run's, its schedule scaled)")
    add_setting_flags(p, EDIT_FLAGS, suffix=" (default: the source's)")
    p.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE", help="override one setting (JSON value)")
    p.add_argument("--resume", action="store_true", help="continue an interrupted edit from OUT.run/checkpoint.pt")
    p.add_argument("--overwrite", action="store_true", help="as for generate")
    p.add_argument("--progress", choices=("bar", "json"), default="bar")
    p.set_defaults(func=_cmd_edit)


def _add_batch(sub) -> None:
    from .train.presets import PRESETS

    p = sub.add_parser("batch", help="many avatars, one bundle each, on this machine or a Ray cluster (resumable)")
    p.add_argument("prompts", help="prompts file: text (one a line, # comments), JSON or CSV with prompt, seed and "
                                   "settings per row")
    p.add_argument("--out", required=True, help="folder of the bundles (DIR/<slug>-<seed>/) and manifest.json")
    p.add_argument("--preset", choices=tuple(PRESETS))
    seeds = p.add_mutually_exclusive_group()
    seeds.add_argument("--seeds", type=int, help="N avatars per prompt, seeds 0..N-1")
    seeds.add_argument("--seed", type=int, help="the seed of every prompt without its own (default 0)")
    p.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE", help="a setting for every avatar")
    p.add_argument("--engine", choices=("local", "ray"), default="local",
                   help="local: one avatar after another, no Ray needed; ray: one Ray task per avatar")
    p.add_argument("--address", help="ray: the cluster (auto, or ray://HOST:PORT); default: a local Ray")
    p.add_argument("--gpus-per-avatar", type=float,
                   help="ray: GPUs a task asks for (default: 0 with --device cpu or on a cluster without GPUs, else 1); "
                        "a request no node of the cluster can meet is refused before anything runs")
    p.add_argument("--report-pending-after", type=float, default=120.0, metavar="SECONDS",
                   help="ray: when avatars have waited this long for Ray resources with none running, say what they "
                        "wait for and what the cluster has free (again after each further wait as long)")
    p.add_argument("--max-retries", type=int, default=2,
                   help="times an avatar whose optimiser or worker died is resumed from its checkpoint")
    p.add_argument("--progress", choices=("bar", "json"), default="bar")
    add_setting_flags(p, BATCH_FLAGS, suffix=" (every avatar)")
    p.add_argument("--config", help="JSON file of settings, as for generate (every avatar)")
    p.add_argument("--iterations", type=int, help="iterations, as for generate (every avatar)")
    p.set_defaults(func=_cmd_batch)


def _add_bench(sub) -> None:
    from .train.presets import PRESETS

    p = sub.add_parser("bench", help="per-stage timings and peak memory")
    add_device_option(p)
    p.add_argument("--json", action="store_true", help="print JSON")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--size", choices=("tiny", "sd15"), default="tiny",
                   help="the guidance model: the tiny offline one, or SD 1.5's architecture with random weights")
    p.add_argument("--stages", default="iteration",
                   help="comma-separated: iteration (the training loop), render, guidance, targets (the GPU check: "
                        "paper and fast presets, and the compiled UNet on CUDA, against the speed targets of docs/performance.md), precision (the "
                        "CFG-100 SDS gradient in float16 / bfloat16 against float32, --repeats draws)")
    p.add_argument("--preset", default="paper", choices=tuple(PRESETS), help="iteration: the preset to time")
    p.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE",
                   help="iteration: override one setting of the preset (JSON value), e.g. guidance.compile=\"reduce-overhead\"")
    p.set_defaults(func=_cmd_bench)


def _add_render(sub) -> None:
    p = sub.add_parser("render", help="a video of a bundle: a FLAME sequence or a turntable")
    p.add_argument("bundle")
    p.add_argument("--out", required=True, help="output .mp4")
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--sequence", help="FLAME parameter sequence .npz (expression (T, E), pose (T, 15))")
    what.add_argument("--turntable", action="store_true", help="the neutral head turning around")
    p.add_argument("--frames", type=int, help="number of frames (turntable: 120; sequence: all)")
    p.add_argument("--fps", type=float, help="frame rate (default: the sequence's, else 25)")
    p.add_argument("--size", type=int, default=512, help="frame height in pixels (a multiple of 16)")
    p.add_argument("--texture", choices=("baked", "decoded"), default="baked",
                   help="baked: texture.png, no model needed; decoded: the latent texture through the VAE "
                        "(the paper's renders; needs the Stable Diffusion model)")
    p.add_argument("--model", help="Stable Diffusion hub id or folder for --texture decoded (default: the bundle's)")
    p.add_argument("--geometry", action="store_true", help="add the textureless render side by side")
    p.add_argument("--png-dir", help="also write every frame as PNG into this folder")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing file at --out that diffhead did not write (never a folder)")
    p.add_argument("--azimuth", type=float, default=0.0, help="sequence: camera azimuth in degrees")
    p.add_argument("--sway", type=float, default=0.0, help="sequence: camera swing amplitude in degrees")
    p.add_argument("--elevation", type=float, default=0.0)
    p.add_argument("--sweep", type=float, default=360.0, help="turntable: degrees turned over the clip")
    p.add_argument("--background", type=float, default=1.0, help="background grey level in [0, 1]")
    add_device_option(p)
    p.set_defaults(func=_cmd_render)


def _add_evaluate(sub) -> None:
    p = sub.add_parser("evaluate", help="CLIP R-Precision of bundles (the paper's Table 1)")
    p.add_argument("bundles", nargs="+", help="bundle folders; each is scored against its own prompt")
    p.add_argument("--clip", action="append", required=True, metavar="ID|DIR",
                   help="CLIP model (repeat for several; the table averages them)")
    p.add_argument("--renders", type=int, default=100, help="renders per bundle and look")
    p.add_argument("--size", type=int, default=224, help="render size in pixels")
    p.add_argument("--texture", choices=("baked", "decoded"), default="decoded",
                   help="the Color renders: decoded (default, the paper's): the latent texture through the "
                        "Stable Diffusion VAE; baked: texture.png, no model needed")
    p.add_argument("--model", help="Stable Diffusion hub id or folder for the VAE of --texture decoded "
                                   "(default: the bundle's)")
    p.add_argument("--sequence", help="draw expressions and poses from this FLAME sequence (default: the built-in "
                                      "talking-like prior)")
    p.add_argument("--prompts", help="text file of extra candidate prompts, one per line")
    p.add_argument("--candidates", help="text file of the candidate prompts, one per line, in place of the paper's "
                                        "head prompts and the DreamFusion gallery (e.g. the toy world's: "
                                        "docs/toy_world.md)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", help="write the full report as JSON here")
    p.add_argument("--markdown", help="write the table as Markdown here")
    p.add_argument("--overwrite", action="store_true",
                   help="replace existing --json / --markdown files that diffhead did not write (never a folder)")
    add_device_option(p)
    p.set_defaults(func=_cmd_evaluate)


def _add_export(sub) -> None:
    p = sub.add_parser("export", help="a bundle as a rigged GLB or FBX for an engine (with a FLAME sequence as its "
                                      "animation), or a posed OBJ, through Blender's module (bpy)")
    p.add_argument("bundle", help="bundle folder")
    p.add_argument("--out", required=True, help="the file to write (.glb, .fbx or .obj)")
    p.add_argument("--format", choices=("glb", "fbx", "obj"), help="default: the one --out's name ends in")
    p.add_argument("--sequence", help="glb/fbx: a FLAME parameter sequence .npz carried as the file's animation")
    p.add_argument("--expression", metavar="E0,E1,...", help="obj: expression coefficients (default: all 0)")
    p.add_argument("--pose", metavar="15 VALUES", help="obj: axis-angle radians of root, neck, jaw, left_eye, "
                                                        "right_eye, comma-separated (default: all 0)")
    p.add_argument("--no-correctives", action="store_true", help="glb/fbx: leave out the pose-corrective morph targets")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    p.add_argument("--python", default=sys.executable,
                   help="a Python with bpy (Blender's module) if this one has none")
    p.add_argument("--verbose", action="store_true", help="show Blender's own output (on stderr)")
    p.set_defaults(func=_cmd_export)


def _add_view(sub) -> None:
    p = sub.add_parser("view", help="a local web page that shows a bundle or GLB with three.js, driven by FLAME "
                                    "parameters")
    p.add_argument("source", nargs="?", help="bundle folder (exported to a temporary GLB; needs bpy) or a .glb")
    p.add_argument("--port", type=int, default=8765, help="port on 127.0.0.1 (0: any free one)")
    p.add_argument("--host", default="127.0.0.1", help="only 127.0.0.1 is accepted: the page serves local files")
    p.add_argument("--sequence", help="FLAME parameter sequence .npz the page can play")
    p.add_argument("--three", help="a node_modules/three folder (default: $DIFFHEAD_THREE_DIR, else "
                                   "~/.cache/diffhead/web/node_modules/three)")
    p.add_argument("--install-three", action="store_true",
                   help="npm install the pinned three.js into ~/.cache/diffhead/web (once)")
    p.add_argument("--no-open", action="store_true", help="do not open a browser")
    p.set_defaults(func=_cmd_view)


def _add_landmarks(sub) -> None:
    p = sub.add_parser("landmarks", help="MediaPipe's trained face mesh beside diffhead: install it, and embed its "
                                         "468 landmarks on any head (the file --landmarks reads)")
    p.add_argument("--install-detector", action="store_true",
                   help="make the detector's own virtual environment (mediapipe==0.10.14, numpy 2) in "
                        "~/.cache/diffhead/detector (once)")
    p.set_defaults(func=_cmd_landmarks)
    lm = p.add_subparsers(dest="landmarks_command")
    t = lm.add_parser("embed", help="render the neutral head from several views, detect the landmarks, back-project "
                                    "them onto the mesh and write the embedding .npz")
    t.add_argument("--flame", help="FLAME .pkl/.npz (default: the built-in stand-in head)")
    t.add_argument("--out", required=True, help="the embedding .npz to write (lmk_face_idx, lmk_b_coords, "
                                                "landmark_indices, as the FLAME site's)")
    t.add_argument("--size", type=int, default=512, help="render size in pixels")
    t.add_argument("--held-out", action="append", metavar="AZ,EL",
                   help="a view to score the embedding in, degrees (repeat; default 20,0 -20,0 10,-5)")
    t.add_argument("--ringnet", help="RingNet's flame_static_embedding.pkl: report the 3D distances to its points "
                                     "(FLAME topology only)")
    t.add_argument("--compare", metavar="EMB.npz", help="another MediaPipe embedding of this head (e.g. the FLAME "
                                                        "site's): report the 3D distances at the points both hold")
    t.add_argument("--json", help="write the report here")
    t.add_argument("--picture", help="write a PNG: the detected points on a render, and the embedding's")
    t.add_argument("--detector-python", help="a Python with mediapipe (default: $DIFFHEAD_DETECTOR_PYTHON, else "
                                             "the one --install-detector made)")
    t.set_defaults(landmarks_func=_cmd_landmarks_embed)


def _add_toy_world(sub) -> None:
    p = sub.add_parser("toy-world", help="the miniature world (optimizer/toy_world, docs/toy_world.md): train its "
                                         "models, check its prior, measure the method in it")
    toy = p.add_subparsers(dest="toy_command", required=True)
    t = toy.add_parser("train", help="train the world's VAE, then its UNet and text encoder, then a CLIP model (in "
                                     "DIR/clip), into a Stable Diffusion pipeline folder DIR (deterministic given "
                                     "--seed and the step counts)")
    t.add_argument("dir", help="the pipeline folder to write: new, empty, or an earlier toy-world output (replaced "
                               "at the end); checkpoints go to DIR.train/")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--minutes", type=float,
                   help="choose the step counts that take about this long on the reference CPU (fixed numbers, so "
                        "the result does not depend on the machine's speed)")
    t.add_argument("--images", type=int, help="world images rendered for training (default 2048)")
    t.add_argument("--vae-steps", type=int)
    t.add_argument("--unet-steps", type=int)
    t.add_argument("--clip-steps", type=int)
    t.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1: see optimizer/toy_world/train.py)")
    t.add_argument("--resume", action="store_true", help="continue from DIR.train/checkpoint.pt")
    t.set_defaults(func=_cmd_toy_world_train)
    from .train.presets import TOY_WORLD_MODEL

    t = toy.add_parser("check", help="the prior checked first: sample world prompts with StableDiffusionPipeline "
                                     "and classify the samples with the world's CLIP (DIR/clip)")
    t.add_argument("--model", default=str(TOY_WORLD_MODEL), help="the world's pipeline folder (default: the shipped one)")
    t.add_argument("--samples", type=int, default=8, help="samples per prompt")
    t.add_argument("--steps", type=int, default=25, help="sampling steps (PNDM)")
    t.add_argument("--guidance-scale", type=float, default=7.5)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--json", help="write the report (per prompt and per attribute) here")
    t.add_argument("--grid", help="write a PNG of the samples, a row per prompt")
    t.add_argument("--landmarks", action="store_true",
                   help="also count the samples, renders and VAE round trips in which MediaPipe's face mesh finds "
                        "a face (diffhead landmarks --install-detector)")
    t.set_defaults(func=_cmd_toy_world_check)
    t = toy.add_parser("measure", help="the world's measurements (docs/toy_world.md): generate avatars with the toy "
                                       "preset, evaluate them with the world's CLIP, measure face colour and crown "
                                       "height; continues where an earlier run into OUT stopped")
    t.add_argument("out", help="folder for the avatars, logs and measurements.json")
    t.add_argument("--groups", help="comma-separated groups (default all: main, the ablations no_seg, no_schedule, "
                                    "no_shading, and csd, nfsd, mask_silhouette, quality)")
    t.add_argument("--seeds", type=int, default=2, help="seeds of the main group (the others use the first)")
    t.add_argument("--jobs", type=int, default=2, help="avatars generated at once (one thread each)")
    t.add_argument("--renders", type=int, default=100, help="evaluation renders per avatar and look")
    t.add_argument("--model", help="the world's pipeline folder (default: the shipped one)")
    t.add_argument("--no-edit", action="store_true", help="skip the one diffhead edit (blue to red)")
    t.add_argument("--iterations", type=int, help="iterations per avatar, the schedule scaled (default: the toy "
                                                  "preset's 400; fewer for a quick look, not for the table)")
    t.set_defaults(func=_cmd_toy_world_measure)


def _add_demo(sub) -> None:
    p = sub.add_parser("demo", help="the end-to-end offline demo")
    p.add_argument("out", nargs="?", default="demo-out")
    p.set_defaults(func=_cmd_demo)


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    parser = argparse.ArgumentParser(prog="diffhead", description="Text in, an animatable FLAME head avatar out.")
    parser.add_argument("--version", action="version", version=f"diffhead {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    _add_make_offline_assets(sub)
    _add_template(sub)
    _add_generate(sub)
    _add_edit(sub)
    _add_batch(sub)
    _add_bench(sub)
    _add_render(sub)
    _add_evaluate(sub)
    _add_export(sub)
    _add_view(sub)
    _add_landmarks(sub)
    _add_toy_world(sub)
    _add_demo(sub)
    for command in sub.choices.values():  # every option's default in --help (issue 28 #3, #10)
        command.formatter_class = DefaultsHelpFormatter
    return parser


class DefaultsHelpFormatter(argparse.HelpFormatter):
    """Help that ends with the option's default when it has a telling one (not None, not a flag's
    False) and its text does not already say it."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if (action.option_strings and default not in (None, False, argparse.SUPPRESS) and text
                and "default" not in text and not isinstance(default, list)):
            text += " (default: %(default)s)"
        return text


#: the libraries' own chatter, off in our commands unless the user set these (issue 28 #1: a
#: fallback warning per image processor and a "Writing model shards" bar per model drowned the
#: progress); the user's own setting wins, e.g. TRANSFORMERS_VERBOSITY=info
QUIET_LIBRARIES = {"TRANSFORMERS_VERBOSITY": "error", "DIFFUSERS_VERBOSITY": "error", "HF_HUB_DISABLE_PROGRESS_BARS": "1"}


def quiet_libraries() -> None:
    """Set :data:`QUIET_LIBRARIES` where the environment does not say otherwise, before any of
    those libraries is imported (they read it then); the children we start inherit it."""
    for name, value in QUIET_LIBRARIES.items():
        os.environ.setdefault(name, value)


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def stop_like_ctrl_c() -> None:
    """SIGTERM (a job system, ``kill``) as Ctrl-C: the command's clean-up runs (a render's
    ``.NAME.*.partial.mp4``, an export's child) and it exits 130, instead of dying where it
    stood (issue 28 #5). ``generate`` puts its own handlers over this one while it trains."""
    import signal

    from .train.lifecycle import main_thread

    if main_thread() and hasattr(signal, "SIGTERM"):
        signal.signal(signal.SIGTERM, _interrupt)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)  # first: --help needs no torch (the imports below do)
    quiet_libraries()
    if argv is None:  # the command line itself (not a caller's in-process use, whose handlers stay)
        stop_like_ctrl_c()
    from diffhead_formats.bundle import BundleError
    from .guidance.loading import ModelLoadError
    from .head import HeadFileError, UnsafePickleError

    try:
        return args.func(args)
    except (HeadFileError, UnsafePickleError, ModelLoadError, BundleError, FileNotFoundError,
            PermissionError, ValueError) as exc:
        print(error_line(str(exc)), file=sys.stderr)
        return EXIT_USAGE
    except (FloatingPointError, OSError) as exc:  # a failed run, or a full disk: nothing is lost (atomic writes)
        print(error_line(str(exc)), file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt:
        print("diffhead: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())

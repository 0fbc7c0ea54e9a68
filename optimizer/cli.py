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
- ``evaluate BUNDLE... [--clip ID]``: CLIP R-Precision as in the paper (``optimizer/evaluate``);
- ``batch PROMPTS --out DIR``: many avatars, locally or on Ray (``optimizer/batch``);
- ``bench``: per-stage timings and peak memory (``optimizer/profiling/bench.py``);
- ``view BUNDLE_OR_GLB``: a local web page (127.0.0.1) that shows the head with three.js and drives
  it from FLAME parameters (``optimizer/view``);
- ``export BUNDLE --out FILE``: GLB, FBX or OBJ through Blender's module (``optimizer/blender_export.py``);
- ``landmarks``: MediaPipe's face mesh and the landmark embedding (``optimizer/landmarks``);
- ``toy-world train|segmenter|check|measure``: the miniature world (``optimizer/toy_world``);
- ``sample-clip --out FILE.npz``: the shipped clip of talking and blinking (``optimizer/clips``);
- ``demo OUT``: the end-to-end offline run (``optimizer/demo.py``).

Each subcommand's handler is the public ``cmd_<name>`` here (``cli_parser`` binds them by
those names); the batch's row settings live in ``optimizer/batch/row_settings.py``.

Errors about user input go to stderr with exit code 2; nothing half-written is left behind.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from diffhead_formats.layout import CHECKPOINT_FILE
from diffhead_formats.protocol import (
    EXIT_FAILED,
    EXIT_INTERRUPTED,
    EXIT_USAGE,
    NOTE,
    PROGRESS,
    ROLLBACK,
    STAGE,
    error_line,
)

from .cli_parser import BATCH_FLAGS, EDIT_FLAGS, SETTING_FLAGS, build_parser, setting_overrides

__all__ = ["main", "build_parser"]


#: marks a folder as ``make-offline-assets``' own (only such a folder is written into again)
OFFLINE_ASSETS_MARKER = ".diffhead-offline-assets"


def cmd_make_offline_assets(args: argparse.Namespace) -> int:
    from .guidance.offline_models import write_offline_models
    from .head.standin import write_standin_head
    from .outputs import check_folder_target, claim_folder

    out = Path(args.dir)
    check_folder_target(out, OFFLINE_ASSETS_MARKER, "offline assets", overwrite=args.overwrite)
    claim_folder(out, OFFLINE_ASSETS_MARKER)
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
    offsets = (template.enlarge**2).sum(1) ** 0.5
    return [
        f"head model: {head.num_vertices} vertices, {len(head.faces)} faces, "
        f"{head.num_shape} identity / {head.num_expression} expression components, joints {', '.join(head.joint_names)}",
        f"template:   {t.num_vertices} vertices, {len(t.faces)} faces, {len(t.uv_coords)} UVs "
        f"(lower neck removed, mouth closed by {int(template.cavity.sum())} cavity faces, "
        "4-way subdivided, eyeballs kept)",
        f"enlarged:   offsets mean {1e3 * offsets.mean():.1f} mm, max {1e3 * offsets.max():.1f} mm; "
        f"joint change from the lower-neck removal {template.joint_refit_error:.2g} m",
    ]


def cmd_template(args: argparse.Namespace) -> int:
    from .head import TemplateConfig, prepare_template
    from .head.obj import write_obj
    from .outputs import check_file_target

    check_file_target(args.out, overwrite=args.overwrite, inputs=(args.head, args.uv, args.masks))
    head = _load(args)
    config = TemplateConfig(enlarge_strength=args.enlarge_strength)
    template = prepare_template(head.arrays, config)
    vertices = template.base_vertices if args.base else template.enlarged_vertices
    write_obj(
        args.out, vertices, template.head.faces, template.head.uv_coords, template.head.uv_faces
    )
    for line in _describe_template(head, template):
        print(line)
    print(f"wrote {args.out}")
    return 0


def cmd_toy_world_train(args: argparse.Namespace) -> int:
    from .toy_world.fit_models import main_train

    return main_train(args)


def cmd_toy_world_segmenter(args: argparse.Namespace) -> int:
    from .toy_world.fit_models import main_segmenter

    return main_segmenter(args)


def cmd_toy_world_check(args: argparse.Namespace) -> int:
    import json

    from .atomic import atomic_write
    from .outputs import check_file_targets
    from .toy_world.prior import PriorCheckConfig, check_prior, markdown, save_grid

    check_file_targets({"--json": args.json, "--grid": args.grid}, overwrite=args.overwrite)
    config = PriorCheckConfig(
        per_prompt=args.samples,
        steps=args.steps,
        guidance_scale=args.guidance_scale,
        seed=args.seed,
    )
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


def cmd_toy_world_measure(args: argparse.Namespace) -> int:
    from .toy_world.measure import (
        GROUPS,
        PROMPT_SETS,
        geometry_markdown,
        markdown,
        measure,
        pictures,
        plan,
    )

    groups = tuple(args.groups.split(",")) if args.groups else tuple(GROUPS)
    unknown = [g for g in groups if g not in GROUPS]
    if unknown:
        raise ValueError(
            f"toy-world measure: unknown group(s) {', '.join(unknown)}; choose from {', '.join(GROUPS)}"
        )
    seeds = tuple(range(args.seeds))
    result = measure(
        args.out,
        plan(seeds, prompts=PROMPT_SETS[args.prompts], groups=groups),
        jobs=args.jobs,
        renders=args.renders,
        model=args.model,
        edit=not args.no_edit,
        iterations=args.iterations,
    )
    if "main" in groups:
        pictures(args.out, result)
    print(markdown(result))
    if args.prompts == "geometry":
        print(geometry_markdown(result))
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from .demo import run_demo

    return run_demo(Path(args.out))


def _generate_config(args: argparse.Namespace):
    """The run's config from the command line: everything is ``build_config``'s, the flags are
    only names for settings."""
    overrides = list(args.set or []) + setting_overrides(
        args, SETTING_FLAGS
    )  # after --set: the flag wins
    return _config(args.prompt, args, overrides, ablate=args.ablate or ())


def _config(prompt: str, args: argparse.Namespace, overrides: list[str], ablate=()):
    """``build_config`` as generate calls it: ``--preset`` (else :data:`DEFAULT_PRESET`),
    ``--config``, the settings, ``--iterations``."""
    from .train.config import build_config, load_config_file

    file = load_config_file(args.config) if args.config else None
    return build_config(
        prompt,
        args.preset or DEFAULT_PRESET,
        file,
        overrides,
        ablate=ablate,
        iterations=args.iterations,
    )


#: generate's preset when none is given: the paper's run (on a CPU only when asked for by name)
DEFAULT_PRESET = "paper"
#: seconds an iteration at Stable Diffusion 1.5's size takes on a 2-core CPU (docs/performance.md,
#: The training loop: 7.6-8.5 s), for the refusal's estimate
CPU_SECONDS_PER_SD15_ITERATION = 8.0


def check_cpu_preset(args: argparse.Namespace, config) -> None:
    """On a CPU the paper's 20,000 iterations at Stable Diffusion 1.5's size take
    days; a run that chose nothing (no preset, iterations or config file) is refused with the
    estimate and the way to run it anyway. Named, it runs."""
    from .device import resolve_device

    chose = args.preset is not None or args.iterations is not None or args.config is not None
    if (
        chose
        or config.schedule.iterations < 10_000
        or resolve_device(config.run.device).type != "cpu"
    ):
        return
    hours = config.schedule.iterations * CPU_SECONDS_PER_SD15_ITERATION / 3600
    model = config.guidance.model
    if _model_on_disk(model):  # the real presets can run here, slowly
        from .train.presets import PRESETS

        fast = PRESETS["fast"]["schedule"]["iterations"] * CPU_SECONDS_PER_SD15_ITERATION / 3600
        others = (
            f"give --preset paper to run it anyway, or --preset fast (about {fast:.0f} hours here), "
            "or --preset toy (the miniature world, about 2 minutes)"
        )
    else:  # only what runs here: the world ships with diffhead, Stable Diffusion does not
        others = (
            "choose --preset toy (the miniature world, about 2 minutes); the paper's and the fast "
            f"preset need Stable Diffusion's weights ({model}), which are not on this machine: "
            "--model DIR once you have them (give --preset paper to run it anyway)"
        )
    raise ValueError(
        f"no --preset given: the default, the paper's {config.schedule.iterations:,} iterations, would "
        f"take about {hours:.0f} hours on this CPU at Stable Diffusion 1.5's size (about "
        f"{CPU_SECONDS_PER_SD15_ITERATION:g} s an iteration, an estimate measured on a 2-core machine "
        f"in 2026-12, more with its mask refreshes); {others}"
    )


def _model_on_disk(model: str) -> bool:
    """Whether ``model`` can load without the network: a folder, or a hub id in the hub's cache."""
    from pathlib import Path

    if Path(model).expanduser().is_dir():
        return True
    try:
        from huggingface_hub import try_to_load_from_cache

        return isinstance(try_to_load_from_cache(model, "model_index.json"), str)
    except Exception:  # noqa: BLE001 - not a hub id either: not on disk
        return False


def cmd_generate(args: argparse.Namespace) -> int:
    config = _generate_config(args)
    check_cpu_preset(args, config)
    warn_outside_world(config)
    return _train(config, args)


def warn_outside_world(config) -> str | None:
    """A prompt for the miniature world's models with words their tokenizer does not know as
    words (it spells them out letter by letter, so they mean nothing to the models): one line
    on stderr naming them and the world's words; returned (None when every word is known or
    the models are not the world's)."""
    from .toy_world.models import unknown_words, world_vocabulary

    vocabulary = world_vocabulary(config.guidance.model)
    if vocabulary is None:
        return None
    unknown = unknown_words(config.prompt, vocabulary)
    if not unknown:
        return None
    line = (
        f"warning: the miniature world's models know no word {', '.join(repr(w) for w in unknown)} "
        f"of the prompt (their tokenizer spells it out letter by letter, so it means nothing to "
        f"them); the world's words: {', '.join(sorted(vocabulary))}"
    )
    print(line, file=sys.stderr)
    return line


def _edit_config(args: argparse.Namespace):
    """The edit's config: the source bundle's own config (its head model, template, sizes,
    seed), the new prompt, the avatar state to start from, ``--keep`` as schedule and optimiser
    settings, then the flags and ``--set`` as for generate (the rules: ``train.config.edit_config``)."""
    from diffhead_formats.bundle import read_bundle

    from .bundle.avatar_state import STATE_FILE, read_avatar_state
    from .train.config import edit_config

    source = read_bundle(args.bundle)
    if Path(args.out).resolve() == source.folder.resolve():
        raise ValueError(
            f"--out {args.out} is the source bundle: an edit never changes its source; choose another folder"
        )
    state_path = source.folder / STATE_FILE
    read_avatar_state(
        state_path
    )  # checked before anything loads: a clear refusal for older bundles
    base = dict(source.meta.get("config") or {})
    if not base:
        raise ValueError(f"{source.folder}: avatar.json has no 'config': cannot continue its run")
    return edit_config(
        args.prompt,
        base,
        state_path,
        args.keep,
        args.iterations,
        setting_overrides(args, EDIT_FLAGS) + list(args.set or []),
    )


def cmd_edit(args: argparse.Namespace) -> int:
    config = _edit_config(args)
    warn_outside_world(config)
    return _train(config, args)


def _train(config, args: argparse.Namespace) -> int:
    """Run ``config`` into ``args.out`` (generate and edit): the output policy, resume, the
    progress bar or JSON events, the bundle."""
    from diffhead_formats.layout import run_folder

    from .outputs import clean_run_dir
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
                bar.set_postfix_str(
                    f"{event['phase']} sds {losses['sds']:.3g}"
                    + (f" seg {losses['seg']:.3g}" if "seg" in losses else ""),
                    refresh=False,
                )
                bar.refresh()
            elif event.get("event") in (NOTE, ROLLBACK, STAGE):
                line = f"diffhead: {event.get('message') or event}"
                if bar is None:  # the set-up, before the bar exists
                    print(line, file=sys.stderr, flush=True)
                else:  # stderr, with the bar (tqdm.write's default is stdout)
                    bar.write(line, file=sys.stderr)

    run_dir = run_folder(args.out)
    fresh = not run_dir.exists()
    from . import cpu_threads

    if cpu_threads.chosen:  # how the CPU threads wait, chosen before torch loaded; on stderr:
        # stdout's first event stays the run's own (a reader that stops after it, `| head -1`)
        print(f"diffhead: {cpu_threads.chosen}", file=sys.stderr, flush=True)
    try:
        trainer = Trainer(config, args.out, progress=report, overwrite=args.overwrite)
        if args.progress != "json":
            from tqdm import tqdm

            bar = tqdm(
                total=config.schedule.iterations, desc="diffhead", unit="it", file=sys.stderr
            )
            bar.n = trainer.recipe.state.iteration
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
        # to resume: its fresh OUT.run goes (it would otherwise stay behind)
        if fresh and not (run_dir / CHECKPOINT_FILE).exists():
            clean_run_dir(run_dir)
        raise
    if args.progress != "json":
        from .next_steps import after_generate

        print(f"wrote the avatar bundle {bundle}")
        for line in after_generate(Path(bundle)):
            print(line)
    return 0


def _batch_row_config(args: argparse.Namespace, row):
    """The config a row's avatar will run with, as its ``generate`` builds it from the batch's
    arguments (``batch.row_settings``)."""
    from .batch.row_settings import row_overrides

    return _config(
        row.prompt, args, row_overrides(args.set or [], setting_overrides(args, BATCH_FLAGS), row)
    )


def cmd_batch(args: argparse.Namespace) -> int:
    from diffhead_formats.protocol import event_line

    from .batch.avatar_run import requested_device
    from .batch.engines import BatchInterrupted, BatchSettings, run_batch
    from .batch.row_settings import (
        BATCH_OPTIONS,
        check_row_applies,
        common_arguments,
        override_key,
    )
    from .batch.rows import ROW_SEED_KEY, read_prompt_rows

    if args.seeds is not None and args.seed is not None:
        raise ValueError(
            "--seeds and --seed: give one (N seeds 0..N-1 per prompt, or the one seed S)"
        )
    if any(override_key(o) == ROW_SEED_KEY for o in args.set or []):
        raise ValueError(
            f"--set {ROW_SEED_KEY}: each avatar's seed is its row's (--seed S, --seeds N, or a row's "
            '"seed"); it names the avatar\'s folder and bundle'
        )
    if not 0 < args.report_pending_after < float("inf"):
        raise ValueError(
            f"--report-pending-after {args.report_pending_after:g}: must be a number of seconds above 0"
        )
    rows = read_prompt_rows(args.prompts, seeds=args.seeds, seed=args.seed)
    common = common_arguments(
        {name: getattr(args, name) for name, _ in BATCH_OPTIONS},
        args.set or [],
        setting_overrides(args, BATCH_FLAGS),
    )

    def check(row) -> None:
        """A row's settings as its optimiser will read them (ValueError: the row fails, unrun)."""
        from .head.flame_file import check_head_file_makes_bundle

        check_row_applies(row, args.iterations)
        config = _batch_row_config(args, row)
        if config.inputs.flame is not None:  # read once for all the rows that share it
            check_head_file_makes_bundle(config.inputs.flame)

    settings = BatchSettings(
        out=args.out,
        args=common,
        engine=args.engine,
        address=args.address,
        device=requested_device(common),
        gpus_per_avatar=args.gpus_per_avatar,
        max_retries=args.max_retries,
        report_pending_after=args.report_pending_after,
    )
    report = (
        (lambda event: print(event_line(event), flush=True)) if args.progress == "json" else None
    )
    try:
        manifest = run_batch(rows, settings, report, check)
    except BatchInterrupted as stop:
        stopped = [e for e in stop.manifest.entries if e.status == "interrupted"]
        print(
            f"diffhead batch: interrupted ({stop.signal_name}): {len(stopped)} avatars stopped at their checkpoints; "
            f"run the same command again to resume ({stop.manifest.path})",
            file=sys.stderr,
        )
        return EXIT_INTERRUPTED
    failed = [e for e in manifest.entries if e.status != "done"]
    from .batch.contact import write_contact_sheet

    contact, why_not = write_contact_sheet(args.out, manifest)
    if args.progress != "json":
        from .next_steps import after_batch

        print(
            f"diffhead batch: {len(manifest.entries) - len(failed)} of {len(manifest.entries)} avatars done "
            f"({manifest.path})"
        )
        if why_not:
            print(f"diffhead batch: no contact sheet: {why_not}", file=sys.stderr)
        for line in after_batch(Path(args.out), contact):
            print(line)
    for e in failed:
        print(
            f"diffhead batch: '{e.prompt}' (seed {e.seed}) {e.status}: {e.error}", file=sys.stderr
        )
    return EXIT_FAILED if failed else 0


def _decoder(model: str | None, bundle, device: str):
    """The VAE decode function for ``bundle``: ``model``, else the model the bundle was trained with."""
    from .guidance.sds import load_vae, vae_decode

    source = model or bundle.meta.get("config", {}).get("guidance", {}).get("model")
    if not source:
        raise ValueError(
            f"{bundle.folder}: the bundle does not name its Stable Diffusion model; pass --model"
        )
    vae = load_vae(source, device)
    return lambda latents: vae_decode(vae, latents)


def cmd_render(args: argparse.Namespace) -> int:
    from diffhead_formats.bundle import read_bundle
    from diffhead_formats.sequence import load_sequence

    from .bundle.renders import BundleViews, sequence_views, turntable_views
    from .device import resolve_device
    from .video import VideoConfig, check_video_targets, render_frames, write_video

    check_video_targets(args.out, args.png_dir, args.overwrite)  # before anything loads
    config = VideoConfig(
        size=args.size,
        fps=args.fps or 25.0,
        texture=args.texture,
        geometry=args.geometry,
        background=args.background,
    )
    bundle = read_bundle(args.bundle)
    device = resolve_device(args.device)
    if args.turntable:
        views = turntable_views(
            args.frames or 120, bundle.num_expression, args.elevation, args.sweep
        )
    else:
        from .clips import resolve_sequence

        sequence = load_sequence(resolve_sequence(args.sequence, args.bundle))
        if args.fps is None and sequence.fps:
            config.fps = sequence.fps
        views = sequence_views(
            sequence.expression, sequence.pose, args.azimuth, args.sway, args.elevation
        )
        views = views[: args.frames] if args.frames else views
    decode = _decoder(args.model, bundle, device) if args.texture == "decoded" else None
    frames = render_frames(BundleViews(bundle, config.size, device), views, config, decode)
    out = write_video(
        frames, args.out, config.fps, len(views), args.png_dir, overwrite=args.overwrite
    )
    print(
        f"wrote {out} ({len(views)} frames at {config.fps:g} fps"
        + (f"; PNG frames in {args.png_dir}" if args.png_dir else "")
        + ")"
    )
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    from .device import resolve_device
    from .evaluate.run import (
        EvaluateConfig,
        check_report_targets,
        evaluate,
        recorded_evaluation,
        write_report,
    )

    check_report_targets(args.json, args.markdown, args.overwrite)  # before anything loads
    clip, candidates = args.clip, args.candidates
    if not clip:
        recorded = recorded_evaluation(args.bundles)
        clip, candidates = [recorded["clip"]], candidates or recorded["candidates"]
        print(
            f"diffhead evaluate: with the CLIP the bundles record, {recorded['clip']}"
            + (
                f", and their candidate prompts, {candidates}"
                if candidates == recorded["candidates"]
                else ""
            ),
            file=sys.stderr,
        )
    config = EvaluateConfig(
        clip_models=clip,
        renders=args.renders,
        size=args.size,
        seed=args.seed,
        texture=args.texture,
        sequence=args.sequence,
        extra_prompts=args.prompts,
        candidates=candidates,
    )
    device = resolve_device(args.device)
    decoders = {}
    if args.texture == "decoded":
        from diffhead_formats.bundle import read_bundle

        decoders = {b: _decoder(args.model, read_bundle(b), device) for b in args.bundles}
    report = evaluate(args.bundles, config, device=device, decoders=decoders)
    print(write_report(report, args.json, args.markdown, overwrite=args.overwrite))
    for failure in report["failures"]:  # what was measured is written above; this was not
        print(f"diffhead evaluate: {failure}", file=sys.stderr)
    return 1 if report["failures"] else 0


def cmd_bench(args: argparse.Namespace) -> int:
    from .profiling.bench import main as bench_main

    return bench_main(
        device=args.device,
        as_json=args.json,
        repeats=args.repeats,
        size=args.size,
        stages=tuple(args.stages.split(",")),
        preset=args.preset,
        overrides=args.set,
    )


def cmd_landmarks(args: argparse.Namespace) -> int:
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
        raise ValueError(
            f"--held-out takes AZIMUTH,ELEVATION in degrees (e.g. 20,0), got {text!r}"
        ) from None
    return azimuth, elevation


def cmd_landmarks_embed(args: argparse.Namespace) -> int:
    import json

    from .atomic import atomic_write
    from .landmarks.detector import FaceMeshDetector
    from .landmarks.embed import EmbedConfig, embed_head, picture, summary_lines, write_embedding
    from .outputs import check_file_targets

    if args.out is None and args.bundle is None:
        raise ValueError("diffhead landmarks embed: name --out EMB.npz, or --bundle DIR, or both")
    if args.bundle is not None and args.flame is not None:
        raise ValueError(
            "diffhead landmarks embed: --bundle embeds on the bundle's own head; leave out --flame"
        )
    check_file_targets(
        {"--out": args.out, "--json": args.json, "--picture": args.picture},
        overwrite=args.overwrite,
        inputs=(args.flame, args.ringnet, args.compare, args.bundle),
    )
    if args.bundle is not None:
        from diffhead_formats.bundle import read_bundle

        bundle = read_bundle(args.bundle)
        if bundle.meta.get("landmarks") and not args.overwrite:
            raise FileExistsError(
                f"diffhead landmarks embed: {bundle.folder} has a landmark embedding already "
                "(its run's --landmarks, or an earlier embed); pass --overwrite to replace it"
            )
        vertices, faces = bundle.rig["v_template"], bundle.rig["f"]
    elif args.flame is not None:
        from .head.flame_file import read_head_file

        arrays = read_head_file(args.flame)
        vertices, faces = arrays.v_template, arrays.faces
    else:
        from .toy_world.world import standin_arrays

        arrays = standin_arrays()
        vertices, faces = arrays.v_template, arrays.faces
    held_out = [_view_degrees(view) for view in args.held_out] if args.held_out else None
    with FaceMeshDetector(args.detector_python) as detect:
        embedding, result = embed_head(
            vertices,
            faces,
            detect,
            EmbedConfig(size=args.size),
            **({"held_out": held_out} if held_out else {}),
            ringnet=args.ringnet,
            compare=args.compare,
            report=print,
        )
        if args.out is not None:
            write_embedding(args.out, embedding)
        if args.picture:
            picture(vertices, faces, embedding, detect, args.picture, size=args.size)
    for line in summary_lines(result):
        print(line)
    if args.json:
        with atomic_write(args.json, "w") as fh:
            head = args.bundle or args.flame or "stand-in"
            json.dump({"head": str(head), **result}, fh, indent=1)
    if args.out is not None:
        print(f"diffhead landmarks: wrote {args.out} (pass it as --landmarks)")
    if args.bundle is not None:
        from .bundle.writer import add_landmarks

        path = add_landmarks(args.bundle, embedding.on_vertices(faces))
        print(
            f"diffhead landmarks: wrote the embedding into {path} (re-import the avatar in "
            "Blender for its expression presets)"
        )
    return 0


def cmd_view(args: argparse.Namespace) -> int:
    from .view.server import install_three, serve

    if args.install_three:
        print(f"diffhead view: three.js installed in {install_three()}")
        if args.source is None:
            return 0
    if args.source is None:
        raise ValueError("diffhead view: name a bundle folder or a .glb (or --install-three)")
    from .clips import resolve_sequence

    return serve(
        args.source,
        port=args.port,
        sequence=resolve_sequence(args.sequence, args.source),
        three_dir=args.three,
        open_browser=not args.no_open,
        host=args.host,
    )


def cmd_sample_clip(args: argparse.Namespace) -> int:
    from .clips import main_sample_clip

    return main_sample_clip(args)


def cmd_track(args: argparse.Namespace) -> int:
    from diffhead_formats.protocol import event_line

    from .outputs import check_file_targets
    from .tracking.fit import TrackConfig
    from .tracking.run import track

    check_file_targets(
        {"--out": args.out},
        overwrite=args.overwrite,
        inputs=(args.source, args.flame, args.landmarks, args.bundle),
    )
    config = TrackConfig(
        fov=args.fov,
        expression=args.expression,
        identity=args.identity,
        smoothing=args.smoothing,
        steps=args.steps,
    )
    result = track(
        args.source,
        args.out,
        config,
        flame=args.flame,
        landmarks=args.landmarks,
        fps=args.fps,
        max_frames=args.max_frames,
        bundle=args.bundle,
        detector_python=args.detector_python,
        say=lambda line: print(line, file=sys.stderr),
        events=(lambda event: print(event_line(event), flush=True))
        if args.progress == "json"
        else None,
    )
    missing = result.frames - result.tracked
    print(
        f"diffhead track: wrote {result.path}: {result.frames} frames"
        + (f" at {result.fps:g} fps" if result.fps else "")
        + f", {result.tracked} with a face"
        + (f", {missing} interpolated" if missing else "")
        + f"; reprojection {result.error_px:.2f} px mean; detector {result.detect_fps:.1f} "
        f"frames/s, fit {result.fit_fps:.1f} frames/s; embedding: {result.embedding}",
        file=sys.stderr if args.progress == "json" else sys.stdout,  # stdout: the events only
    )
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from .blender_export import export_bundle
    from .clips import resolve_sequence

    result = export_bundle(
        args.bundle,
        args.out,
        args.format,
        sequence=resolve_sequence(args.sequence, args.bundle),
        expression=args.expression,
        pose=args.pose,
        correctives=not args.no_correctives,
        overwrite=args.overwrite,
        python=args.python,
        verbose=args.verbose,
    )
    for warning in result.warnings:
        print(f"diffhead export: warning: {warning}", file=sys.stderr)
    print(f"diffhead export: wrote {', '.join(result.files)}")
    return 0


#: the libraries' own chatter, off in our commands unless the user set these (otherwise a
#: fallback warning per image processor and a "Writing model shards" bar per model drown the
#: progress); the user's own setting wins, e.g. TRANSFORMERS_VERBOSITY=info
QUIET_LIBRARIES = {
    "TRANSFORMERS_VERBOSITY": "error",
    "DIFFUSERS_VERBOSITY": "error",
    "HF_HUB_DISABLE_PROGRESS_BARS": "1",
}


def quiet_libraries() -> None:
    """Set :data:`QUIET_LIBRARIES` where the environment does not say otherwise, before any of
    those libraries is imported (they read it then); the children we start inherit it."""
    for name, value in QUIET_LIBRARIES.items():
        os.environ.setdefault(name, value)


def stop_like_ctrl_c() -> None:
    """SIGTERM (a job system, ``kill``) as Ctrl-C: the command's clean-up runs (a render's
    ``.NAME.*.partial.mp4``, an export's child) and it exits 130, instead of dying where it
    stood. ``generate`` puts its own handlers over this one while it trains."""
    import signal

    from .train.lifecycle import interrupt, main_thread

    if main_thread() and hasattr(signal, "SIGTERM"):
        signal.signal(signal.SIGTERM, interrupt)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)  # first: --help needs no torch (the imports below do)
    quiet_libraries()
    if argv is None:  # the command line itself (not a caller's in-process use, whose handlers stay)
        stop_like_ctrl_c()
        if getattr(args, "computes", False) and "torch" not in sys.modules:
            from . import cpu_threads  # before torch starts its OpenMP

            # said once the work starts (a refusal stays one line): cpu_threads.chosen
            cpu_threads.chosen = cpu_threads.choose_wait_policy()
    from diffhead_formats.bundle import BundleError

    from .guidance.loading import ModelLoadError
    from .head import HeadFileError, UnsafePickleError

    try:
        return args.func(args)
    except (
        HeadFileError,
        UnsafePickleError,
        ModelLoadError,
        BundleError,
        FileNotFoundError,
        PermissionError,
        ValueError,
    ) as exc:
        print(error_line(str(exc)), file=sys.stderr)
        return EXIT_USAGE
    except (
        FloatingPointError,
        OSError,
    ) as exc:  # a failed run, or a full disk: nothing is lost (atomic writes)
        print(error_line(str(exc)), file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt:
        print("diffhead: interrupted", file=sys.stderr)
        _ignore_further_stops()
        return EXIT_INTERRUPTED


def _ignore_further_stops() -> None:
    """What is left after an interrupted command is the interpreter's own teardown (its
    ``atexit`` callbacks join worker threads): a second Ctrl-C or SIGTERM there would only
    print a KeyboardInterrupt traceback from inside it."""
    import signal

    from diffhead_formats.processes import stop_signals

    from .train.lifecycle import main_thread

    if main_thread():
        for s in stop_signals():
            signal.signal(s, signal.SIG_IGN)


if __name__ == "__main__":
    sys.exit(main())

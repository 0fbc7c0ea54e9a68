"""The miniature world's measurements: ``diffhead toy-world measure OUT``.

Every avatar is made by ``diffhead generate`` (a subprocess, as a user runs it) with the
``toy`` preset and the world's shipped models, and scored by ``diffhead evaluate`` with the
world's CLIP over the world's own prompts (``--candidates``) in the paper's protocol (noise
backgrounds, azimuth in [-30, 30]); then by two measures that need no CLIP:

- **face colour**: the mean of ``texture.png`` over the face region (``derive_regions`` on
  the bundle's own mesh, sampled at points spread over each face triangle in UV space,
  weighted by the triangle's UV area), its distance to the named colour and whether the
  named colour is the nearest of the world's skin colours;
- **crown height**: the bundle's highest point (eyeballs excluded) above the stand-in
  template's own crown, as a share of the enlarged template's crown margin (1: the enlarged
  crown kept, 0: trimmed back to the head). The paper's claim is that a hat prompt keeps it
  while a prompt without a hat trims it; a hat prompt is set against the same colour's
  prompt without a hat at the same seed.

Groups of runs (:func:`plan`): ``main`` (held-in and held-out prompts, 2 seeds), the paper's
ablations (``no_seg``, ``no_schedule``, ``no_shading``) and what we built beyond the paper
(``csd``, ``nfsd``, ``quality``, ``mask_silhouette``) on the first seed, and one ``edit``.
Each run's bundle is kept under ``OUT/avatars``; a run whose bundle exists is not redone, so
an interrupted measurement continues where it stopped.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from diffhead_formats.child import optimiser_command
from diffhead_formats.layout import CHECKPOINT_FILE, META_FILE, run_folder
from diffhead_formats.processes import child_options, request_stop

from ..evaluate.candidates import PREFIX
from .attributes import SKIN_COLOURS, Attributes, canonical_caption

__all__ = [
    "Run",
    "plan",
    "face_colour",
    "crown_height",
    "measure",
    "world_prompt",
    "candidates",
    "GEOMETRY_PROMPTS",
    "PROMPT_SETS",
    "MARKER",
    "usable_cpus",
]

#: marks OUT as this command's (an earlier measurement there is continued; nothing else is
#: written into a folder of the user's)
MARKER = ".diffhead-measure"


def usable_cpus() -> int:
    """The CPUs this process may run on (its affinity), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not on Linux
        return max(1, os.cpu_count() or 1)


class _Children:
    """The measurement's running children (each in a process group of its own, so a stop
    signal to diffhead reaches them only through :meth:`stop_all`)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._running: set[subprocess.Popen] = set()
        self.stopping = False

    def run(self, command: list[str], log: Path, env: dict) -> int:
        with open(log, "w") as fh, self._lock:
            if self.stopping:
                return 130
            proc = subprocess.Popen(
                command, stdout=fh, stderr=subprocess.STDOUT, env=env, **child_options()
            )
            self._running.add(proc)
        try:
            return proc.wait()
        except KeyboardInterrupt:  # the main thread's child (an evaluate): stopped with it
            request_stop(proc)
            proc.wait()
            raise
        finally:
            with self._lock:
                self._running.discard(proc)

    def stop_all(self) -> None:
        """Ask every running child to stop (a generate checkpoints and exits 130) and wait for
        them; none starts after this."""
        with self._lock:
            self.stopping = True
            running = list(self._running)
        for proc in running:
            request_stop(proc)
        for proc in running:
            proc.wait()


_CHILDREN = _Children()


def world_prompt(attributes: Attributes) -> str:
    """The prompt a user types for ``attributes`` (the canonical caption without the
    guidance's prefix "a photo of the face of ")."""
    text = canonical_caption(attributes)
    return text[len(PREFIX) :] if text.startswith(PREFIX) else text


def candidates() -> list[str]:
    """Every colour combination's prompt: the R-Precision candidates."""
    from .attributes import all_combinations

    return [world_prompt(a) for a in all_combinations()]


#: the main prompts: held in, then held out (never drawn for training)
MAIN_PROMPTS = (
    Attributes("blue", "hat", "bald"),
    Attributes("red", "none", "bald"),
    Attributes("orange", "hat", "brown"),
    Attributes("blue", "none", "bald"),
    Attributes("purple", "hat", "bald"),  # held out
    Attributes("yellow", "none", "white"),  # held out
)
#: the geometry measurement's prompts: four colours, each bald, with the hat (as thick as the
#: enlarged template's margin) and with the tall hat (twice it: the geometry must grow)
GEOMETRY_COLOURS = ("red", "green", "blue", "orange")
GEOMETRY_PROMPTS = tuple(
    Attributes(skin, headwear, "bald")
    for skin in GEOMETRY_COLOURS
    for headwear in ("tall hat", "hat", "none")
)
#: prompt sets by name (``toy-world measure --prompts``)
PROMPT_SETS = {"main": MAIN_PROMPTS, "geometry": GEOMETRY_PROMPTS}

#: what each group adds to ``diffhead generate``
GROUPS: dict[str, tuple[str, ...]] = {
    "main": (),
    "no_seg": ("--ablate", "seg"),
    "no_schedule": ("--ablate", "schedule"),
    "no_shading": ("--ablate", "shading"),
    "csd": ("--set", 'guidance.method="csd"'),
    "nfsd": ("--set", 'guidance.method="nfsd"'),
    "mask_silhouette": ("--set", 'render.silhouette_size="mask"'),
    # beyond the paper, opt-in: L_anchor holds the eyeballs' centre (loss.anchor, 1 cm = 10)
    "anchor": ("--set", "loss.anchor=100000.0"),
    "quality": (
        "--preset",
        "quality",
        "--set",
        "schedule.iterations=400",
        "--set",
        "schedule.texture_warmup=120",
        "--set",
        "schedule.dual_block=80",
        "--set",
        "schedule.texture_block=40",
        "--set",
        "schedule.mask_every=40",
        "--set",
        "schedule.alpha_ramp=80",
    ),
}


#: groups that change the method rather than ablate it: with the geometry prompts they run
#: every prompt, as main does, so that hat and bald compare within the group
WHOLE_SET_GROUPS = ("anchor",)


@dataclasses.dataclass
class Run:
    group: str
    attributes: Attributes
    seed: int

    @property
    def prompt(self) -> str:
        return world_prompt(self.attributes)

    @property
    def name(self) -> str:
        return f"{self.group}-{self.prompt.replace(' ', '_')}-s{self.seed}"


def plan(seeds: tuple[int, ...] = (0, 1), prompts=MAIN_PROMPTS, groups=tuple(GROUPS)) -> list[Run]:
    """The main group on every seed; every other group on the first seed. With the geometry
    prompts (:data:`GEOMETRY_PROMPTS`), every group on every seed, and the groups other than
    main (the ablations) on the tall-hat prompts only: the paper's Fig. 6 ablation; the
    method's variants (:data:`WHOLE_SET_GROUPS`) on every prompt."""
    runs = [Run("main", a, s) for s in seeds for a in prompts] if "main" in groups else []
    if prompts == GEOMETRY_PROMPTS:
        tall = [a for a in prompts if a.headwear == "tall hat"]
        return runs + [
            Run(g, a, s)
            for g in groups
            if g != "main"
            for s in seeds
            for a in (prompts if g in WHOLE_SET_GROUPS else tall)
        ]
    runs += [Run(g, a, seeds[0]) for g in groups if g != "main" for a in prompts]
    return runs


def _generate_command(
    run: Run, out: Path, model: str | None, iterations: int | None = None
) -> list[str]:
    args = GROUPS[run.group]
    if (
        iterations is not None
    ):  # the schedule scaled to it (a quick look; the table uses the preset's)
        args = _drop_schedule(args) + ("--iterations", str(iterations))
    preset = () if "--preset" in args else ("--preset", "toy")
    command = optimiser_command(
        sys.executable, "generate", run.prompt, *preset, *args, "--seed", run.seed, "--out", out
    )
    if model is not None:
        command += ["--model", model]
    if "--preset" in args:  # another preset: the world's model, masks and sizes given explicitly
        from ..train.config import PRESETS

        toy = PRESETS["toy"]
        if model is None:
            command += ["--model", toy["guidance"]["model"]]
        for section in ("segment", "render", "avatar"):
            for key, value in toy[section].items():
                if key != "silhouette_size":  # the other preset's own (quality: "mask")
                    command += ["--set", f"{section}.{key}={json.dumps(value)}"]
        command += ["--set", f"run.bake_size={toy['run']['bake_size']}"]
    if model is not None:  # last: another world's sizes over the preset's (a later --set wins)
        command += _world_settings(Path(model))
    return command


def _world_settings(model: Path) -> list[str]:
    """The ``--set`` flags that run the ``toy`` preset in another world's model folder: its own
    segmenter, and where its images are another size than the shipped world's (``toy-world
    train --world fine``), the renders, latents, latent texture and bake at that size, in the
    preset's proportions (renders at image size, latents an eighth, the texture as the renders,
    the bake twice)."""
    from ..train.config import PRESETS
    from .fit_models import MARKER, folder_world

    flags = []
    if (model / "segmenter").is_dir():
        flags += ["--set", f"segment.model={json.dumps(str(model / 'segmenter'))}"]
    if not (model / MARKER).is_file():
        return flags
    size = folder_world(model).image_size
    toy = PRESETS["toy"]
    if size != toy["render"]["render_size"]:
        for key, value in (
            ("render.render_size", size),
            ("render.latent_size", size // 8),
            ("avatar.texture_size", size),
            ("run.bake_size", 2 * size),
        ):
            flags += ["--set", f"{key}={value}"]
    return flags


#: the edit measured: the main group's first avatar of this prompt, re-coloured
EDIT = (Attributes("blue", "hat", "bald"), Attributes("red", "hat", "bald"))


def _measure_edit(out: Path, runs: list[Run], model: str | None) -> dict | None:
    """``diffhead edit`` of :data:`EDIT`'s source avatar (seed of the first main run) to the
    other colour, with the command's defaults (a quarter of the source's iterations, geometry
    and texture both trained); the face colour before and after."""
    source = next((r for r in runs if r.group == "main" and r.attributes == EDIT[0]), None)
    if source is None:
        return None
    edited = out / "avatars" / f"edit-{world_prompt(EDIT[1]).replace(' ', '_')}-from-{source.name}"
    command = optimiser_command(
        sys.executable,
        "edit",
        out / "avatars" / source.name,
        world_prompt(EDIT[1]),
        "--out",
        edited,
        *(["--model", model] if model else []),
    )
    seconds = None
    if not (edited / META_FILE).is_file():
        seconds = _run_logged(command, out / "logs" / f"{edited.name}.log", 1)
    before, after = face_colour(out / "avatars" / source.name), face_colour(edited)
    return {
        "source": source.name,
        "prompt": world_prompt(EDIT[1]),
        "bundle": edited.name,
        "seconds": seconds,
        "before": before,
        "after": after,
    }


def _drop_schedule(args: tuple[str, ...]) -> tuple[str, ...]:
    """``args`` without its ``--set schedule.*`` pairs."""
    out: list[str] = []
    i = 0
    while i < len(args):
        if args[i] == "--set" and i + 1 < len(args) and args[i + 1].startswith("schedule."):
            i += 2
            continue
        out.append(args[i])
        i += 1
    return tuple(out)


def _run_logged(command: list[str], log: Path, threads: int) -> float:
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
    start = time.perf_counter()
    code = _CHILDREN.run(command, log, env)
    if code != 0:
        # ChildProcessError (an OSError): the command line's one line and exit code 1
        raise ChildProcessError(
            f"{' '.join(command[2:5])} failed (exit {code}); its output is in {log}"
        )
    return time.perf_counter() - start


# -- measures that need no CLIP ---------------------------------------------------------------
def region_faces(v: np.ndarray, f: np.ndarray, region: str) -> np.ndarray:
    """``(F,)`` bool: the faces of ``region``: ``"face"`` (``derive_regions``' face) or
    ``"back"`` (the back of the head: every vertex's normal points backwards, n_z < -0.5, and
    lies above the eyes' height less 5 cm, so the neck is left out)."""
    from ..head.mesh import vertex_normals
    from ..head.regions import derive_regions

    regions = derive_regions(v, f)
    if region == "face":
        return regions["face"][f].all(1)
    if region != "back":
        raise ValueError(f"unknown region {region!r}: 'face' or 'back'")
    eyes = regions.get("eyeballs", np.zeros(len(v), bool))
    eye_height = v[eyes, 1].mean() if eyes.any() else 0.0
    keep = (vertex_normals(v, f)[:, 2] < -0.5) & (v[:, 1] > eye_height - 0.05) & ~eyes
    return keep[f].all(1)


def face_colour(bundle_folder: str | Path, points: int = 6, region: str = "face") -> dict:
    """The baked texture's mean RGB over ``region`` (:func:`region_faces`; module docstring),
    its distance to each skin colour, and the nearest one."""
    from PIL import Image

    from diffhead_formats.bundle import read_bundle

    b = read_bundle(bundle_folder)
    v, f, vt, ft = b.rig["v_template"], b.rig["f"], b.rig["vt"], b.rig["ft"]
    tri = vt[ft[region_faces(v, f, region)]]  # (F, 3, 2)
    rng = np.random.default_rng(0)
    w = rng.dirichlet((1, 1, 1), size=points)  # the same barycentric points in every triangle
    uv = np.einsum("pk,fkc->fpc", w, tri).reshape(-1, 2)
    area = 0.5 * np.abs(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]))
    texture = np.asarray(Image.open(b.texture_png).convert("RGB"), np.float64) / 255
    H, W = texture.shape[:2]
    # UV origin at the bottom left, as the renderer samples the texture (v up, image rows down)
    x = np.clip(uv[:, 0] * W - 0.5, 0, W - 1)
    y = np.clip((1 - uv[:, 1]) * H - 0.5, 0, H - 1)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    x1, y1 = np.minimum(x0 + 1, W - 1), np.minimum(y0 + 1, H - 1)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    rgb = (
        (1 - fx) * (1 - fy) * texture[y0, x0]
        + fx * (1 - fy) * texture[y0, x1]
        + (1 - fx) * fy * texture[y1, x0]
        + fx * fy * texture[y1, x1]
    )
    weights = np.repeat(area, points)
    mean = (rgb * weights[:, None]).sum(0) / weights.sum()
    distances = {
        name: float(np.linalg.norm(mean - np.array(c))) for name, c in SKIN_COLOURS.items()
    }
    return {
        "rgb": [float(c) for c in mean],
        "distances": distances,
        "nearest": min(distances, key=distances.get),
    }


def crown_height(bundle_folder: str | Path) -> float:
    """Metres of the bundle's highest point (eyeballs excluded) above the stand-in template's
    own crown."""
    return crown_and_eyes(bundle_folder)[0]


def crown_and_eyes(bundle_folder: str | Path) -> tuple[float, float, float]:
    """``(crown, crown above the eyes, eye shift)`` in metres: the bundle's highest point
    (eyeballs excluded) above the template's own crown; the same measured from the eyeballs'
    centre, less the template's (a head that moved as a whole keeps it); and how far the
    eyeballs' centre moved up from the template's. The crown above the eyes is the measure of
    the head's own growth or trim when L_seg or SDS also moved it."""
    from diffhead_formats.bundle import read_bundle

    from ..head.regions import derive_regions

    b = read_bundle(bundle_folder)
    v = b.rig["v_template"]
    eyes = derive_regions(v, b.rig["f"]).get("eyeballs", np.zeros(len(v), bool))
    base, _, base_eyes = _template_crown()
    crown, eye = float(v[~eyes, 1].max()), float(v[eyes, 1].mean()) if eyes.any() else base_eyes
    return crown - base, (crown - eye) - (base - base_eyes), eye - base_eyes


@functools.lru_cache(maxsize=1)
def _template_crown() -> tuple[float, float, float]:
    """The stand-in template's own crown height, its enlarged margin, and its eyeballs' centre
    height (metres)."""
    from .hat import template_crowns
    from .world import standin_arrays

    arrays = standin_arrays()
    eyes = arrays.regions["eyeballs"]
    return (*template_crowns(arrays), float(arrays.v_template[eyes, 1].mean()))


# -- the whole measurement ----------------------------------------------------------------------
def measure(
    out: str | Path,
    runs: list[Run] | None = None,
    jobs: int = 2,
    renders: int = 100,
    model: str | None = None,
    report=print,
    edit: bool = True,
    iterations: int | None = None,
) -> dict:
    """Generate every run (``jobs`` at a time, one thread each), evaluate each group, measure;
    with ``edit``, one ``diffhead edit`` (:data:`EDIT`); writes ``OUT/measurements.json`` and
    returns it."""
    from ..atomic import atomic_write
    from ..outputs import check_folder_target, claim_folder
    from ..train.config import TOY_WORLD_MODEL

    out = Path(out)
    if jobs < 1:
        raise ValueError(f"toy-world measure: --jobs must be at least 1, got {jobs}")
    if jobs > usable_cpus():
        report(f"--jobs {jobs}: {usable_cpus()} at once, as many as the CPUs this process may use")
        jobs = usable_cpus()
    check_folder_target(out, MARKER, "measurements")  # an earlier measurement: continued
    claim_folder(out, MARKER)
    (out / "avatars").mkdir(exist_ok=True)
    (out / "logs").mkdir(exist_ok=True)
    runs = runs if runs is not None else plan()
    clip_model = str(Path(model or TOY_WORLD_MODEL) / "clip")
    seconds: dict[str, float] = {}

    def generate(run: Run) -> None:
        bundle = out / "avatars" / run.name
        if (bundle / META_FILE).is_file():
            return
        command = _generate_command(run, bundle, model, iterations)
        if (run_folder(bundle) / CHECKPOINT_FILE).is_file():
            command.append("--resume")  # an interrupted measurement: continue this avatar
        seconds[run.name] = _run_logged(command, out / "logs" / f"{run.name}.log", 1)
        report(f"{run.name}: {seconds[run.name]:.0f} s")

    pool = ThreadPoolExecutor(max_workers=jobs)
    try:
        list(pool.map(generate, runs))
    except KeyboardInterrupt:  # Ctrl-C or SIGTERM: the children checkpoint and stop first
        report("stopping: asking the running avatars to checkpoint (rerun to continue)")
        pool.shutdown(wait=False, cancel_futures=True)
        _CHILDREN.stop_all()
        raise
    finally:
        pool.shutdown(wait=True)

    (out / "candidates.txt").write_text("\n".join(candidates()) + "\n")
    rows = []
    for group in dict.fromkeys(r.group for r in runs):
        chosen = [r for r in runs if r.group == group]
        evaluation = out / f"evaluate-{group}.json"
        command = optimiser_command(
            sys.executable,
            "evaluate",
            *(out / "avatars" / r.name for r in chosen),
            "--clip",
            clip_model,
            "--candidates",
            out / "candidates.txt",
            "--renders",
            renders,
            "--model",
            model or TOY_WORLD_MODEL,
            "--json",
            evaluation,
            "--overwrite",
            progress=False,
        )
        if not evaluation.is_file():
            _run_logged(command, out / "logs" / f"evaluate-{group}.log", 2)
        evaluated = {row["bundle"]: row for row in json.loads(evaluation.read_text())["rows"]}
        for r in chosen:
            bundle = out / "avatars" / r.name
            colour = face_colour(bundle)
            rows.append(
                {
                    "group": group,
                    "name": r.name,
                    "prompt": r.prompt,
                    "seed": r.seed,
                    "attributes": dataclasses.asdict(r.attributes),
                    "r_precision": evaluated[str(bundle)]["scores"][clip_model],
                    "landmarks": evaluated[str(bundle)].get("landmark_alignment"),
                    "face_colour": colour,
                    "colour_correct": colour["nearest"] == r.attributes.skin,
                    "back_colour": face_colour(bundle, region="back"),
                    **dict(
                        zip(
                            ("crown_height_m", "crown_above_eyes_m", "eye_shift_m"),
                            crown_and_eyes(bundle),
                        )
                    ),
                    "seconds": seconds.get(r.name),
                }
            )
    result_edit = _measure_edit(out, runs, model) if edit else None
    base, margin, _ = _template_crown()
    start = start_colour(str(model or TOY_WORLD_MODEL))
    for row in rows:
        row["crown_share"] = row["crown_height_m"] / margin
        row["crown_above_eyes_share"] = row["crown_above_eyes_m"] / margin
        row["colour_movement"] = colour_movement(
            row["face_colour"]["rgb"], row["attributes"]["skin"], start
        )
    result = {
        "crown_margin_m": margin,
        "template_crown_m": base,
        "start_colour": list(start),
        "renders": renders,
        "rows": rows,
        "groups": summarise(rows),
        "edit": result_edit,
    }
    with atomic_write(out / "measurements.json", "w") as fh:
        json.dump(result, fh, indent=1)
    return result


def summarise(rows: list[dict]) -> dict:
    """Per group: mean Color / Geo R-Precision, the share of avatars whose face colour is
    nearest its named colour, the mean distance to it, and the crown share of hat prompts
    against the same colour without one (the same seed where both exist)."""
    out = {}
    for group in dict.fromkeys(r["group"] for r in rows):
        chosen = [r for r in rows if r["group"] == group]
        hat = [r["crown_share"] for r in chosen if r["attributes"]["headwear"] == "hat"]
        none = [r["crown_share"] for r in chosen if r["attributes"]["headwear"] == "none"]
        tall = [r["crown_share"] for r in chosen if r["attributes"]["headwear"] == "tall hat"]

        def above_eyes(headwear: str, chosen=chosen) -> float | None:
            return _mean_or_none(
                [
                    r["crown_above_eyes_share"]
                    for r in chosen
                    if r["attributes"]["headwear"] == headwear
                ]
            )

        moved = [r["colour_movement"] for r in chosen if r.get("colour_movement") is not None]
        out[group] = {
            "avatars": len(chosen),
            "color_r_precision": float(np.mean([r["r_precision"]["color"] for r in chosen])),
            "geo_r_precision": float(np.mean([r["r_precision"]["geo"] for r in chosen])),
            "colour_correct": float(np.mean([r["colour_correct"] for r in chosen])),
            "colour_distance": float(
                np.mean([r["face_colour"]["distances"][r["attributes"]["skin"]] for r in chosen])
            ),
            # bald prompts only: the back of a head with hair is the hair's colour
            "back_distance": _mean_or_none(
                [
                    r["back_colour"]["distances"][r["attributes"]["skin"]]
                    for r in chosen
                    if r["attributes"]["hair"] == "bald"
                ]
            ),
            **_landmark_summary([r.get("landmarks") or {} for r in chosen]),
            "crown_share_hat": float(np.mean(hat)) if hat else None,
            "crown_share_no_hat": float(np.mean(none)) if none else None,
            "crown_share_tall_hat": float(np.mean(tall)) if tall else None,
            "crown_above_eyes": {h: above_eyes(h) for h in ("tall hat", "hat", "none")},
            "eye_shift_m": _mean_or_none([r["eye_shift_m"] for r in chosen]),
            "colour_movement": _mean_or_none(moved),
            "hat_above_bald": hat_above_bald(chosen),
            "hat_above_bald_from_eyes": hat_above_bald(chosen, key="crown_above_eyes_share"),
        }
    return out


def hat_above_bald(
    rows: list[dict], headwear: str = "hat", by: float = 0.5, key: str = "crown_share"
) -> dict | None:
    """Per seed, the colours whose ``headwear`` prompt's crown (``key``) stands at least ``by``
    margins above the same colour bald at that seed, and of how many pairs."""
    share = {
        (r["attributes"]["skin"], r["attributes"]["headwear"], r["seed"]): r[key]
        for r in rows
        if r["attributes"]["hair"] == "bald"
    }
    seeds = sorted({k[2] for k in share})
    out = {}
    for seed in seeds:
        pairs = [
            (skin, share[skin, headwear, seed] - share[skin, "none", seed])
            for (skin, h, s) in share
            if h == headwear and s == seed and (skin, "none", seed) in share
        ]
        if pairs:
            out[str(seed)] = {
                "above": [skin for skin, d in pairs if d >= by],
                "pairs": len(pairs),
                "differences": {skin: float(d) for skin, d in pairs},
            }
    return out or None


@functools.lru_cache(maxsize=4)
def start_colour(model: str) -> tuple[float, float, float]:
    """The starting texture's colour: the zero latent decoded by the model's VAE, averaged (an
    avatar's texture starts at zero; the face colour's movement is measured from here)."""
    import torch
    from diffusers import AutoencoderKL

    vae = AutoencoderKL.from_pretrained(Path(model) / "vae").eval()
    size = int(vae.config.sample_size) // 8
    with torch.no_grad():
        image = (vae.decode(torch.zeros(1, 4, size, size)).sample + 1) / 2
    return tuple(float(c) for c in image.clamp(0, 1).mean((0, 2, 3)))


def colour_movement(face_rgb, skin: str, start) -> float:
    """How far the face moved towards the named colour from the starting texture's colour:
    ``|start - named| - |face - named|`` (RGB distance; positive: nearer than it started)."""
    named = np.array(SKIN_COLOURS[skin])
    return float(
        np.linalg.norm(np.array(start) - named) - np.linalg.norm(np.array(face_rgb) - named)
    )


def _landmark_summary(alignments: list[dict]) -> dict:
    """The detector's figures over a group's Color renders (``diffhead evaluate``'s landmark
    alignment): the share of renders with a face found, and the mean pixels over those; None
    where the detector was not installed."""
    measured = [a for a in alignments if "renders" in a]
    if not measured:
        return {"face_detected": None, "landmark_px": None}
    found = sum(a["detected"] for a in measured) / sum(a["renders"] for a in measured)
    return {
        "face_detected": float(found),
        "landmark_px": _mean_or_none([a["px"] for a in measured if a.get("px") is not None]),
    }


def _mean_or_none(values: list[float]) -> float | None:
    return float(np.mean(values)) if values else None


def markdown(result: dict) -> str:
    lines = [
        "| Group | Avatars | Color R-Prec. | Geo R-Prec. | Face colour nearest | Face to named | "
        "Back to named (bald) | Moved to named | Crown, tall hat | Crown, hat | Crown, no hat | "
        "Face detected | Landmarks (px) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]

    def pct(v):
        return "-" if v is None else f"{100 * v:.0f} %"

    for group, g in result["groups"].items():
        lines.append(
            f"| {group} | {g['avatars']} | {pct(g['color_r_precision'])} | {pct(g['geo_r_precision'])} | "
            f"{pct(g['colour_correct'])} | {g['colour_distance']:.3f} | "
            f"{'-' if g['back_distance'] is None else format(g['back_distance'], '.3f')} | "
            f"{'-' if g.get('colour_movement') is None else format(g['colour_movement'], '.3f')} | "
            f"{pct(g.get('crown_share_tall_hat'))} | {pct(g['crown_share_hat'])} | "
            f"{pct(g['crown_share_no_hat'])} | {pct(g.get('face_detected'))} | "
            f"{'-' if g.get('landmark_px') is None else format(g['landmark_px'], '.1f')} |"
        )
    return "\n".join(lines)


def geometry_markdown(result: dict) -> str:
    """The geometry measurement's table (``--prompts geometry``): per group, the crown above the
    eyes and the crown itself (shares of the margin) by headwear, the eyes' shift, how many
    colours stand half a margin above bald per seed, and the face colour."""
    lines = [
        "| Group | Avatars | Above eyes: tall hat / hat / bald | Crown: tall hat / hat / bald | "
        "Eye shift (cm) | Hat >= bald + 0.5, by crown / from eyes (per seed) | "
        "Tall hat >= bald + 0.5, by crown / from eyes | Face nearest | Moved to named |",
        "|---|---|---|---|---|---|---|---|---|",
    ]

    def pct(v):
        return "-" if v is None else f"{100 * v:.0f} %"

    def pairs(by):
        return ", ".join(f"{len(v['above'])}/{v['pairs']}" for v in (by or {}).values()) or "-"

    for group, g in result["groups"].items():
        eyes = g.get("crown_above_eyes") or {}
        rows = [r for r in result["rows"] if r["group"] == group]
        tall = hat_above_bald(rows, "tall hat")
        tall_eyes = hat_above_bald(rows, "tall hat", key="crown_above_eyes_share")
        lines.append(
            f"| {group} | {g['avatars']} | "
            f"{' / '.join(pct(eyes.get(h)) for h in ('tall hat', 'hat', 'none'))} | "
            f"{pct(g.get('crown_share_tall_hat'))} / {pct(g['crown_share_hat'])} / "
            f"{pct(g['crown_share_no_hat'])} | "
            f"{'-' if g.get('eye_shift_m') is None else format(100 * g['eye_shift_m'], '.1f')} | "
            f"{pairs(g.get('hat_above_bald'))} / {pairs(g.get('hat_above_bald_from_eyes'))} | "
            f"{pairs(tall)} / {pairs(tall_eyes)} | "
            f"{pct(g['colour_correct'])} | "
            f"{'-' if g.get('colour_movement') is None else format(g['colour_movement'], '.3f')} |"
        )
    return "\n".join(lines)


# -- pictures -----------------------------------------------------------------------------------
def _png(image, path: Path) -> Path:
    from PIL import Image

    from ..atomic import atomic_write

    with atomic_write(path) as fh:
        Image.fromarray((np.asarray(image) * 255 + 0.5).clip(0, 255).astype(np.uint8)).save(
            fh, format="PNG"
        )
    return path


def views_strip(
    bundle_folder: str | Path, azimuths=(0.0,), size: int = 128, geometry: bool = False
) -> np.ndarray:
    """``(size [x 2], size x len(azimuths), 3)`` the baked avatar at the neutral face over
    white, one view per azimuth (and the textureless render below with ``geometry``)."""
    import torch

    from diffhead_formats.bundle import read_bundle

    from ..bundle.renders import BundleViews, View

    b = read_bundle(bundle_folder)
    views = [View(np.zeros(b.num_expression), np.zeros((5, 3)), float(a), 0.0) for a in azimuths]
    renderer = BundleViews(b, size, "cpu")
    white = torch.ones(len(views), 3, size, size)
    rows = [renderer.color(views, white)] + ([renderer.geometry(views, white)] if geometry else [])
    return torch.cat([torch.cat(list(r), 2) for r in rows], 1).permute(1, 2, 0).numpy()


def pictures(out: str | Path, result: dict, group: str = "main") -> dict[str, Path]:
    """``OUT/grid.png``: the group's avatars, a row per prompt and a column per seed, front and
    30 degrees; ``OUT/turntable.png``: the first one in 8 views round the head, colour over
    textureless."""
    out = Path(out)
    rows = [r for r in result["rows"] if r["group"] == group]
    prompts = list(dict.fromkeys(r["prompt"] for r in rows))
    seeds = sorted({r["seed"] for r in rows})
    by = {(r["prompt"], r["seed"]): out / "avatars" / r["name"] for r in rows}
    blank = np.ones((128, 256, 3))
    grid = np.concatenate(
        [
            np.concatenate(
                [views_strip(by[p, s], (0.0, 30.0)) if (p, s) in by else blank for s in seeds], 1
            )
            for p in prompts
        ],
        0,
    )
    first = by[prompts[0], seeds[0]]
    turntable = views_strip(first, tuple(range(0, 360, 45)), geometry=True)
    return {
        "grid": _png(grid, out / "grid.png"),
        "turntable": _png(turntable, out / "turntable.png"),
    }

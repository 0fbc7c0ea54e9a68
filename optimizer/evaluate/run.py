"""``diffhead evaluate``: CLIP R-Precision of bundles, the paper's Table 1 protocol.

Per bundle, ``renders`` images (100 in the paper) in each of two looks:

- **Color**: the textured head, by default as the paper renders it: the latent texture
  decoded by the Stable Diffusion VAE (``texture="decoded"``; ``"baked"`` uses texture.png
  and needs no model);
- **Geo**: the textureless mesh (Lambert),

each with a random expression and pose (a FLAME sequence's frames, or the optimiser's
built-in sampler), azimuth uniform in [-30, 30] degrees, elevation 0, over noise drawn
independently per pixel and RGB channel, ``U(0, 1)`` (fresh for every image and look; the
decoded head is laid over it by its coverage, so the noise is not blurred by the VAE). The
same images go to every CLIP model; the candidates (``prompts.py``: the paper's head prompts,
the bundles' own, 267 or more DreamFusion gallery prompts drawn with a fixed seed, 327 in
all for the paper's 7) all carry the prefix "a photo of the face of ". The table holds one
row per bundle and their mean; the ``Average`` columns average the CLIP models, as the
paper's do.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Callable
from pathlib import Path

import torch
from torch import Tensor

from diffhead_formats.bundle import read_bundle
from diffhead_formats.jsontext import loads as json_loads

from ..atomic import atomic_write
from ..bundle.renders import BundleViews, View, noise_backgrounds
from .candidates import GALLERY_FILE, GALLERY_SEED, PREFIX, candidate_prompts, prefixed
from .landmarks import embedding_of, face_mesh_detector, geometry_embedding, landmark_alignment
from .r_precision import r_precision

__all__ = [
    "EvaluateConfig",
    "evaluate",
    "markdown_table",
    "recorded_evaluation",
    "write_report",
]

LOOKS = ("color", "geo")


@dataclasses.dataclass
class EvaluateConfig:
    clip_models: list[str]
    renders: int = 100
    size: int = 224
    seed: int = 0
    texture: str = "decoded"  # the paper's: the VAE decodes the latent texture; or "baked"
    sequence: str | None = None
    extra_prompts: str | None = None  # a text file, one prompt per line
    #: a text file of the candidates, one per line, in place of the paper's head prompts and
    #: the gallery (a world's own prompts: the toy world's CLIP knows no other words); the
    #: bundles' prompts and ``extra_prompts`` are added
    candidates: str | None = None
    azimuth_range: float = 30.0
    batch: int = 16

    def __post_init__(self) -> None:
        self.clip_models = list(dict.fromkeys(self.clip_models))  # each model once
        if not self.clip_models:
            raise ValueError("evaluate needs at least one CLIP model (--clip ID|DIR)")
        if self.renders <= 0:
            raise ValueError(f"renders must be positive, got {self.renders}")
        if self.texture not in ("baked", "decoded"):
            raise ValueError(f"texture must be 'baked' or 'decoded', got {self.texture!r}")


def sample_views(
    num_expression: int, count: int, generator: torch.Generator, azimuth_range: float, sequence=None
) -> list[View]:
    """Random expression/pose (sequence frames or the built-in sampler) and azimuth."""
    from ..train.sampling import ExpressionSampler

    expression, pose = ExpressionSampler(num_expression, sequence).sample(count, generator)
    azimuth = (torch.rand(count, generator=generator) * 2 - 1) * azimuth_range
    return [
        View(expression[i].numpy(), pose[i].numpy(), float(azimuth[i]), 0.0) for i in range(count)
    ]


def render_looks(
    views_of: BundleViews,
    views: list[View],
    generator: torch.Generator,
    batch: int,
    decode: Callable[[Tensor], Tensor] | None = None,
    rendered: Callable[[int], object] = lambda n: None,
) -> dict[str, Tensor]:
    """``{"color": (N, 3, S, S), "geo": (N, 3, S, S)}`` over fresh noise backgrounds;
    ``rendered(n)`` is told of each chunk of ``n`` views done (a progress bar's update)."""
    out: dict[str, list[Tensor]] = {look: [] for look in LOOKS}
    for s in range(0, len(views), batch):
        chunk = views[s : s + batch]
        background = noise_backgrounds(len(chunk), views_of.size, generator)
        out["color"].append(views_of.textured(chunk, background, decode).cpu())
        out["geo"].append(
            views_of.geometry(chunk, noise_backgrounds(len(chunk), views_of.size, generator)).cpu()
        )
        rendered(len(chunk))
    return {look: torch.cat(images) for look, images in out.items()}


def recorded_evaluation(bundles: list[str | os.PathLike]) -> dict[str, str]:
    """The CLIP folder and candidate list that every one of ``bundles`` records
    (``avatar.json``'s ``evaluation``: avatars of a model folder that names them, as the
    miniature world's does); a bundle without one, or bundles that disagree, are refused
    with the line saying to name ``--clip``. Only each ``avatar.json`` is read (the arrays are
    read once, by :func:`evaluate`)."""
    from diffhead_formats.layout import bundle_meta

    found: dict[str, str] | None = None
    for folder in bundles:
        meta = bundle_meta(folder)
        if meta is None:  # not a bundle: the reader's own line says why
            read_bundle(folder)
            raise ValueError(f"{folder}: not a diffhead avatar bundle")
        hint = meta.get("evaluation")
        if not isinstance(hint, dict) or not {"clip", "candidates"} <= set(hint):
            raise ValueError(
                f"{folder}: the bundle records no CLIP to score it with (its guidance model names "
                "none); name one with --clip ID|DIR, e.g. --clip openai/clip-vit-base-patch32"
            )
        hint = {"clip": str(hint["clip"]), "candidates": str(hint["candidates"])}
        if found is not None and hint != found:
            raise ValueError(
                f"{folder}: records {hint['clip']}, the other bundles {found['clip']}; evaluate "
                "them apart, or name the CLIP with --clip"
            )
        found = hint
    if found is None:
        raise ValueError("evaluate: no bundles given")
    for key, is_there in (("clip", Path.is_dir), ("candidates", Path.is_file)):
        if not is_there(Path(found[key])):
            raise ValueError(
                f"{bundles[0]}: the recorded {key} {found[key]} is not there (moved since the "
                "avatar was made?); name it with --clip / --candidates"
            )
    return found


def _read_prompts(path: str | None) -> list[str]:
    if path is None:
        return []
    try:
        return [
            line.strip()
            for line in Path(path).read_text(encoding="utf-8").splitlines()
            if line.strip()
        ]
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: cannot read the prompt list ({exc})") from None


def _alignment(b, views_of, views, color, detect, detector_note: str) -> dict:
    """One bundle's landmark alignment (:mod:`.landmarks`): against its own embedding, else one
    the detector finds on its geometry; ``px`` None with the reason where it cannot be measured."""
    if detect is None:
        return {"px": None, "note": detector_note}
    embedding, source = embedding_of(b.meta), "the bundle's landmark embedding"
    if embedding is None:
        embedding, why_not = geometry_embedding(b.rig, detect)
        if embedding is None:
            return {"px": None, "note": why_not}
        source = "landmarks detected on the bundle's own textureless geometry"
    return {
        **landmark_alignment(views_of, views, color, embedding, detect),
        "embedding": source,
        "note": f"{detector_note}; against {source}",
    }


def evaluate(
    bundles: list[str | os.PathLike],
    config: EvaluateConfig,
    device: str = "cpu",
    decoders: dict | None = None,
    progress: bool = True,
    detector=None,
) -> dict:
    """The report: candidates, per-bundle and mean R-Precision per CLIP model and look, and per
    bundle the landmark alignment (:mod:`.landmarks`; ``detector()`` replaces MediaPipe's)."""
    from tqdm import tqdm

    from diffhead_formats.sequence import load_sequence

    from ..guidance.clip import ClipEmbedder

    loaded = [read_bundle(b) for b in bundles]  # every bundle checked before any model loads
    for b in loaded:
        if not b.prompt.strip():
            raise ValueError(f"{b.folder}: the bundle has no prompt to score against")
    decoders = decoders or {}
    if config.texture == "decoded":
        missing = [str(b) for b in bundles if b not in decoders]
        if missing:
            raise ValueError(f"texture='decoded' needs a VAE decoder for: {', '.join(missing)}")
    sequence = load_sequence(config.sequence) if config.sequence else None
    extra = [*(b.prompt for b in loaded), *_read_prompts(config.extra_prompts)]
    if config.candidates is not None:
        first: dict[
            str, str
        ] = {}  # each candidate once (case-insensitive), its first spelling kept
        for c in [*_read_prompts(config.candidates), *extra]:
            first.setdefault(c.strip().lower(), c.strip())
        candidates = list(first.values())
    else:
        candidates = candidate_prompts(extra)
    lower = [c.lower() for c in candidates]
    targets = [lower.index(b.prompt.strip().lower()) for b in loaded]
    texts = prefixed(candidates)

    images, alignment = [], []
    # what fails after the renders (a landmark step, one CLIP model) is named in the report's
    # ``failures`` and the rest is still measured and written: minutes of renders are kept
    failures: list[str] = []
    detect, detector_note = (detector or face_mesh_detector)()
    bar = tqdm(total=len(loaded) * config.renders, desc="render", unit="view", disable=not progress)
    try:
        for b, source in zip(loaded, bundles):
            bar.set_postfix_str(Path(b.folder).name)
            generator = torch.Generator().manual_seed(config.seed)
            views = sample_views(
                b.num_expression, config.renders, generator, config.azimuth_range, sequence
            )
            views_of = BundleViews(b, config.size, device)
            images.append(
                render_looks(
                    views_of,
                    views,
                    generator,
                    config.batch,
                    decoders.get(source) if config.texture == "decoded" else None,
                    rendered=bar.update,
                )
            )
            bar.set_postfix_str(f"{Path(b.folder).name}: landmarks")
            try:
                alignment.append(
                    _alignment(b, views_of, views, images[-1]["color"], detect, detector_note)
                )
            except Exception as exc:  # noqa: BLE001 - named in the report, the rest goes on
                why = f"landmark alignment of {b.folder} failed: {type(exc).__name__}: {exc}"
                failures.append(why)
                alignment.append({"px": None, "note": why})
    finally:
        bar.close()
        getattr(detect, "close", lambda: None)()

    scores: list[dict] = [{} for _ in loaded]
    scored_models = []
    for model in tqdm(config.clip_models, desc="CLIP", unit="model", disable=not progress):
        try:
            clip = ClipEmbedder(model, device=device)
            text_embeddings = clip.texts(texts)
            per_bundle = [
                {
                    look: r_precision(
                        clip.images(looks[look]),
                        text_embeddings,
                        torch.full((config.renders,), targets[i]),
                    )
                    for look in LOOKS
                }
                for i, looks in enumerate(images)
            ]
        except Exception as exc:  # noqa: BLE001 - named in the report, other models go on
            failures.append(f"CLIP {model} failed: {type(exc).__name__}: {exc}")
            continue
        for row_scores, model_scores in zip(scores, per_bundle):
            row_scores[model] = model_scores
        scored_models.append(model)
        del clip

    def average(per_model: dict) -> dict:
        if not per_model:
            return {look: None for look in LOOKS}
        return {look: sum(m[look] for m in per_model.values()) / len(per_model) for look in LOOKS}

    rows = [
        {
            "bundle": str(b.folder),
            "prompt": b.prompt,
            "scores": s,
            "average": average(s),
            "landmark_alignment": a,
        }
        for b, s, a in zip(loaded, scores, alignment)
    ]
    mean = {
        model: {look: sum(r["scores"][model][look] for r in rows) / len(rows) for look in LOOKS}
        for model in scored_models
    }
    return {
        "metric": "CLIP R-Precision (R=1), share of renders whose own prompt is retrieved first",
        "prefix": PREFIX,
        "num_candidates": len(candidates),
        "gallery": (
            {"file": f"optimizer/evaluate/{GALLERY_FILE}", "seed": GALLERY_SEED}
            if config.candidates is None
            else None
        ),
        "candidates": candidates,
        "renders_per_bundle": config.renders,
        "config": dataclasses.asdict(config),
        "rows": rows,
        "mean": {"scores": mean, "average": average(mean)},
        "failures": failures,
    }


def _short(model: str) -> str:
    return Path(model.rstrip("/")).name


def markdown_table(report: dict) -> str:
    """A Table-1-style table in percent: per CLIP model Color / Geo, then their average."""
    models = list(report["mean"]["scores"])
    head = (
        ["Avatar"]
        + [f"{_short(m)} {look}" for m in models for look in ("Color", "Geo")]
        + ["Average Color", "Average Geo"]
    )
    lines = [
        "| " + " | ".join(head) + " |",
        "|" + "|".join(["---"] + ["---:"] * (len(head) - 1)) + "|",
    ]

    def cells(scores: dict, avg: dict) -> list[str]:
        values = [scores[m][look] for m in models for look in LOOKS] + [avg[look] for look in LOOKS]
        return ["-" if v is None else f"{100 * v:.1f}" for v in values]

    for row in report["rows"]:
        lines.append(
            "| " + " | ".join([row["prompt"]] + cells(row["scores"], row["average"])) + " |"
        )
    if len(report["rows"]) > 1:
        lines.append(
            "| "
            + " | ".join(["**mean**"] + cells(report["mean"]["scores"], report["mean"]["average"]))
            + " |"
        )
    lines.append("")
    color = (
        "the latent texture decoded by the VAE (the paper's renders)"
        if report["config"]["texture"] == "decoded"
        else "the baked RGB texture"
    )
    lines.append(
        f"CLIP R-Precision (%), {report['renders_per_bundle']} renders per avatar and look, "
        f'{report["num_candidates"]} candidate prompts with the prefix "{report["prefix"].strip()}". '
        f"Color: {color}; Geo: the textureless mesh."
    )
    for row in report["rows"]:
        a = row.get("landmark_alignment") or {}
        if a.get("px") is not None:
            lines.append(
                f"Landmark alignment of {row['prompt']}: {a['px']:.1f} px mean distance between the rig's "
                f"landmarks and the detected ones ({a['detected']} of {a['renders']} renders with a face "
                f"detected; {a['note']})."
            )
        elif "renders" in a:
            lines.append(
                f"Landmark alignment of {row['prompt']}: not measured, no face detected in any of its "
                f"{a['renders']} renders ({a['note']})."
            )
        else:
            lines.append(f"Landmark alignment of {row['prompt']}: {a.get('note', 'not measured')}.")
    for failure in report.get("failures", []):
        lines.append(f"Not measured: {failure}.")
    return "\n".join(lines) + "\n"


def _is_our_report(path: Path) -> bool:
    """A report this module wrote: JSON with our ``metric``, or Markdown ending in our caption."""
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError):
        return False
    if path.suffix.lower() == ".json":
        try:
            data = json_loads(text)
        except ValueError:
            return False
        return isinstance(data, dict) and str(data.get("metric", "")).startswith("CLIP R-Precision")
    return text.startswith("| Avatar |") and "CLIP R-Precision (%)" in text


def check_report_targets(
    json_path: str | None = None, markdown_path: str | None = None, overwrite: bool = False
) -> None:
    """Refuse (exit 2) a report path that holds a folder, or a file diffhead did not write
    (unless ``overwrite``); read-only, so the CLI calls it before anything loads."""
    from ..outputs import check_file_target

    for flag, path in (("--json", json_path), ("--markdown", markdown_path)):
        if path:
            check_file_target(
                path, Path(path).is_file() and _is_our_report(Path(path)), overwrite, flag
            )


def write_report(
    report: dict,
    json_path: str | None = None,
    markdown_path: str | None = None,
    overwrite: bool = False,
) -> str:
    """Write the JSON / Markdown files asked for (atomically); return the Markdown table."""
    check_report_targets(json_path, markdown_path, overwrite)
    table = markdown_table(report)
    for path, text in ((json_path, json.dumps(report, indent=2)), (markdown_path, table)):
        if path:
            with atomic_write(path, "w") as fh:
                fh.write(text)
    return table

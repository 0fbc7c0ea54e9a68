"""Checkpoints: the run state on disk, and the rules for resuming from one.

``OUT.run/checkpoint.pt`` holds the config (``TrainConfig.to_dict``) and the run state
(:class:`~optimizer.train.state.RunState`, all of it), written atomically. It is read with
``torch.load(weights_only=True)``: tensors, numbers, strings and containers only, never a
pickled object. A resume refuses a checkpoint made with other settings that change the result
(all but :data:`RESUMABLE_SETTINGS`), and a checkpoint it cannot read is reported with what to
do, not as a traceback. :func:`check_outputs` is a run's output policy: its bundle folder,
its run folder, and the pending checkpoint a run without ``--resume`` would overwrite.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from diffhead_formats.layout import CHECKPOINT_FILE, run_folder

from ..outputs import OutputError, OutputLock, check_bundle_target, check_run_dir
from ..torch_files import load_failure, load_plain, save_checkpoint_file
from .state import MODULE_KEYS

if TYPE_CHECKING:
    from .recipe import Recipe

__all__ = [
    "CheckpointError",
    "RESUMABLE_SETTINGS",
    "changed_settings",
    "check_outputs",
    "check_resumable",
    "describe_checkpoint",
    "read_checkpoint",
    "resume_recipe",
    "save_recipe",
    "write_checkpoint",
]

#: settings a resumed run may change: where it runs and how often it reports, not what it computes
RESUMABLE_SETTINGS = frozenset(
    {"run.device", "run.checkpoint_every", "run.preview_every", "run.log_every"}
)
#: settings added since checkpoints were first written, with the value every run before them
#: had: a checkpoint without one ran with that value and resumes as it was (the options
#: beyond the paper: the distillation methods and views, ``diffhead edit``'s, the landmark
#: ControlNet's; the mask choice: SAM's point + box prompt and no background guard, which the
#: defaults no longer are, so such a checkpoint resumes with ``--set segment.prompt=point_box
#: --set segment.max_background_fraction=1``; a key this version does not have is ignored)
ADDED_SETTINGS = {
    "guidance.method": "sds",
    "guidance.perp_neg": 0.0,
    "run.azimuth_mode": "range",
    "run.front_share": 0.5,
    "run.elevation_range": None,
    "run.view_prompts": False,
    "optim.freeze_texture": False,
    "inputs.avatar_state": None,
    "guidance.controlnet": None,
    "guidance.controlnet_scale": 1.0,
    "inputs.landmarks": None,
    "segment.prompt": "point_box",
    "segment.max_background_fraction": 1.0,
    "loss.prior_form": "norm",
    # earlier runs drew a random mask background per view at every refresh: no value of the
    # setting reproduces that, so such a checkpoint resumes only with a new run
    "run.mask_background": None,
    # the U-Net and selfie segmenters' threshold: no earlier run had a segmenter that read it
    "segment.probability": 0.5,
    # L_anchor, beyond the paper: every earlier run had none
    "loss.anchor": 0.0,
}
#: what every checkpoint holds besides the run state's optional keys
REQUIRED_KEYS = ("config", "iteration", "generator", *MODULE_KEYS)


class CheckpointError(ValueError):
    """A checkpoint cannot be read or does not belong to this run; the message says what to do."""


def write_checkpoint(path: Path, config: dict[str, Any], state: dict[str, Any]) -> None:
    """Atomically: a failed write (a full disk) leaves the previous checkpoint as it was and
    raises ``OSError`` saying so (:func:`optimizer.torch_files.save_checkpoint_file`)."""
    save_checkpoint_file(path, {"config": config, **state})


def read_checkpoint(
    path: Path, config: dict[str, Any], device: torch.device | str = "cpu"
) -> dict[str, Any]:
    """The checkpoint at ``path`` for a run with ``config`` (``TrainConfig.to_dict``).
    :class:`CheckpointError` when it is unreadable, not a diffhead checkpoint, or made with
    settings that change the result."""
    advice = (
        "continue without --resume and with --overwrite to discard it and start again, or restore the file "
        "from a backup"
    )
    if not path.is_file():
        raise CheckpointError(f"{path}: not a file; {advice}")
    try:
        state = load_plain(path, map_location=device)
    except (
        Exception
    ) as exc:  # truncated, random bytes, a pickle of objects (refused by weights_only)
        raise CheckpointError(
            f"{path}: cannot be read as a checkpoint ({load_failure(exc)}); {advice}"
        ) from None
    missing = [k for k in REQUIRED_KEYS if not isinstance(state, dict) or k not in state]
    if missing:
        raise CheckpointError(
            f"{path}: not a diffhead checkpoint (missing {', '.join(missing)}); {advice}"
        )
    if not isinstance(state["config"], dict):
        raise CheckpointError(
            f"{path}: its 'config' is a {type(state['config']).__name__}, not a mapping; {advice}"
        )
    changed = changed_settings(state["config"], config)
    if changed:
        raise CheckpointError(
            f"{path}: the checkpoint was made with other settings that change the result: "
            f"{'; '.join(changed)}. Resume with the checkpoint's settings or start a new --out folder"
        )
    return state


def save_recipe(path: Path, recipe: Recipe) -> None:
    """Checkpoint ``recipe``'s config and run state (all of it) at ``path``."""
    write_checkpoint(path, recipe.config.to_dict(), recipe.state.to_dict(recipe.modules))


def resume_recipe(path: Path, recipe: Recipe) -> bool:
    """Load the checkpoint at ``path`` into ``recipe`` (False when there is none); a
    checkpoint that does not fit the recipe's parts is a :class:`CheckpointError`."""
    if not path.is_file():
        return False
    saved = read_checkpoint(path, recipe.config.to_dict(), recipe.device)
    del saved["config"]
    try:
        recipe.load_state(saved, resumed=True)
    except (KeyError, ValueError, RuntimeError, TypeError, AttributeError) as exc:
        raise CheckpointError(
            f"{path}: does not fit this run ({type(exc).__name__}: "
            f"{str(exc).splitlines()[0][:200]}); continue without --resume and with "
            "--overwrite to discard it and start again"
        ) from None
    recipe.state.notes.append(f"resumed at iteration {recipe.state.iteration}")
    return True


def check_outputs(
    out: str | Path,
    config,
    resume: bool | None = False,
    overwrite: bool = False,
    locked: bool = False,
) -> list[str]:
    """The output policy for a run into ``out`` (docs/bundle.md, "Output policy"); read-only, so
    the CLI calls it before anything loads. Raises :class:`~optimizer.outputs.OutputError`
    (exit 2) naming what was found; returns notes.

    ``resume`` None: not known yet (the pending-checkpoint rule is left to the later check);
    ``locked``: the caller holds the output's lock (else a run holding it is refused here).
    """
    out = Path(os.path.abspath(out))
    notes = check_bundle_target(out, config.prompt, config.run.seed, overwrite)
    run_dir = run_folder(out)
    check_run_dir(run_dir)
    if not locked:  # the caller is not the lock's holder: is anybody?
        OutputLock(run_dir).check_free()
    pending = run_dir / CHECKPOINT_FILE
    if resume is False and pending.is_file():
        where = describe_checkpoint(pending)
        if not overwrite:
            raise OutputError(
                f"{pending}: a pending run ({where}) would be overwritten; continue it with --resume, or "
                "pass --overwrite to discard it"
            )
        notes.append(f"--overwrite: discarding the pending run in {pending} ({where})")
    return notes


def check_resumable(out: str | Path, config) -> None:
    """Before anything loads: the checkpoint a ``--resume`` into ``out`` would continue, if there
    is one, is readable, a diffhead checkpoint, and of these settings (:func:`read_checkpoint`)."""
    path = run_folder(out) / CHECKPOINT_FILE
    if path.exists() or path.is_symlink():
        read_checkpoint(path, config.to_dict())


def describe_checkpoint(path: Path) -> str:
    """``'a zombie', seed 0, at iteration 40 of 100`` (for messages about a pending run)."""
    try:
        state = load_plain(path)
        config = state["config"]
        return (
            f"{config.get('prompt')!r}, seed {config['run']['seed']}, at iteration {state['iteration']} of "
            f"{config['schedule']['iterations']}"
        )
    except Exception as exc:  # an unreadable checkpoint is still somebody's: describe, do not judge
        return f"unreadable: {type(exc).__name__}"


def _flatten(d: dict, prefix: str = "") -> dict[str, Any]:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def changed_settings(saved: dict, now: dict) -> list[str]:
    """``"key: checkpoint X, now Y"`` for every setting (dotted key) that differs between two
    configs (``TrainConfig.to_dict``), except ``RESUMABLE_SETTINGS``."""
    b = _flatten(now)
    a = {**{k: v for k, v in ADDED_SETTINGS.items() if k in b}, **_flatten(saved)}
    missing = object()
    return [
        f"{k}: checkpoint {a.get(k, 'unset')!r}, now {b.get(k, 'unset')!r}"
        for k in sorted(set(a) | set(b))
        if k not in RESUMABLE_SETTINGS and a.get(k, missing) != b.get(k, missing)
    ]

"""The run driver: one run from a prompt to an avatar bundle, around the paper's recipe
(:class:`~optimizer.train.recipe.Recipe`).

The :class:`Trainer` loops over the recipe's iterations. Every ``run.log_every`` iterations
it reads the losses (a host-device sync; the other is each mask refresh, which reads the
masks' counts) and the stability guard commits the state or rolls it back
(:class:`~optimizer.train.guard.RunGuard`). It writes previews and checkpoints, turns a stop
signal into a checkpointed stop (at once inside an iteration's renders and guidance, which are
abandoned), holds the output's lock, and writes the bundle at the end. A run that is
interrupted and resumed ends exactly where the uninterrupted run does.
"""

from __future__ import annotations

import contextlib
import os
import signal
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from torch import Tensor

from diffhead_formats.layout import CHECKPOINT_FILE, run_folder
from diffhead_formats.protocol import DONE, NOTE, PROGRESS

from ..guidance.interface import Guidance
from ..outputs import RUN_MARKER, clean_run_dir
from .checkpoint import check_outputs, resume_recipe, save_recipe
from .config import TrainConfig
from .final_write import write_final_bundle
from .guard import RunGuard
from .lifecycle import claim_outputs, handling_stop_signals
from .recipe import Recipe
from .reference_views import write_png

__all__ = ["RunInterrupted", "Trainer"]


class RunInterrupted(Exception):
    """SIGINT/SIGTERM (Windows: also SIGBREAK, the panel's Cancel): the run stopped after checkpointing;
    ``--resume`` continues it."""


class _IterationAbandoned(BaseException):
    """Raised by the signal handler inside an iteration's renders and guidance (a
    ``BaseException``, so that no ``except Exception`` on the way swallows it): the run stops
    now instead of at the iteration's end (minutes at the paper's sizes on a CPU)."""


#: what an iteration changes before its optimiser step besides gradients: restored when the
#: iteration is abandoned, so that the state is the last iteration boundary's and a resumed run
#: draws what an uninterrupted one would
ABANDON_KEYS = (
    "generator",
    "pool_draw",
    "reference_masks",
    "guidance_nonfinite",
    "mask_fallbacks",
    "mask_background_rejections",
    "notes",
)


class Trainer:
    """One run: the recipe (:attr:`recipe`: the avatar, its parts and run state) driven to a
    bundle. Building one checks the output policy and builds the recipe; it writes nothing.

    Args:
        config: the run's settings (:func:`~optimizer.train.config.build_config`).
        out: the bundle folder to write; its checkpoints and previews go to ``OUT.run/``.
        guidance: a guidance to use instead of the configured Stable Diffusion
            (:class:`~optimizer.guidance.interface.Guidance`).
        segmenter: a segmenter to use instead of the configured one (``segment.kind``).
        progress: called with each progress event (``diffhead_formats.protocol``: progress,
            note, stage, rollback, done); it is ``recipe.progress``.
        overwrite: replace another avatar's bundle at ``out`` and discard a pending checkpoint.
        timer: ``timer(stage)`` wraps each stage of ``Recipe.step``.

    Raises:
        OutputError: ``out`` holds something the output policy does not let this run replace
            (checked before anything is loaded).
    """

    def __init__(
        self,
        config: TrainConfig,
        out: str | Path,
        guidance: Guidance | None = None,
        segmenter=None,
        progress: Callable[[dict], None] | None = None,
        overwrite: bool = False,
        timer: Callable[[str], Any] | None = None,
    ) -> None:
        self.config = config
        self.out = Path(os.path.abspath(out))  # "--out ." by its name
        self.run_dir = run_folder(self.out)
        self.checkpoint_path = self.run_dir / CHECKPOINT_FILE
        #: replace another avatar's bundle at ``out``, discard a pending checkpoint
        self.overwrite = overwrite
        # the output policy first, before anything is loaded (``run`` checks again under the lock)
        check_outputs(self.out, config, resume=None, overwrite=overwrite)
        self._stop_signal: int | None = None
        self._finishing = False  # in the final write: a signal is deferred (``_on_signal``)
        self._in_run = False  # ``run``'s loop: a signal inside an iteration's renders abandons it
        self._abandonable = False  # now in such a part of an iteration (``Recipe.step``)
        self.latest_preview: str | None = None
        self.recipe = Recipe(config, guidance, segmenter, progress, timer, self._abandonable_part)
        self.guard = RunGuard(self.recipe)

    def _say(self, event: dict) -> None:
        self.recipe.progress(event)

    # -- checkpoints ------------------------------------------------------------------------------
    def save_checkpoint(self) -> None:
        save_recipe(self.checkpoint_path, self.recipe)

    def load_checkpoint(self) -> bool:
        """Resume from ``checkpoint_path`` (False when there is none)."""
        if not resume_recipe(self.checkpoint_path, self.recipe):
            return False
        self.guard.remember()
        return True

    # -- the run ------------------------------------------------------------------------------------
    def run(self, resume: bool = False, stop_after: int | None = None) -> Path:
        """Optimise and write the bundle to ``out``.

        Args:
            resume: continue from ``OUT.run/``'s checkpoint (bit for bit where the run stopped).
            stop_after: stop (checkpointed, like a signal) once this many iterations are done.

        Returns:
            The bundle folder written.

        Raises:
            RunInterrupted: a stop signal arrived; the checkpoint is saved (``resume`` it).
        """
        policy = self._claim_outputs(resume)
        try:
            return self._run(resume, stop_after, policy)
        except RunInterrupted:
            raise
        except BaseException:
            # a failed run with nothing to resume or look at (no checkpoint, no previews yet) leaves
            # no run folder behind
            if not set(os.listdir(self.run_dir)) - {RUN_MARKER, "lock"}:
                clean_run_dir(self.run_dir)
            raise
        finally:
            self._lock.release()

    def _claim_outputs(self, resume: bool) -> list[str]:
        """Take the output's lock (``self._lock``) and check the output policy under it
        (:func:`.lifecycle.claim_outputs`); returns the notes. ``--overwrite``: a pending run's
        checkpoint is discarded."""
        self._lock, notes = claim_outputs(
            self.out,
            self.run_dir,
            lambda: check_outputs(self.out, self.config, resume, self.overwrite, locked=True),
        )
        if (
            not resume and self.checkpoint_path.is_file()
        ):  # --overwrite: the pending run is discarded
            self.checkpoint_path.unlink()
        return notes

    def _on_signal(self, signum, frame) -> None:
        if self._finishing and self._stop_signal is not None:
            raise KeyboardInterrupt  # a second signal during the final write: the user insists
        self._stop_signal = signum
        if self._abandonable:
            self._abandonable = False
            raise _IterationAbandoned

    @contextlib.contextmanager
    def _abandonable_part(self) -> Iterator[None]:
        """The part of ``Recipe.step`` a stop request abandons, while the loop runs."""
        self._abandonable = self._in_run
        try:
            yield
        finally:
            self._abandonable = False

    def _abandonable_step(self) -> dict[str, Tensor | float] | None:
        """``Recipe.step``, or None when a stop request abandoned it: then the state is put back
        to the iteration's start (:data:`ABANDON_KEYS`; the parameters and moments were not
        touched yet)."""
        recipe = self.recipe
        start = recipe.state.to_dict(recipe.modules, ABANDON_KEYS)
        try:
            return recipe.step()
        except _IterationAbandoned:
            recipe.load_state(start, resumed=False)
            return None
        finally:
            self._abandonable = False

    def _run(self, resume: bool, stop_after: int | None, policy: list[str]) -> Path:
        state = self.recipe.state
        if resume and not self.load_checkpoint():
            state.notes.append("--resume: no checkpoint found, starting from the beginning")
        self._finishing = False
        # from here a signal (or a reader of the progress that went away) stops the run, checkpointed:
        # at once inside an iteration's renders and guidance (abandoned), else at its end
        try:
            with handling_stop_signals(self._on_signal):
                bundle = self._iterate(stop_after, policy)
        finally:
            self._finishing = self._in_run = False
        if self._stop_signal is not None:
            name = signal.Signals(self._stop_signal).name
            message = (
                f"signal {name} arrived during the final write; the bundle was completed first"
            )
            self._say({"event": NOTE, "message": message})
        self._say(
            {
                "event": DONE,
                "iteration": state.iteration,
                "total": self.config.schedule.iterations,
                "bundle": str(bundle),
                "device": str(self.recipe.device),
            }
        )
        return bundle

    def _iterate(self, stop_after: int | None, policy: list[str]) -> Path:
        """The notes, the iterations with their checks, previews and checkpoints, then the
        final write; returns the bundle (``RunInterrupted`` when a stop request arrived)."""
        recipe, state = self.recipe, self.recipe.state
        total = self.config.schedule.iterations
        # the output policy's notes are not the avatar's: not in the bundle
        for note in policy + state.notes:
            self._say({"event": NOTE, "message": note})
        for note in recipe.guidance.prepare(recipe.training_prompts()) or []:
            if note not in state.notes:  # a resumed run has it already
                state.notes.append(note)
            self._say({"event": NOTE, "message": note})
        started = (time.perf_counter(), state.iteration)
        self._in_run = True
        while state.iteration < total:
            losses = self._abandonable_step()
            i = state.iteration
            if losses is None:  # a stop request inside the iteration: its boundary state is kept
                self._in_run = False
                self.save_checkpoint()
                raise RunInterrupted(
                    f"stopped during iteration {i + 1} of {total} (abandoned); checkpoint "
                    f"{self.checkpoint_path} at iteration {i}"
                )
            if self._check_due(i, stop_after):
                self._check(losses, i, started)
                if state.iteration != i and self._stop_signal is None:
                    continue  # an overflowed budget: the iterations since the last check are redone
                i = state.iteration  # the state that leaves the loop is the checked one
            self._leave_marks(i, stop_after)
        self._in_run = False
        # the final write (seconds): a signal now is deferred until the bundle is complete, so that
        # a finished run is never lost to it (a second signal interrupts; the write then restores
        # the old bundle, or the next run does)
        self._finishing = True
        self.save_checkpoint()
        bundle = self.write_bundle()
        # the run folder (checkpoint, previews so far) has served its purpose
        for note in clean_run_dir(self.run_dir):
            self._say({"event": NOTE, "message": note})
        return bundle

    def _check_due(self, i: int, stop_after: int | None) -> bool:
        """Whether iteration ``i``'s state leaves the loop (a log line, preview, checkpoint, the
        end, a stop): every such state is checked first."""
        c = self.config.run
        return (
            i % c.log_every == 0
            or i % c.preview_every == 0
            or i % c.checkpoint_every == 0
            or i in (self.config.schedule.iterations, stop_after)
            or self._stop_signal is not None
        )

    def _check(self, losses: dict[str, Tensor | float], i: int, started: tuple[float, int]) -> None:
        """Check the losses of the ``i``-th iteration (the guard commits or rolls back) and
        say the progress; ``started``: the loop's start time and iteration."""
        state, total = self.recipe.state, self.config.schedule.iterations
        values, good = self.guard.check(losses)
        if good:  # a rolled-back state is a note, not a point of the history
            state.history.append(values)
        rate = (i - started[1]) / max(time.perf_counter() - started[0], 1e-9)
        self._say(
            {
                "event": PROGRESS,
                "iteration": i,
                "total": total,
                "phase": self.recipe.schedule.phase(i - 1),
                "losses": values,
                "it_per_s": rate,
                "eta_s": (total - i) / max(rate, 1e-9),
                "preview": self.latest_preview,
                "device": str(self.recipe.device),
                **state.stability(),
            }
        )

    def _leave_marks(self, i: int, stop_after: int | None) -> None:
        """After iteration ``i``: the preview and the checkpoint when due; a stop request (or
        ``stop_after``) stops here, checkpointed."""
        c, total = self.config.run, self.config.schedule.iterations
        stop = self._stop_signal is not None or i == stop_after
        if i % c.preview_every == 0 and i < total:
            path = self.run_dir / "previews" / f"iter_{i:06d}.png"
            self.latest_preview = str(write_png(path, self.recipe.preview_grid()))
        if i % c.checkpoint_every == 0 or stop:
            self.save_checkpoint()
        if stop:
            raise RunInterrupted(
                f"stopped at iteration {i} of {total}; checkpoint {self.checkpoint_path}"
            )

    # -- outputs --------------------------------------------------------------------------------------
    def write_bundle(self) -> Path:
        """Bake the texture, assemble the metadata and write the bundle to ``out``."""
        return write_final_bundle(self.recipe, self.out)

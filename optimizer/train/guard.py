"""The stability guard's device side: flags raised without waiting, read once per check.

The loop never waits for the GPU between its checks. Each step records on the device whether
a loss or parameter went non-finite and whether the guidance's gradient did; the rasteriser
budgets record the most candidate pairs they needed. Every ``run.log_every`` iterations
:meth:`StepFlags.read` brings all of it to the host with the losses in one copy (the loop's
only sync) and says what went wrong; :class:`RunGuard` then commits the state as the good
one or rolls it back to the last good one.
"""

from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor

from diffhead_formats.protocol import ROLLBACK

from ..render.rasterize import CandidateBudget
from .state import SNAPSHOT_KEYS

if TYPE_CHECKING:
    from .recipe import Recipe

__all__ = ["CheckResult", "RunGuard", "StepFlags"]


@dataclasses.dataclass
class CheckResult:
    values: dict[str, float]  # the losses, read
    nonfinite: bool  # a loss or parameter went non-finite since the last check
    guidance_nonfinite: int  # iterations since then whose SDS gradient was not finite
    overflowed: list[
        tuple[str, CandidateBudget, int]
    ]  # (name, budget, pairs needed) that ran short

    @property
    def good(self) -> bool:
        return (
            not self.nonfinite
            and not self.overflowed
            and all(math.isfinite(v) for v in self.values.values())
        )


class StepFlags:
    """Device-side flags since the last :meth:`read`."""

    def __init__(self, device: torch.device) -> None:
        self.device = device
        self._nonfinite: Tensor | None = None  # bool: a non-finite value since the last read
        self._guidance_nonfinite: Tensor | None = None  # int: such SDS gradients since then

    def guidance(self, gradient: Tensor) -> None:
        """Count a non-finite SDS gradient (counted, not zeroed: the check rolls the step back)."""
        bad = (~torch.isfinite(gradient).all()).int()
        self._guidance_nonfinite = (
            bad if self._guidance_nonfinite is None else self._guidance_nonfinite + bad
        )

    def step(self, total: Tensor, parameters) -> None:
        """Flag a non-finite total loss or parameter after an optimiser step."""
        sums = torch.stack([p.detach().sum() for p in parameters])
        finite = torch.isfinite(total) & torch.isfinite(sums).all()
        self._nonfinite = ~finite if self._nonfinite is None else self._nonfinite | ~finite

    def read(
        self, losses: dict[str, Tensor | float], budgets: dict[str, CandidateBudget]
    ) -> CheckResult:
        """The losses, the flags and the budgets' needs in one host copy; the flags are reset."""
        keys = list(losses)
        zero = torch.zeros((), device=self.device)
        flag = self._nonfinite if self._nonfinite is not None else zero
        bad_guidance = self._guidance_nonfinite if self._guidance_nonfinite is not None else zero
        recorded = [(name, b) for name, b in budgets.items() if b.needed is not None]
        read = torch.stack(
            [torch.as_tensor(losses[k], dtype=torch.float64, device=self.device) for k in keys]
            + [flag.double(), bad_guidance.double()]
            + [b.needed.double() for _, b in recorded]
        ).tolist()  # the one sync
        self._nonfinite = self._guidance_nonfinite = None
        values = dict(zip(keys, read[: len(keys)]))
        if "iteration" in values:
            values["iteration"] = int(values["iteration"])
        overflowed = [
            (name, b, int(n))
            for (name, b), n in zip(recorded, read[len(keys) + 2 :])
            if n > b.pairs
        ]
        return CheckResult(values, read[len(keys)] > 0, int(read[len(keys) + 1]), overflowed)


class RunGuard:
    """The stability guard of one recipe's run: every check reads the losses and flags (one
    sync), then commits the state as the good one, or rolls back to the last good one: after a
    non-finite value with lower learning rates, after a rasteriser budget overflow (the budget
    grown) redoing the iterations since with the same draws."""

    def __init__(self, recipe: Recipe) -> None:
        self.recipe = recipe
        self.remember()

    def remember(self) -> None:
        """Take the present state as the good one (:data:`~optimizer.train.state.SNAPSHOT_KEYS`)."""
        self._good = self.recipe.state.to_dict(self.recipe.modules, SNAPSHOT_KEYS)

    def check(self, losses: dict[str, Tensor | float]) -> tuple[dict[str, float], bool]:
        """Read and judge ``losses`` (:meth:`StepFlags.read`); returns the values and whether
        they were good (else the state was rolled back)."""
        state = self.recipe.state
        result = self.recipe.flags.read(losses, state.budgets)
        values = result.values
        if result.guidance_nonfinite:
            state.guidance_nonfinite += result.guidance_nonfinite
            state.notes.append(
                f"iteration {values['iteration']}: the guidance returned a non-finite SDS gradient in "
                f"{result.guidance_nonfinite} iteration(s) since the last check "
                f"({state.guidance_nonfinite} in all)"
            )
        for name, budget, needed in result.overflowed:
            old = budget.pairs
            budget.grow(needed)
            state.notes.append(
                f"iteration {values['iteration']}: the {name} rasterisation needed {needed} candidate "
                f"pairs, more than its budget of {old}; grew it to {budget.pairs} and rolled back "
                "the iterations since the last check"
            )
        if result.good:
            self.remember()
        else:
            self.rollback(values, non_finite=result.nonfinite or not result.overflowed)
        return values, result.good

    def rollback(self, losses: dict[str, Any], non_finite: bool = True) -> None:
        """Back to the last good state; after non-finite values also with lower learning rates
        (an overflowed rasteriser budget is not the optimisation's fault: rates stay, and the
        same iterations are redone with the same draws)."""
        recipe = self.recipe
        state, optim, i = recipe.state, recipe.config.optim, losses["iteration"]
        if non_finite:
            state.rollbacks += 1
            if state.rollbacks > optim.max_nan_rollbacks:
                raise FloatingPointError(
                    f"non-finite values at iteration {i} after {state.rollbacks - 1} rollbacks; "
                    f"losses {losses}"
                )
        keys = SNAPSHOT_KEYS
        if non_finite:
            keys = tuple(k for k in SNAPSHOT_KEYS if k not in ("iteration", "generator"))
        state.load_dict(self._good, recipe.modules, keys)
        if non_finite:
            state.lr_scale *= optim.nan_lr_factor
            recipe.scale_learning_rates()
            state.notes.append(
                f"iteration {i}: non-finite loss or gradient, rolled back to the last good state "
                f"and lowered the learning rates to x{state.lr_scale:g}"
            )
        recipe.progress({"event": ROLLBACK, "iteration": i, "lr_scale": state.lr_scale})

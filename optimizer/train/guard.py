"""The stability guard's device side: flags raised without waiting, read once per check.

The loop never waits for the GPU between its checks. Each step records on the device whether
a loss or parameter went non-finite and whether the guidance's gradient did; the rasteriser
budgets record the most candidate pairs they needed. Every ``run.log_every`` iterations
:meth:`StepFlags.read` brings all of it to the host with the losses in one copy (the loop's
only sync) and says what went wrong; the Trainer then commits the state or rolls it back
(``Trainer.check_finite``).
"""

from __future__ import annotations

import dataclasses
import math

import torch
from torch import Tensor

from ..render.rasterize import CandidateBudget

__all__ = ["StepFlags", "CheckResult"]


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

"""Measuring the optimiser: ``diffhead bench`` (:mod:`.bench`), per-stage timing (:mod:`.timing`)
and the host-device sync audit (:mod:`.host_sync`). Tooling, not runtime: the runtime never
imports this package; the bench drives the training loop through its public API only."""

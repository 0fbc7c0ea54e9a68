"""The optimisation: configuration, schedule, sampling, losses and the training loop."""

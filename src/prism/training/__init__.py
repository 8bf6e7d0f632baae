"""Pieces of the behavior-cloning trainer (``prism.train``): optimiser and schedule, EMA,
augmentations, the resumable sampler, checkpoints and distributed set-up."""

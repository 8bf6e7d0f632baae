"""Shared test settings: one torch thread (timings and results stable under load), headless GL."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PRISM_TEXT_ENCODER", "hash")  # fast, deterministic instruction embeddings in tests

import torch  # noqa: E402

torch.set_num_threads(1)

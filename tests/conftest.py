"""Shared test settings: one torch thread (timings and results stable under load), headless GL."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PRISM_TEXT_ENCODER", "hash")  # fast, deterministic instruction embeddings in tests

import torch  # noqa: E402

torch.set_num_threads(1)


import pytest  # noqa: E402


@pytest.fixture(autouse=True, scope="module")
def _close_cached_envs_after_module():
    """Envs cached by the remembench tests live for one test module, not the whole session."""
    yield
    import sys

    helpers = sys.modules.get("_remembench_helpers")
    if helpers is not None:
        helpers.close_cached_envs()


@pytest.fixture(scope="session")
def retrievefruit_demos(tmp_path_factory):
    """Three perturbed RetrieveFruit-lite expert demos at 32 px (collection seed 1), collected once for the
    probe tests that replay and featurise real episodes."""
    from remembench.collect import collect

    return collect("RetrieveFruit", 3, tmp_path_factory.mktemp("rf_demos") / "rf.hdf5", seed=1, camera_size=32,
                   progress=False, perturb=0.15)

"""Privileged object coordinates, end to end: remembench projects every object into the agent view,
`collect --object-coords` records them, the sampler yields them as observation.object_coords, and
sam2act (the one policy that reads them) trains and runs closed-loop on them."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

import prism
import remembench
from _remembench_helpers import cached_env
from remembench.kitchen.cameras import AGENTVIEW, project_points


def test_projection_puts_the_view_target_at_the_centre_and_keeps_image_orientation():
    env = cached_env("CookMeat")
    env.reset(seed=0)
    sim = env.unwrapped.sim_env.sim
    target = np.array([0.64, 0.0, 0.90])  # the agent view's look-at point (base at its work pose)
    pts = [target, target + [0, 0.1, 0], target + [0, 0, 0.1], [-3.0, 0, 1.0]]
    uv, visible = project_points(sim, AGENTVIEW, pts)
    np.testing.assert_allclose(uv[0], [0.5, 0.5], atol=1e-4)
    assert uv[1][0] < 0.5 and abs(uv[1][1] - 0.5) < 0.05  # the robot's left is the image's left
    assert uv[2][1] < 0.5  # up is up (v grows downward)
    assert visible[:3].all() and not visible[3]  # behind the camera
    assert np.all(uv[3] == 0.0)


def test_env_option_adds_coordinates_of_every_object_and_pads_the_parked_ones():
    env = remembench.make("WashAndReturnToContainer", render=False, object_coords=True)
    obs, info = env.reset(seed=0)
    assert obs in env.observation_space
    names = list(info["privileged"]["objects"])
    coords, pad = obs["object_coords"], obs["object_coords_is_pad"]
    assert coords.shape == (len(names), 2) and pad.shape == (len(names),)
    on_counter = [i for i, n in enumerate(names) if info["privileged"]["objects"][n][2] > 0.5]
    assert on_counter and not pad[on_counter].any()  # what lies on the counter is in view at the start
    parked = [i for i in range(len(names)) if i not in on_counter]
    assert pad[parked].all() and np.all(coords[parked] == 0)
    with pytest.raises(ValueError, match="object_coords"):
        remembench.make("CookMeat", object_coords="yes")
    assert "object_coords" not in remembench.make("CookMeat", render=False).reset(seed=0)[0]


@pytest.fixture(scope="module")
def coords_demos(tmp_path_factory):
    from remembench.collect import collect

    out = tmp_path_factory.mktemp("coords") / "CookMeat-lite-coords.hdf5"
    collect("CookMeat", 2, out, workers=1, seed=0, object_coords=True, camera_size=64, progress=False)
    return out


def test_collection_records_coordinates_and_the_sampler_keeps_them_out_of_the_state(coords_demos):
    from prism.data.sampler import HistoryDataset

    with h5py.File(coords_demos, "r") as f:
        demo = f["data"][sorted(f["data"])[0]]
        n = len(demo["actions"])
        assert demo["obs/object_coords"].shape[0] == n and demo["obs/object_coords"].shape[2] == 2
        assert demo["obs/object_coords_is_pad"].shape == demo["obs/object_coords"].shape[:2]
    ds = HistoryDataset(coords_demos, memory_steps=4, memory_stride=2, chunk_size=3)
    assert "object_coords" not in ds.state_keys and "object_coords_is_pad" not in ds.state_keys
    item = ds[0]
    m = ds.num_objects
    assert item["observation.object_coords"].shape == (4, m, 2)
    assert item["observation.object_coords_is_pad"][item["observation.state_is_pad"]].all()  # padding steps
    assert ds.policy_overrides()["num_objects"] == m and ds.observation_adapter().object_coords


def test_sam2act_trains_on_collected_coordinates_and_runs_closed_loop(coords_demos, tmp_path):
    from prism.config import ConfigError
    from prism.evaluate import Checkpoint, evaluate_checkpoint
    from prism.evaluation.runner import RolloutConfig
    from prism.run_config import RunConfig
    from prism.train import Trainer, train

    def config(policy, path):
        return RunConfig.from_dict({
            "name": policy, "output_dir": str(tmp_path / "runs"),
            "model": {"policy": policy, "d_model": 16, "n_layers": 3, "n_heads": 2, "head_hidden": 32},
            "data": {"path": str(path), "encoder_id": "patch4", "memory_steps": 4, "memory_stride": 4,
                     "chunk_size": 4, "text_dim": 32},
            "train": {"max_steps": 2, "batch_size": 2, "warmup_steps": 1, "checkpoint_every": 2,
                      "progress": False, "tensorboard": False, "device": "cpu"}})

    policy_dir = train(config("sam2act", coords_demos))
    ckpt = Checkpoint.load(policy_dir)
    assert ckpt.env_options() == {"object_coords": True}
    ckpt.check_layout("CookMeat", "lite", 128)
    result = evaluate_checkpoint(ckpt, RolloutConfig(task="CookMeat", trials=1, num_envs=1, max_steps=16,
                                                     video_trials=0), progress=False)
    assert result.to_dict()["trials"] == 1 and result.to_dict()["failed_trials"] == 0
    # the same data trains prism, which ignores the coordinates ...
    assert prism.load_policy(train(config("prism", coords_demos))).config.state_dim == ckpt.policy.config.state_dim
    # ... and data without them is refused for sam2act before any step, naming the fix
    with h5py.File(coords_demos, "r") as f, h5py.File(tmp_path / "plain.hdf5", "w") as g:
        f.copy("data", g)
        for demo in g["data"]:
            del g["data"][demo]["obs/object_coords"], g["data"][demo]["obs/object_coords_is_pad"]
    with pytest.raises(ConfigError, match="--object-coords"):
        Trainer(config("sam2act", tmp_path / "plain.hdf5"))

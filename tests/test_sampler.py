"""Long-history sampler: windows vs hand-computed indices, padding, stride, chunk targets at the
episode end, features/images, workers, statistics, the observation adapter."""

from __future__ import annotations

import pickle
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

sys.path.insert(0, str(Path(__file__).parent))
from _features_helpers import CAMERAS, bump_action, decode_frame_value, frame_value, write_demo_file  # noqa: E402

from prism.data.features import StaleCacheError  # noqa: E402
from prism.data.observation_adapter import ObservationAdapter  # noqa: E402
from prism.data.sampler import HistoryDataset  # noqa: E402

torch.set_num_threads(1)
AGENT, WRIST = CAMERAS


@pytest.fixture
def demos(tmp_path):
    return write_demo_file(tmp_path / "demos.hdf5", lengths=(10, 7), image_size=16)


def _ds(path, **kw):
    base = dict(memory_steps=4, memory_stride=3, chunk_size=5, text_dim=32)
    return HistoryDataset(path, **{**base, **kw})


def _window(ds, demo, t):
    for i in range(len(ds)):
        if ds.window(i) == (demo, t):
            return ds[i]
    raise AssertionError(f"no window ending at {demo} t={t}")


def test_windows_end_at_every_step(demos):
    ds = _ds(demos)
    assert len(ds) == 17
    assert [ds.window(i) for i in (0, 9, 10, 16, -1)] == [("demo_0", 0), ("demo_0", 9), ("demo_1", 0),
                                                          ("demo_1", 6), ("demo_1", 6)]
    strided = _ds(demos, window_stride=4)
    assert [strided.window(i) for i in range(len(strided))] == [("demo_0", 0), ("demo_0", 4), ("demo_0", 8),
                                                                ("demo_1", 0), ("demo_1", 4)]
    with pytest.raises(IndexError, match="out of range for 17 windows"):
        ds[17]


def test_cover_windows_supervise_every_step_with_little_padding(demos):
    from prism.data.sampler import cover_window_ends

    # demos of 10 and 7 steps, T=4, s=3: a window spans 10 control steps
    ds = _ds(demos, windows="cover")
    wins = [ds.window(i) for i in range(len(ds))]
    assert wins == [("demo_0", 7), ("demo_0", 8), ("demo_0", 9), ("demo_1", 4), ("demo_1", 5), ("demo_1", 6)]
    # every control step of every demo is a supervised memory step of some window
    for demo, n in (("demo_0", 10), ("demo_1", 7)):
        covered = {t - j * 3 for d, t in wins if d == demo for j in range(4) if t - j * 3 >= 0}
        assert covered == set(range(n))
    # long demos: windows half a window apart per phase, the first one reaching the start
    ends = cover_window_ends(100, memory_steps=8, memory_stride=2)
    assert ends.max() == 99 and 98 in ends and len(ends) == 2 * 12  # 99, 91, ..., 11 (and 98, ..., 10)
    steps = [e - 2 * j for e in ends for j in range(8) if e - 2 * j >= 0]
    assert set(steps) == set(range(100))
    assert np.bincount(steps).max() <= 2  # no step is weighted more than twice
    with pytest.raises(ValueError, match="windows must be one of"):
        _ds(demos, windows="random")


def test_window_with_start_padding_matches_hand_computed_indices(demos):
    # T=4, s=3, window ending at t=4: memory steps at -5, -2, 1, 4 -> two padded steps.
    item = _window(_ds(demos), "demo_0", 4)
    assert item["observation.state_is_pad"].tolist() == [True, True, False, False]
    state = item["observation.state"]
    assert state.shape == (4, 5)
    # default state keys sorted: robot0_eef_pos [t, t+.5, d], robot0_gripper_qpos [-t, 100+d]
    assert state[2].tolist() == [1, 1.5, 0, -1, 100] and state[3].tolist() == [4, 4.5, 0, -4, 100]
    assert (state[:2] == 0).all()
    act = item["action"]
    assert act.shape == (4, 5, 3)
    assert act[2, :, 0].tolist() == [1, 2, 3, 4, 5] and act[3, :, 0].tolist() == [4, 5, 6, 7, 8]
    assert act[3, :, 2].tolist() == [4, 5, 6, 0, 1]  # t % 7
    assert (act[:2] == 0).all()
    assert item["action_is_pad"].tolist() == [[True] * 5, [True] * 5, [False] * 5, [False] * 5]
    assert item["observation.timestep"].tolist() == [0, 0, 0, 1]
    assert item["observation.previous_action_is_pad"].item() is True
    assert (item["observation.previous_action"] == 0).all()


def test_chunk_targets_padded_at_episode_end(demos):
    # window ending at the last step t=9 of demo_0: memory steps 0, 3, 6, 9
    item = _window(_ds(demos), "demo_0", 9)
    assert not item["observation.state_is_pad"].any()
    assert item["observation.state"][:, 0].tolist() == [0, 3, 6, 9]
    act, pad = item["action"][..., 0], item["action_is_pad"]
    assert act[2].tolist() == [6, 7, 8, 9, 9] and pad[2].tolist() == [False] * 4 + [True]
    assert act[3].tolist() == [9] * 5 and pad[3].tolist() == [False] + [True] * 4  # last action repeated
    assert item["observation.timestep"].tolist() == [0, 1, 2, 3]
    assert item["observation.previous_action_is_pad"].item() is True  # step 0 - 3 < 0


def test_mid_episode_window_previous_action_and_timestep(demos):
    # T=3, s=2, window ending at t=8: memory steps 4, 6, 8; previous action = actions[2]
    ds = _ds(demos, memory_steps=3, memory_stride=2, chunk_size=2)
    item = _window(ds, "demo_0", 8)
    assert item["observation.state"][:, 0].tolist() == [4, 6, 8]
    assert item["observation.timestep"].tolist() == [2, 3, 4]
    assert item["observation.previous_action_is_pad"].item() is False
    assert item["observation.previous_action"].tolist() == [2, 0, 2]
    # the action executed at memory step j is action[j, 0]; and its successor is previous for j+1
    assert item["action"][:, 0, 0].tolist() == [4, 6, 8]
    # demo_1 has its own offsets: actions 1000 + t
    item = _window(ds, "demo_1", 5)
    assert item["action"][:, :, 0].tolist() == [[1001, 1002], [1003, 1004], [1005, 1006]]
    assert item["action_is_pad"].tolist() == [[False, False]] * 3
    assert item["observation.previous_action_is_pad"].item() is True  # 1 - 2 < 0
    item = _window(ds, "demo_1", 6)
    assert item["action_is_pad"][2].tolist() == [False, True]
    assert item["observation.previous_action"].tolist() == [1000, 1, 0]


def test_odd_end_step_timestep_uses_floor_division(demos):
    item = _window(_ds(demos, memory_steps=2, memory_stride=4, chunk_size=1), "demo_0", 7)
    assert item["observation.state"][:, 0].tolist() == [3, 7]
    assert item["observation.timestep"].tolist() == [0, 1]


def test_features_come_from_the_cache_at_the_memory_steps(demos):
    ds = _ds(demos, encoder_id="patch16")
    assert (ds.tokens_per_camera, ds.feature_dim) == (16, 48)
    item = _window(ds, "demo_1", 6)  # memory steps -3, 0, 3, 6
    for c, cam in enumerate(CAMERAS):
        f = item[f"observation.features.{cam}"]
        assert f.shape == (4, 16, 48) and f.dtype == torch.float32
        assert (f[0] == 0).all()
        assert decode_frame_value(f[1:, 7, 0]).tolist() == [frame_value(1, t, c) for t in (0, 3, 6)]
    assert "observation.images.robot0_eye_in_hand" not in item


def test_images_without_encoder(demos):
    ds = _ds(demos)
    item = _window(ds, "demo_0", 5)  # memory steps -4, -1, 2, 5
    img = item[f"observation.images.{WRIST}"]
    assert img.shape == (4, 3, 16, 16) and img.dtype == torch.uint8
    assert img[:, 1, 3, 3].tolist() == [0, 0, frame_value(0, 2, 1), frame_value(0, 5, 1)]
    assert ds.policy_overrides()["image_size"] == 16


def test_in_memory_matches_lazy_reads(demos):
    lazy = _ds(demos, encoder_id="patch16")
    ram = _ds(demos, encoder_id="patch16", in_memory=True)
    for i in (0, 5, 9, 12, 16):
        a, b = lazy[i], ram[i]
        assert a.keys() == b.keys()
        for k in a:
            torch.testing.assert_close(a[k], b[k])


def test_dataloader_workers_and_pickling(demos):
    ds = _ds(demos, encoder_id="patch16")
    ds[3]  # opens a handle in this process; workers must open their own
    clone = pickle.loads(pickle.dumps(ds))
    torch.testing.assert_close(clone[3]["observation.features." + AGENT], ds[3]["observation.features." + AGENT])
    loader = DataLoader(ds, batch_size=5, shuffle=False, num_workers=2)
    batches = list(loader)
    assert sum(len(b["observation.state"]) for b in batches) == len(ds)
    b = batches[0]
    assert b["observation.features." + AGENT].shape == (5, 4, 16, 48)
    assert b["observation.previous_action_is_pad"].shape == (5,) and b["task"].shape == (5, 32)
    torch.testing.assert_close(b["action"][2], ds[2]["action"])


def test_task_embedding_per_instruction(tmp_path):
    path = write_demo_file(tmp_path / "d.hdf5", lengths=(3, 3, 3), instructions=["wait 3 s", "wait 5 s", "wait 3 s"])
    from prism.encoders.text import encode_instructions

    ds = _ds(path, memory_steps=2, memory_stride=1, chunk_size=1)
    e = [ds[i]["task"] for i in (0, 3, 6)]
    assert torch.equal(e[0], e[2]) and not torch.equal(e[0], e[1])
    torch.testing.assert_close(e[1], encode_instructions(["wait 5 s"], dim=32)[0])


def test_stats_over_whole_dataset(demos):
    ds = _ds(demos)
    actions = np.concatenate([[[1000 * d + t, d, t % 7] for t in range(n)] for d, n in enumerate((10, 7))])
    np.testing.assert_allclose(ds.stats["action"]["mean"], actions.mean(0), rtol=1e-6)
    np.testing.assert_allclose(ds.stats["action"]["std"], actions.std(0), rtol=1e-6)
    assert ds.stats["observation.state"]["count"] == 17
    std = ds.stats["observation.state"]["std"]
    assert len(std) == 5 and all(s > 0 for s in std)


def test_constant_dims_get_unit_std(tmp_path):
    path = write_demo_file(tmp_path / "one.hdf5", lengths=(6,))
    ds = _ds(path)
    # demo index d is constant with a single demo: std 1, not 0
    assert ds.stats["action"]["std"][1] == 1.0 and ds.stats["observation.state"]["std"][2] == 1.0


def test_policy_overrides_build_a_policy_that_trains(demos):
    from prism.policies.registry import make_policy

    ds = _ds(demos, encoder_id="patch16")
    ov = ds.policy_overrides()
    assert ov == {"state_dim": 5, "action_dim": 3, "cameras": CAMERAS, "memory_steps": 4, "chunk_size": 5,
                  "text_dim": 32, "tokens_per_camera": 16, "feature_dim": 48}
    torch.manual_seed(0)
    policy = make_policy("prism", **ov, d_model=32, n_layers=3, n_heads=2, head_hidden=32)
    policy.set_normalization(ds.stats)
    batch = next(iter(DataLoader(ds, batch_size=6, shuffle=True)))
    loss, metrics = policy(batch)
    assert torch.isfinite(loss)
    loss.backward()
    assert policy.predict_action_chunk(batch).shape == (6, 4, 5, 3)


def test_stats_hold_the_instruction_embeddings_mean_and_std_over_demos(demos):
    ds = _ds(demos, encoder_id="patch16")
    task = ds.stats["task"]
    emb = np.stack([ds._task_embeddings[int(i)].numpy() for i in ds._demo_task])
    assert task["count"] == len(ds.demo_keys) and len(task["mean"]) == ds.text_dim
    assert np.allclose(task["mean"], emb.mean(0), atol=1e-6)
    std = emb.std(0)
    assert np.allclose(task["std"], np.where(std < 1e-6, 1.0, std), atol=1e-6)


def test_stale_cache_raises_unless_rebuild(demos):
    _ds(demos, encoder_id="patch16")
    bump_action(demos)
    with pytest.raises(StaleCacheError, match="prism cache-features"):
        _ds(demos, encoder_id="patch16")
    ds = _ds(demos, encoder_id="patch16", rebuild_cache=True)
    assert ds[0]["action"][-1, 0, 0].item() == -1.0  # window ending at t=0: its last step


def test_bad_arguments_are_named(demos):
    with pytest.raises(ValueError, match="memory_steps must be a positive integer, got 0"):
        _ds(demos, memory_steps=0)
    with pytest.raises(ValueError, match=r"state_keys \['robot0_joint_pos'\] are not obs keys"):
        _ds(demos, state_keys=["robot0_joint_pos"])
    with pytest.raises(ValueError, match=r"cameras \['wrist'\] not found.*cameras present"):
        _ds(demos, cameras=["wrist"])
    with pytest.raises(FileNotFoundError, match="nothere.hdf5"):
        _ds(demos.parent / "nothere.hdf5")


def test_state_keys_order_is_kept(demos):
    ds = _ds(demos, state_keys=["robot0_gripper_qpos", "robot0_eef_pos"], cameras=[WRIST])
    item = _window(ds, "demo_0", 9)
    assert item["observation.state"][3].tolist() == [-9, 100, 9, 9.5, 0]
    assert ds.cameras == [WRIST] and "observation.images." + AGENT not in item


# ------------------------------------------------------------------ observation adapter ----
def _env_obs(path, demo, t):
    """What a live env would return at control step t (docs/interfaces.md section 1)."""
    import h5py

    with h5py.File(path, "r") as f:
        obs = {k: np.asarray(v[t]) for k, v in f[f"data/{demo}/obs"].items()}
    obs["instruction"] = "task 0"
    return obs


def test_adapter_matches_the_sampler_exactly(demos, tmp_path):
    ds = _ds(demos, encoder_id="cnn-random", memory_stride=1)
    adapter = ds.observation_adapter()
    item = _window(ds, "demo_0", 6)
    single = adapter(_env_obs(demos, "demo_0", 6))
    assert single["observation.state"].shape == (1, 5)
    assert torch.equal(single["observation.state"][0], item["observation.state"][-1])
    assert torch.equal(single["task"][0], item["task"]), "live instructions get the training embedding"
    for cam in CAMERAS:
        # the adapter rounds through float16 like the cache; a CNN's float32 output can differ in the
        # last bit between batch sizes, which may flip one float16 rounding (<= 1 ulp, ~1e-3 here)
        torch.testing.assert_close(single[f"observation.features.{cam}"][0], item[f"observation.features.{cam}"][-1],
                                   rtol=0, atol=2e-3)
    batch = adapter([_env_obs(demos, "demo_0", 5), _env_obs(demos, "demo_0", 6)])
    assert batch["observation.features." + AGENT].shape == (2, 16, 64)
    assert torch.equal(batch["observation.state"], item["observation.state"][-2:])

    saved = adapter.save(tmp_path / "policy")
    assert saved.name == "observation_adapter.json"
    loaded = ObservationAdapter.load(tmp_path / "policy")
    assert loaded.to_dict() == adapter.to_dict()
    assert torch.equal(loaded(_env_obs(demos, "demo_0", 6))["observation.features." + WRIST],
                       single["observation.features." + WRIST])


def test_adapter_is_bit_identical_for_a_parameter_free_encoder(demos):
    ds = _ds(demos, encoder_id="patch16", memory_stride=1)
    item = _window(ds, "demo_1", 4)
    out = ds.observation_adapter()(_env_obs(demos, "demo_1", 4))
    for cam in CAMERAS:
        assert torch.equal(out[f"observation.features.{cam}"][0], item[f"observation.features.{cam}"][-1])


def test_adapter_embeds_instructions_with_the_training_encoder(demos, monkeypatch):
    ds = _ds(demos, encoder_id="patch16", text_encoder="hash")
    adapter = ds.observation_adapter()
    assert adapter.text_encoder == "hash-32" and adapter.text_dim == 32
    # another process default (here one that cannot even embed at text_dim=32) changes nothing
    monkeypatch.setenv("PRISM_TEXT_ENCODER", "minilm")
    task = ObservationAdapter.from_dict(adapter.to_dict())(_env_obs(demos, "demo_0", 1))["task"]
    demo0 = ds.demo_keys.index("demo_0")
    assert task.shape == (1, 32) and torch.equal(task[0], ds._task_embeddings[int(ds._demo_task[demo0])])


def test_adapter_refuses_an_encoder_it_cannot_make(demos):
    settings = _ds(demos, encoder_id="patch16").observation_adapter().to_dict()
    settings["text_encoder"] = "minilm-l6-v2"  # MiniLM is 384-d; this adapter says text_dim=32
    with pytest.raises(RuntimeError, match="trained with instruction embeddings 'minilm-l6-v2', which this process "
                                           "cannot make: .*384"):
        ObservationAdapter.from_dict(settings)(_env_obs(demos, "demo_0", 1))
    settings["text_encoder"] = "bert-base"
    with pytest.raises(RuntimeError, match="unknown instruction embedding 'bert-base'"):
        ObservationAdapter.from_dict(settings)(_env_obs(demos, "demo_0", 1))


def test_adapter_without_encoder_gives_images_and_names_missing_keys(demos):
    adapter = _ds(demos).observation_adapter()
    assert adapter.encoder_id is None
    out = adapter(_env_obs(demos, "demo_1", 2))
    assert out["observation.images." + AGENT].shape == (1, 3, 16, 16)
    assert out["observation.images." + AGENT].dtype == torch.uint8
    obs = _env_obs(demos, "demo_1", 2)
    del obs["robot0_eef_pos"]
    with pytest.raises(KeyError, match=r"lacks \['robot0_eef_pos'\]"):
        adapter(obs)
    with pytest.raises(ValueError, match="unknown keys"):
        ObservationAdapter.from_dict({"state_keys": [], "cameras": [], "bogus": 1})


def test_full_size_window_n512_stride4(tmp_path):
    """The paper's setting: 512 memory steps at stride 4 (about 100 s at 20 Hz) over a long episode."""
    path = write_demo_file(tmp_path / "long.hdf5", lengths=(2100, 300), image_size=8)
    ds = HistoryDataset(path, encoder_id="patch4", memory_steps=512, memory_stride=4, chunk_size=32, text_dim=16,
                        window_stride=50)
    assert [ds.window(i) for i in (0, 41, 42, 47)] == [("demo_0", 0), ("demo_0", 2050), ("demo_1", 0),
                                                       ("demo_1", 250)]
    item = _window(ds, "demo_0", 2050)  # memory steps 2050 - 4*511 = 6, 10, ..., 2050
    assert not item["observation.state_is_pad"].any()
    assert item["observation.state"][[0, 1, -1], 0].tolist() == [6, 10, 2050]
    assert item["observation.timestep"][[0, -1]].tolist() == [1, 512]
    assert item["observation.previous_action"][0].item() == 2 and not item["observation.previous_action_is_pad"]
    assert item["action"][-1, :, 0].tolist() == list(range(2050, 2082))
    feats = item["observation.features.robot0_eye_in_hand"]
    assert feats.shape == (512, 4, 48)
    assert decode_frame_value(feats[[0, -1], 0, 0]).tolist() == [frame_value(0, 6, 1), frame_value(0, 2050, 1)]
    item = _window(ds, "demo_1", 250)  # 250 // 4 = 62 -> 63 real steps, 449 padded
    pad = item["observation.state_is_pad"]
    assert int((~pad).sum()) == 63 and pad[:449].all()
    assert item["observation.state"][449, 0].item() == 2  # 250 - 4*62
    assert item["action_is_pad"][-1].tolist() == [False] * 32 and item["action_is_pad"][-1].shape == (32,)
    end = _ds(path, memory_steps=2, memory_stride=4, chunk_size=32, encoder_id="patch4")
    last = _window(end, "demo_0", 2099)
    assert last["action_is_pad"][-1].tolist() == [False] + [True] * 31


def _set_handover(path, steps: dict[str, int]) -> None:
    import json

    import h5py

    with h5py.File(path, "r+") as f:
        for demo, k in steps.items():
            g = f[f"data/{demo}"]
            g.attrs["ep_meta"] = json.dumps({**json.loads(g.attrs["ep_meta"]), "handover_step": k})


@pytest.mark.filterwarnings("ignore:.*no executed_actions")  # these driven demos record labels only
def test_supervise_from_handover_keeps_driven_steps_as_history_and_drops_targetless_windows(demos):
    _set_handover(demos, {"demo_0": 6})  # demo_0 driven for 6 of its 10 steps; demo_1 an expert demo
    ds = _ds(demos, memory_stride=1, chunk_size=2, supervise_from_handover=True)
    assert [ds.window(i) for i in range(len(ds))][:2] == [("demo_0", 5), ("demo_0", 6)]  # t + 1 >= 6
    assert len(ds) == (10 - 5) + 7
    item = _window(ds, "demo_0", 6)
    assert not item["action_is_pad"].any()  # every chunk entry exists ...
    assert item["action_is_context"].tolist() == [[True, True], [True, True], [True, False], [False, False]]
    assert not item["observation.previous_action_is_pad"]  # ... and the driver's action before the window is real
    assert not _window(ds, "demo_1", 0)["action_is_context"].any()
    plain = _ds(demos, memory_stride=1, chunk_size=2)
    assert "action_is_context" not in plain[0] and len(plain) == 17
    # action statistics summarise the targets only (demo_0's 6 driven labels are never trained on)
    assert ds.stat_arrays()["action"].shape[0] == 17 - 6 and plain.stat_arrays()["action"].shape[0] == 17
    np.testing.assert_array_equal(ds.stat_arrays()["action"][:4, 0], [6, 7, 8, 9])  # demo_0's actions are 1000*0 + t
    assert len(ds.stat_arrays()["observation.state"]) == 17  # every step is an input
    ds.close(), plain.close()
    _set_handover(demos, {"demo_0": 10, "demo_1": 7})  # the driver finished both episodes
    with pytest.raises(ValueError, match="leaves no supervised step"):
        _ds(demos, supervise_from_handover=True)


def test_driven_steps_history_is_what_the_driver_executed_not_the_label_beside_it(demos):
    import h5py

    with h5py.File(demos, "r+") as f:  # the driver did something else than the plan's labels
        labels = f["data/demo_0/actions"][()]
        f["data/demo_0"].create_dataset("executed_actions", data=-labels - 1)
    _set_handover(demos, {"demo_0": 6})
    ds = _ds(demos, memory_stride=1, chunk_size=2, supervise_from_handover=True)
    item = _window(ds, "demo_0", 6)  # memory steps 3..6; chunks [3, 4] ... [6, 7]
    context = item["action_is_context"]
    first = item["action"][..., 0]  # actions are 1000*0 + t in dimension 0; executed -t - 1
    np.testing.assert_array_equal(first[context], -np.array([3, 4, 4, 5, 5]) - 1.0)
    np.testing.assert_array_equal(first[~context], [6, 6, 7])  # the targets stay the expert's labels
    assert item["observation.previous_action"][0] == -2 - 1  # step 2, driven
    assert float(ds.stat_arrays()["action"][:, 0].min()) >= 0  # statistics: targets only, never executed
    # an expert demo (no handover) and a run without the rule keep the labels everywhere
    np.testing.assert_array_equal(_window(ds, "demo_1", 3)["action"][..., 0], 1000 + np.array(
        [[0, 1], [1, 2], [2, 3], [3, 4]], np.float32))
    plain = _ds(demos, memory_stride=1, chunk_size=2)
    np.testing.assert_array_equal(_window(plain, "demo_0", 6)["action"][..., 0], [[3, 4], [4, 5], [5, 6], [6, 7]])
    ds.close(), plain.close()


def test_a_driven_episode_without_executed_actions_warns_and_keeps_its_labels(demos):
    _set_handover(demos, {"demo_0": 6})
    with pytest.warns(RuntimeWarning, match="no executed_actions"):
        ds = _ds(demos, memory_stride=1, chunk_size=2, supervise_from_handover=True)
    assert _window(ds, "demo_0", 6)["observation.previous_action"][0] == 2
    ds.close()

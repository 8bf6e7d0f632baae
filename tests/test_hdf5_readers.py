"""prism.data.hdf5.DemoFile on robomimic, RoboCasa v0.2, LIBERO and ReMemBench files.

The foreign files are small ones built here to each project's documented layout:
robomimic (docs "Dataset Structure": data.attrs env_args/total, demo attrs num_samples/
model_file, obs/next_obs/rewards/dones, mask/ filter keys), RoboCasa v0.2 (robomimic layout
with demo.attrs['ep_meta'] JSON holding 'lang', 12-dim PandaOmron actions, action_dict/,
demo numbering from 1) and LIBERO (data.attrs problem_info JSON with language_instruction,
bddl_file_name, macros_image_convention; obs agentview_rgb, eye_in_hand_rgb, joint_states, ...).
"""

from __future__ import annotations

import json
import pickle
import shutil

import h5py
import numpy as np
import pytest

from _collect_helpers import FAKE_FACTORIES
from prism.data.hdf5 import DatasetError, DemoFile
from remembench.collect import collect

RNG = np.random.default_rng(0)


def _lowdim(n: int, d: int) -> np.ndarray:
    return RNG.normal(size=(n, d)).astype(np.float64)


def _images(n: int, size: int) -> np.ndarray:
    return RNG.integers(0, 256, size=(n, size, size, 3), dtype=np.uint8)


def make_robomimic_file(path, demos=12, n=5, image_size=12):
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({"env_name": "Lift", "type": 1,
                                             "env_kwargs": {"robots": ["Panda"], "control_freq": 20}})
        total = 0
        for i in range(demos):
            length = n + i % 3
            g = data.create_group(f"demo_{i}")
            g.attrs["num_samples"] = length
            g.attrs["model_file"] = "<mujoco model='lift'/>"
            g.create_dataset("actions", data=_lowdim(length, 7))
            g.create_dataset("states", data=_lowdim(length, 32))
            g.create_dataset("rewards", data=np.zeros(length))
            g.create_dataset("dones", data=np.eye(1, length, length - 1, dtype=np.int64)[0])
            for group in ("obs", "next_obs"):
                g.create_dataset(f"{group}/agentview_image", data=_images(length, image_size))
                g.create_dataset(f"{group}/robot0_eye_in_hand_image", data=_images(length, image_size))
                g.create_dataset(f"{group}/robot0_eef_pos", data=_lowdim(length, 3))
                g.create_dataset(f"{group}/robot0_eef_quat", data=_lowdim(length, 4))
                g.create_dataset(f"{group}/robot0_gripper_qpos", data=_lowdim(length, 2))
                g.create_dataset(f"{group}/object", data=_lowdim(length, 10))
            total += length
        data.attrs["total"] = total
        f["mask/train"] = np.array([f"demo_{i}" for i in range(demos - 2)], dtype="S")
        f["mask/valid"] = np.array([f"demo_{i}" for i in range(demos - 2, demos)], dtype="S")
    return path


ROBOCASA_LANG = "pick the apple from the counter and place it in the cabinet"


def make_robocasa_file(path, demos=3, n=6):
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({
            "env_name": "PnPCounterToCab", "type": 1, "env_version": "0.2", "robosuite_version": "1.5.1",
            "env_kwargs": {"robots": "PandaOmron", "layout_ids": -1, "style_ids": -1,
                           "controller_configs": {"type": "BASIC"}, "translucent_robot": False}}, indent=4)
        total = 0
        for i in range(1, demos + 1):  # RoboCasa numbers demos from 1
            g = data.create_group(f"demo_{i}")
            g.attrs["model_file"] = "<mujoco model='kitchen'/>"
            g.attrs["ep_meta"] = json.dumps({
                "lang": ROBOCASA_LANG if i != 2 else "open the microwave door",
                "layout_id": 3, "style_id": 5, "object_cfgs": [{"name": "obj", "category": "apple"}],
                "fixture_refs": {"cab": "cabinet_main"}, "cam_configs": {}})
            g.attrs["num_samples"] = n
            g.create_dataset("actions", data=_lowdim(n, 12))
            g.create_dataset("actions_abs", data=_lowdim(n, 12))
            for key, width in (("rel_pos", 3), ("rel_rot_axis_angle", 3), ("rel_rot_6d", 6),
                               ("gripper", 1), ("base_mode", 1)):
                g.create_dataset(f"action_dict/{key}", data=_lowdim(n, width).astype(np.float32))
            g.create_dataset("states", data=_lowdim(n, 60))
            for cam in ("robot0_agentview_left_image", "robot0_agentview_right_image",
                        "robot0_eye_in_hand_image"):
                g.create_dataset(f"obs/{cam}", data=_images(n, 16))
            for key, width in (("robot0_base_pos", 3), ("robot0_base_quat", 4),
                               ("robot0_base_to_eef_pos", 3), ("robot0_base_to_eef_quat", 4),
                               ("robot0_eef_pos", 3), ("robot0_eef_quat", 4),
                               ("robot0_gripper_qpos", 2), ("robot0_gripper_qvel", 2),
                               ("robot0_joint_pos", 7)):
                g.create_dataset(f"obs/{key}", data=_lowdim(n, width))
            total += n
        data.attrs["total"] = total
        f["mask/10_demos"] = np.array([f"demo_{i}" for i in range(1, demos + 1)], dtype="S")
    return path


LIBERO_LANG = "put the black bowl on the plate"


def make_libero_file(path, demos=3, n=7):
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_name"] = "Libero_Tabletop_Manipulation"
        data.attrs["problem_info"] = json.dumps({"problem_name": "libero_tabletop_manipulation",
                                                 "domain_name": "libero_tabletop",
                                                 "language_instruction": LIBERO_LANG})
        data.attrs["macros_image_convention"] = "opengl"
        data.attrs["bddl_file_name"] = "libero/bddl_files/libero_spatial/put_the_black_bowl_on_the_plate.bddl"
        data.attrs["bddl_file_content"] = "(define (problem LIBERO_Tabletop_Manipulation))"
        data.attrs["env_args"] = json.dumps({"type": 1, "env_name": "Libero_Tabletop_Manipulation",
                                             "problem_name": "libero_tabletop_manipulation",
                                             "bddl_file": "put_the_black_bowl_on_the_plate.bddl",
                                             "env_kwargs": {"camera_heights": 128}})
        total = 0
        for i in range(demos):
            g = data.create_group(f"demo_{i}")
            g.create_dataset("obs/gripper_states", data=_lowdim(n, 2))
            g.create_dataset("obs/joint_states", data=_lowdim(n, 7))
            ee = _lowdim(n, 6)
            g.create_dataset("obs/ee_states", data=ee)
            g.create_dataset("obs/ee_pos", data=ee[:, :3])
            g.create_dataset("obs/ee_ori", data=ee[:, 3:])
            g.create_dataset("obs/agentview_rgb", data=_images(n, 16))
            g.create_dataset("obs/eye_in_hand_rgb", data=_images(n, 16))
            g.create_dataset("actions", data=_lowdim(n, 7))
            g.create_dataset("states", data=_lowdim(n, 79))
            g.create_dataset("robot_states", data=_lowdim(n, 9))
            g.create_dataset("rewards", data=np.eye(1, n, n - 1, dtype=np.uint8)[0])
            g.create_dataset("dones", data=np.eye(1, n, n - 1, dtype=np.uint8)[0])
            g.attrs["num_samples"] = n
            g.attrs["model_file"] = "<mujoco model='libero'/>"
            g.attrs["init_state"] = _lowdim(1, 79)[0]
            total += n
        data.attrs["num_demos"] = demos
        data.attrs["total"] = total
    return path


@pytest.fixture()
def ours(tmp_path):
    return collect("Fake", 3, tmp_path / "ours.hdf5", seed=5, camera_size=8, progress=False,
                   **FAKE_FACTORIES)


# ----------------------------------------------------------------------------- the three layouts

def test_robomimic_file(tmp_path):
    path = make_robomimic_file(tmp_path / "lift.hdf5")
    with DemoFile(path) as f:
        assert f.format == "robomimic"
        assert f.demo_keys[:3] == ["demo_0", "demo_1", "demo_2"] and f.demo_keys[-2:] == ["demo_10", "demo_11"]
        assert f.obs_keys == ["agentview_image", "object", "robot0_eef_pos", "robot0_eef_quat",
                              "robot0_eye_in_hand_image", "robot0_gripper_qpos"]
        assert f.env_args["env_name"] == "Lift"
        assert f.instruction("demo_3") == "" and f.ep_meta("demo_3") == {}
        assert f.num_samples("demo_1") == 6
        a = f.actions("demo_1")
        assert a.shape == (6, 7) and a.dtype == np.float32
        with h5py.File(path, "r") as raw:
            np.testing.assert_array_equal(f.obs("demo_2", "agentview_image"), raw["data/demo_2/obs/agentview_image"][()])
        f.validate()


def test_robocasa_v02_file(tmp_path):
    path = make_robocasa_file(tmp_path / "pnp.hdf5")
    with DemoFile(path) as f:
        assert f.format == "robocasa"
        assert f.demo_keys == ["demo_1", "demo_2", "demo_3"]
        assert "robot0_agentview_left_image" in f.obs_keys and "robot0_base_to_eef_pos" in f.obs_keys
        assert f.instruction("demo_1") == ROBOCASA_LANG
        assert f.instruction("demo_2") == "open the microwave door"
        assert f.ep_meta("demo_3")["layout_id"] == 3
        assert f.actions("demo_1").shape == (6, 12)
        assert f.obs("demo_1", "robot0_eye_in_hand_image", 0).shape == (16, 16, 3)
        f.validate()


def test_libero_file(tmp_path):
    path = make_libero_file(tmp_path / "libero.hdf5")
    with DemoFile(path) as f:
        assert f.format == "libero"
        assert f.obs_keys == ["agentview_rgb", "ee_ori", "ee_pos", "ee_states", "eye_in_hand_rgb",
                              "gripper_states", "joint_states"]
        assert f.image_convention == "opengl"
        for demo in f.demo_keys:
            assert f.instruction(demo) == LIBERO_LANG
        assert f.ep_meta("demo_0")["problem_info"]["problem_name"] == "libero_tabletop_manipulation"
        assert f.env_args["bddl_file"].endswith(".bddl")
        assert f.actions("demo_0").dtype == np.float32
        f.validate()


def test_remembench_file(ours):
    with DemoFile(ours) as f:
        assert f.format == "remembench"
        assert f.instruction("demo_0").startswith("press the button")
        assert f.ep_meta("demo_0")["episode_index"] == 0
        f.validate()


def test_format_can_be_forced_and_unknown_formats_are_rejected(tmp_path):
    path = make_robocasa_file(tmp_path / "pnp.hdf5")
    with DemoFile(path, format="robomimic") as f:
        assert f.format == "robomimic"
    with pytest.raises(DatasetError, match="unknown format 'lerobot'"):
        DemoFile(path, format="lerobot")


# ----------------------------------------------------------------------------- lazy rows

def test_obs_reads_the_requested_rows_in_the_requested_order(tmp_path):
    path = make_robomimic_file(tmp_path / "lift.hdf5", demos=2, n=9)
    with DemoFile(path) as f, h5py.File(path, "r") as raw:
        full = raw["data/demo_0/obs/agentview_image"][()]
        np.testing.assert_array_equal(f.obs("demo_0", "agentview_image", 4), full[4])
        np.testing.assert_array_equal(f.obs("demo_0", "agentview_image", slice(2, 8, 3)), full[2:8:3])
        idx = np.array([[7, 1], [1, -1]])
        np.testing.assert_array_equal(f.obs("demo_0", "agentview_image", idx), full[idx])
        assert f.obs("demo_0", "robot0_eef_pos", []).shape == (0, 3)
        with pytest.raises(IndexError, match="out of range for 9 rows"):
            f.obs("demo_0", "robot0_eef_pos", [0, 9])


def test_demo_file_pickles_by_path(tmp_path):
    path = make_libero_file(tmp_path / "libero.hdf5")
    with DemoFile(path) as f:
        clone = pickle.loads(pickle.dumps(f))
    with clone:
        assert clone.format == "libero" and clone.instruction("demo_1") == LIBERO_LANG


# ----------------------------------------------------------------------------- content hash

def test_content_hash_is_stable_path_independent_and_tracks_data(tmp_path):
    path = make_robomimic_file(tmp_path / "a.hdf5", demos=3)
    copy = tmp_path / "copy.hdf5"
    shutil.copyfile(path, copy)
    h = DemoFile(path).content_hash()
    assert h == DemoFile(path).content_hash() == DemoFile(copy).content_hash()
    with h5py.File(copy, "r+") as f:
        f["data/demo_1/obs/robot0_eef_pos"][2, 0] += 1e-3
    changed_lowdim = DemoFile(copy).content_hash()
    assert changed_lowdim != h
    with h5py.File(copy, "r+") as f:
        f["data/demo_1"].attrs["model_file"] = "<mujoco model='other'/>"
    assert DemoFile(copy).content_hash() != changed_lowdim


def test_content_hash_of_big_image_datasets_samples_frames(tmp_path):
    """Image datasets over 4 MiB are hashed by sampled rows: first and last always included."""
    path = tmp_path / "big.hdf5"
    with h5py.File(path, "w") as f:
        f.create_dataset("data/demo_0/actions", data=np.zeros((60, 7)))
        f.create_dataset("data/demo_0/obs/agentview_image", data=np.zeros((60, 160, 160, 3), np.uint8),
                         chunks=(1, 160, 160, 3))
    h = DemoFile(path).content_hash()
    with h5py.File(path, "r+") as f:
        f["data/demo_0/obs/agentview_image"][59, 80, 80, 1] = 7
    assert DemoFile(path).content_hash() != h


def test_content_hash_of_our_files_covers_the_digest(ours, tmp_path):
    other = collect("Fake", 3, tmp_path / "other.hdf5", seed=6, camera_size=8, progress=False,
                    **FAKE_FACTORIES)
    assert DemoFile(ours).content_hash() != DemoFile(other).content_hash()


# ----------------------------------------------------------------------------- bad input

def test_truncated_and_garbage_files_give_a_clear_error(tmp_path, ours):
    truncated = tmp_path / "truncated.hdf5"
    raw = ours.read_bytes()
    truncated.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(DatasetError, match=r"truncated\.hdf5.*corrupt or truncated"):
        DemoFile(truncated)
    garbage = tmp_path / "garbage.hdf5"
    garbage.write_bytes(b"not an hdf5 file at all" * 10)
    with pytest.raises(DatasetError, match=r"garbage\.hdf5: cannot be opened as HDF5"):
        DemoFile(garbage)
    with pytest.raises(DatasetError, match="no such file"):
        DemoFile(tmp_path / "missing.hdf5")


def test_corrupt_chunk_is_found_by_validate(tmp_path, ours):
    bad = tmp_path / "bad.hdf5"
    shutil.copyfile(ours, bad)
    with h5py.File(bad, "r") as f:
        info = f["data/demo_1/obs/robot0_agentview_center_image"].id.get_chunk_info(0)
    with open(bad, "r+b") as fh:
        fh.seek(info.byte_offset)
        fh.write(bytes(range(256))[: info.size])
    with DemoFile(bad) as f:
        with pytest.raises(DatasetError, match=r"bad\.hdf5: demo 'demo_1'"):
            f.validate()


def test_missing_obs_key_names_file_demo_and_key(tmp_path):
    path = make_robomimic_file(tmp_path / "lift.hdf5", demos=4)
    with h5py.File(path, "r+") as f:
        del f["data/demo_2/obs/robot0_eef_quat"]
    with DemoFile(path) as f:
        assert "robot0_eef_quat" not in f.obs_keys
        with pytest.raises(DatasetError, match=r"lift\.hdf5: demo 'demo_2' has no obs key 'robot0_eef_quat', which 'demo_0' has"):
            f.validate()
        with pytest.raises(DatasetError, match=r"lift\.hdf5: demo 'demo_2' has no obs key 'robot0_eef_quat'"):
            f.obs("demo_2", "robot0_eef_quat")
        with pytest.raises(DatasetError, match=r"no demo 'demo_99'; the file has 4 demos"):
            f.actions("demo_99")


def test_mismatched_shapes_between_demos_are_named(tmp_path):
    path = make_robomimic_file(tmp_path / "lift.hdf5", demos=3)
    with h5py.File(path, "r+") as f:
        del f["data/demo_1/obs/agentview_image"]
        f.create_dataset("data/demo_1/obs/agentview_image", data=_images(6, 20))
    with pytest.raises(DatasetError, match=r"demo 'demo_1', key 'obs/agentview_image': per-step shape "
                                           r"\(20, 20, 3\) differs from \(12, 12, 3\) in 'demo_0'"):
        DemoFile(path).validate()

    path = make_robomimic_file(tmp_path / "lift2.hdf5", demos=3)
    with h5py.File(path, "r+") as f:
        del f["data/demo_2/actions"]
        f.create_dataset("data/demo_2/actions", data=_lowdim(7, 6))
    with pytest.raises(DatasetError, match=r"demo 'demo_2', key 'actions': per-step shape \(6,\) differs"):
        DemoFile(path).validate()


def test_row_counts_and_num_samples_must_agree(tmp_path):
    path = make_robomimic_file(tmp_path / "lift.hdf5", demos=2)
    with h5py.File(path, "r+") as f:
        f["data/demo_1"].attrs["num_samples"] = 99
    with pytest.raises(DatasetError, match=r"demo 'demo_1': attrs\['num_samples'\] = 99 but 'actions' has 6 rows"):
        DemoFile(path).validate()
    path = make_robomimic_file(tmp_path / "lift2.hdf5", demos=2)
    with h5py.File(path, "r+") as f:
        del f["data/demo_0/obs/object"]
        f.create_dataset("data/demo_0/obs/object", data=_lowdim(3, 10))
    with pytest.raises(DatasetError, match=r"demo 'demo_0', key 'obs/object': 3 rows .* 5 actions"):
        DemoFile(path).validate()


def test_malformed_metadata_and_missing_groups(tmp_path):
    path = make_robocasa_file(tmp_path / "pnp.hdf5")
    with h5py.File(path, "r+") as f:
        f["data/demo_2"].attrs["ep_meta"] = "{'lang': not json"
    with DemoFile(path) as f:
        assert f.instruction("demo_1") == ROBOCASA_LANG
        with pytest.raises(DatasetError, match=r"pnp\.hdf5: demo_2\.attrs\['ep_meta'\] is not valid JSON"):
            f.instruction("demo_2")
    empty = tmp_path / "empty.hdf5"
    with h5py.File(empty, "w") as f:
        f.create_group("episodes")
    with pytest.raises(DatasetError, match="no 'data' group"):
        DemoFile(empty)
    with h5py.File(empty, "a") as f:
        f.create_group("data/mask")
    with pytest.raises(DatasetError, match="holds no demo groups"):
        DemoFile(empty)


def test_tampered_remembench_demo_fails_its_digest(ours, tmp_path):
    bad = tmp_path / "tampered.hdf5"
    shutil.copyfile(ours, bad)
    with h5py.File(bad, "r+") as f:
        f["data/demo_2/actions"][0, 0] += 1.0
    with pytest.raises(DatasetError, match=r"demo 'demo_2': its data does not match the digest"):
        DemoFile(bad).validate()


# ----------------------------------------------------------------------------- robomimic's own loader

def test_our_files_open_in_robomimics_sequence_dataset(ours):
    pytest.importorskip("robomimic")
    import torch

    torch.set_num_threads(1)
    import robomimic.utils.obs_utils as ObsUtils
    from robomimic.utils.dataset import SequenceDataset

    ObsUtils.initialize_obs_utils_with_obs_specs({"obs": {
        "low_dim": ["robot0_eef_pos", "robot0_gripper_qpos"],
        "rgb": ["robot0_agentview_center_image", "robot0_eye_in_hand_image"]}})
    obs_keys = ("robot0_eef_pos", "robot0_gripper_qpos", "robot0_agentview_center_image",
                "robot0_eye_in_hand_image")
    ds = SequenceDataset(hdf5_path=str(ours), obs_keys=obs_keys, dataset_keys=("actions",),
                         load_next_obs=False, frame_stack=1, seq_length=4, pad_frame_stack=True,
                         pad_seq_length=True, get_pad_mask=False, goal_mode=None, hdf5_cache_mode=None,
                         hdf5_use_swmr=True, hdf5_normalize_obs=False, filter_by_attribute=None)
    item = ds[0]
    ds.close_and_delete_hdf5_handle()  # h5py refuses a second, non-SWMR handle on the same file
    with DemoFile(ours) as f:
        assert len(ds) == sum(f.num_samples(d) for d in f.demo_keys)
        np.testing.assert_allclose(item["actions"], f.actions("demo_0")[:4])
        np.testing.assert_allclose(item["obs"]["robot0_eef_pos"][0], f.obs("demo_0", "robot0_eef_pos", 0))
        raw = item["obs"]["robot0_agentview_center_image"]
        np.testing.assert_array_equal(raw[0], f.obs("demo_0", "robot0_agentview_center_image", 0))
        # robomimic's own image processing (run by its trainer): CHW floats in [0, 1]
        img = ObsUtils.process_obs(raw, obs_key="robot0_agentview_center_image")
        assert img.shape == (4, 3, 8, 8)
        np.testing.assert_allclose(img[0], raw[0].transpose(2, 0, 1) / 255.0, atol=1e-6)

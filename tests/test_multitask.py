"""One policy trained on several demonstration files (data.extra_paths): one per task."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

import prism
from prism.config import ConfigError
from prism.data.multitask import MultiFileDataset
from prism.data.sampler import HistoryDataset
from prism.run_config import RunConfig
from prism.train import Trainer, train

sys.path.insert(0, str(Path(__file__).parent))
from _features_helpers import write_training_demos  # noqa: E402


def _config(tmp_path: Path, path: Path, extra: list[Path], **data) -> RunConfig:
    return RunConfig.from_dict({
        "name": "multi", "output_dir": str(tmp_path / "runs"),
        "model": {"policy": "prism", "d_model": 16, "n_layers": 3, "n_heads": 2, "head_hidden": 32,
                  "memory_steps": 4, "normalize_language": True},
        "data": {"path": str(path), "extra_paths": [str(p) for p in extra], "encoder_id": "patch4",
                 "chunk_size": 3, "text_dim": 32, "text_encoder": "hash", **data},
        "train": {"max_steps": 2, "batch_size": 4, "warmup_steps": 1, "checkpoint_every": 2, "progress": False,
                  "tensorboard": False, "device": "cpu"}})


def _history(path: Path) -> HistoryDataset:
    return HistoryDataset(path, encoder_id="patch4", memory_steps=4, chunk_size=3, text_dim=32, text_encoder="hash")


def test_one_policy_learns_every_file_and_may_be_evaluated_on_each_task(tmp_path):
    from prism.evaluate import Checkpoint, EvaluationError

    a = write_training_demos(tmp_path / "a.hdf5", (9, 7), task="TaskA")
    b = write_training_demos(tmp_path / "b.hdf5", (6, 8, 5), task="TaskB", action_offset=3.0, seed=1)
    policy_dir = train(_config(tmp_path, a, [b]))
    info = json.loads((policy_dir / "training_data.json").read_text())
    assert info["tasks"] == ["TaskA", "TaskB"] and info["datasets"] == [str(a), str(b)]
    assert info["camera_size"] == 8
    # normalisation over both files' steps (and instructions), as one file holding all of them
    one, two = _history(a), _history(b)
    pooled = np.concatenate([one.stat_arrays()["action"], two.stat_arrays()["action"]])
    policy = prism.load_policy(policy_dir)
    assert np.allclose(policy.normalizer.action_mean.numpy(), pooled.mean(0), atol=1e-5)
    tasks = np.concatenate([one.stat_arrays()["task"], two.stat_arrays()["task"]])
    assert len(tasks) == 5 and np.allclose(policy.normalizer.task_mean.numpy(), tasks.mean(0), atol=1e-5)
    ckpt = Checkpoint.load(policy_dir)
    ckpt.check_task("TaskA")
    ckpt.check_task("TaskB")
    with pytest.raises(EvaluationError, match=r"trained on \['TaskA', 'TaskB'\], not on 'TaskC'"):
        ckpt.check_task("TaskC")


def test_windows_run_through_the_files_in_order(tmp_path):
    a = write_training_demos(tmp_path / "a.hdf5", (9, 7), task="TaskA")
    b = write_training_demos(tmp_path / "b.hdf5", (6, 8, 5), task="TaskB", seed=1)
    one, two = _history(a), _history(b)
    both = MultiFileDataset([one, two], [a, b])
    assert len(both) == len(one) + len(two) == 16 + 19
    assert both.windows_per_file() == {str(a): 16, str(b): 19}
    assert both.window(0) == (str(a), "demo_0", 0)
    assert both.window(len(one)) == (str(b), "demo_0", 0)
    assert both.window(-1) == (str(b), *two.window(-1))
    with pytest.raises(IndexError):
        both.window(len(both))
    item = both[len(one) + 3]
    assert np.allclose(item["action"].numpy(), two[3]["action"].numpy())
    assert not np.allclose(both[0]["task"].numpy(), item["task"].numpy())  # the instruction tells them apart


def test_file_sampling_gives_every_file_the_largest_files_count_each_window_evenly_repeated(tmp_path):
    from collections import Counter

    a = write_training_demos(tmp_path / "a.hdf5", (9, 7), task="TaskA")
    b = write_training_demos(tmp_path / "b.hdf5", (6, 8, 5), task="TaskB", seed=1)
    one, two = _history(a), _history(b)                                     # 16 and 19 windows
    both = MultiFileDataset([one, two], [a, b], sampling="files")
    assert len(both) == 38 and both.samples_per_file() == {str(a): 19, str(b): 19}
    assert both.windows_per_file() == {str(a): 16, str(b): 19}
    drawn = Counter(both.window(i) for i in range(19))
    assert set(drawn) == {(str(a), *one.window(k)) for k in range(16)}     # every window of the smaller file
    assert sorted(drawn.values()) == [1] * 13 + [2] * 3                    # 3 of them twice, none more
    assert [both.window(19 + k) for k in range(19)] == [(str(b), *two.window(k)) for k in range(19)]
    assert both.window(-1) == (str(b), *two.window(-1))
    assert np.allclose(both[18]["action"].numpy(), one[15]["action"].numpy())  # sample -> window, items too
    with pytest.raises(IndexError):
        both[38]


def test_within_file_instruction_std_keeps_the_spread_inside_each_file(tmp_path):
    a = write_training_demos(tmp_path / "a.hdf5", (9, 7, 8, 6), task="TaskA",
                             instructions=("cook it for 5 seconds", "cook it for 9 seconds"))
    b = write_training_demos(tmp_path / "b.hdf5", (6, 8, 5), task="TaskB", seed=1,
                             instructions=("wash the apple", "wash the pear", "wash the lemon"))
    one, two = _history(a), _history(b)
    pooled = MultiFileDataset([one, two], [a, b]).stats["task"]
    within = MultiFileDataset([one, two], [a, b], instruction_std="within_file").stats["task"]
    ta, tb = one.stat_arrays()["task"].astype(np.float64), two.stat_arrays()["task"].astype(np.float64)
    by_hand = np.sqrt((((ta - ta.mean(0)) ** 2).sum(0) + ((tb - tb.mean(0)) ** 2).sum(0)) / (len(ta) + len(tb)))
    varies = by_hand > 1e-6
    assert varies.sum() > 4 and np.allclose(np.array(within["std"])[varies], by_hand[varies])
    assert np.allclose(np.array(within["std"])[~varies], 1.0)              # constant within files: left unscaled
    assert within["mean"] == pooled["mean"]
    # the differences between the two tasks no longer count: within-file std below the pooled one
    assert (np.array(within["std"])[varies] <= np.array(pooled["std"])[varies] + 1e-9).all()
    assert np.array(within["std"])[varies].sum() < 0.9 * np.array(pooled["std"])[varies].sum()
    alone = MultiFileDataset([one], [a], instruction_std="within_file").stats["task"]
    assert np.allclose(alone["std"], one.stats["task"]["std"])              # one file: its own statistics
    # through the run config, into the policy the trainer builds
    trainer = Trainer(_config(tmp_path, a, [b], file_sampling="files", instruction_std="within_file"))
    assert trainer.dataset.sampling == "files" and len(trainer.dataset) == 2 * len(one)
    assert np.allclose(trainer.policy.normalizer.task_std.numpy(), np.clip(within["std"], 1e-4, None), atol=1e-6)


def test_a_run_says_what_each_file_gives_and_which_multi_file_settings_do_nothing(tmp_path, capsys):
    a = write_training_demos(tmp_path / "a.hdf5", (9, 7), task="TaskA")
    b = write_training_demos(tmp_path / "b.hdf5", (6, 8, 5), task="TaskB", seed=1)   # 16 and 19 windows
    run_dir = train(_config(tmp_path, a, [b], file_sampling="files")).parent
    info = json.loads((run_dir / "run_info.json").read_text())
    assert info["windows_per_file"] == {str(a): 16, str(b): 19}
    assert info["samples_per_file"] == {str(a): 19, str(b): 19} and info["dataset_windows"] == 38
    out = capsys.readouterr().out
    assert "2 files, 38 samples per epoch (data.file_sampling=files): a.hdf5 19 from 16 windows; " \
           "b.hdf5 19 from 19 windows" in out and "note:" not in out
    # settings that weigh several files, on one file, or without standardised instructions: said, not refused
    lone = _config(tmp_path, a, [], file_sampling="files", instruction_std="within_file")
    notes = Trainer(lone)._data_notes()
    assert len(notes) == 2 and all("does nothing with one file" in n for n in notes)
    assert "data.file_sampling=files" in notes[0] and "data.instruction_std=within_file" in notes[1]
    raw = RunConfig.from_dict({**_config(tmp_path, a, [b], instruction_std="within_file").to_dict(),
                               "model": {"policy": "prism", "d_model": 16, "n_layers": 3, "n_heads": 2,
                                         "head_hidden": 32, "memory_steps": 4}})
    assert Trainer(raw)._data_notes()[-1].endswith("model.normalize_language is off (instructions are not standardised)")
    assert Trainer(_config(tmp_path, a, []))._data_notes() == []


def test_files_that_a_policy_cannot_read_alike_are_refused_before_training(tmp_path):
    a = write_training_demos(tmp_path / "a.hdf5", (9, 7), task="TaskA")
    wider = write_training_demos(tmp_path / "wider.hdf5", (9, 7), task="TaskB", gripper_dims=3)
    with pytest.raises(ConfigError, match=r"wider\.hdf5 has another observation layout.*state_dim: 5 in .*6 in"):
        Trainer(_config(tmp_path, a, [wider]))
    larger = write_training_demos(tmp_path / "larger.hdf5", (9, 7), image_size=16, task="TaskC")
    with pytest.raises(ConfigError, match="different camera sizes"):
        Trainer(_config(tmp_path, a, [larger]))
    with pytest.raises(FileNotFoundError, match=r"data.extra_paths\[1\] '.*missing.hdf5' does not exist"):
        Trainer(_config(tmp_path, a, [wider, tmp_path / "missing.hdf5"]))
    assert not (tmp_path / "runs").exists()


def test_a_file_that_names_no_task_lifts_the_task_restriction_but_keeps_the_camera_size(tmp_path):
    from prism.train import training_data_info

    a = write_training_demos(tmp_path / "a.hdf5", (9, 7), task="TaskA")
    foreign = write_training_demos(tmp_path / "foreign.hdf5", (6, 8))  # env_args without a task or camera size
    info = training_data_info(_config(tmp_path, a, [foreign]))
    assert info["tasks"] == [] and info["camera_size"] == 8
    assert training_data_info(_config(tmp_path, a, []))["tasks"] == ["TaskA"]


def test_extra_paths_are_checked_where_the_config_is_built():
    cfg = RunConfig.from_dict({"data": {"path": "a.hdf5"}}).with_overrides(["data.extra_paths=[b.hdf5, c.hdf5]"])
    assert cfg.data.extra_paths == ("b.hdf5", "c.hdf5")
    with pytest.raises(ConfigError, match=r"repeats \['a.hdf5'\]"):
        RunConfig.from_dict({"data": {"path": "a.hdf5", "extra_paths": ["b.hdf5", "a.hdf5"]}})
    with pytest.raises(ConfigError, match="data.path is empty"):
        RunConfig.from_dict({"data": {"extra_paths": ["b.hdf5"]}})
    with pytest.raises(ConfigError, match="data.file_sampling must be 'windows' or 'files', got 'task'"):
        RunConfig.from_dict({"data": {"path": "a.hdf5", "file_sampling": "task"}})
    with pytest.raises(ConfigError, match="data.instruction_std must be 'pooled' or 'within_file'"):
        RunConfig.from_dict({"data": {"path": "a.hdf5", "instruction_std": "per_task"}})


def test_demonstration_counts_and_held_out_demos_apply_to_each_file(tmp_path):
    a = write_training_demos(tmp_path / "a.hdf5", (9, 7, 8, 6), task="TaskA")
    b = write_training_demos(tmp_path / "b.hdf5", (6, 8, 5), task="TaskB", seed=1)
    trainer = Trainer(_config(tmp_path, a, [b], max_demos=3, val_demos=1))
    # the first 3 demos of each file, the middle one of them held out (held_out_demos spreads them)
    assert [d.demo_keys for d in trainer.dataset.datasets] == [["demo_0", "demo_2"], ["demo_0", "demo_2"]]
    assert [d.demo_keys for d in trainer.val_dataset.datasets] == [["demo_1"], ["demo_1"]]
    assert trainer.val_demos == [f"{a}:demo_1", f"{b}:demo_1"]
    assert trainer.training_data["demos"] == 3 and trainer.training_data["validation_demos"] == trainer.val_demos
    with pytest.raises(ConfigError, match=r"data.max_demos=4 but .*b\.hdf5 holds 3"):
        Trainer(_config(tmp_path, a, [b], max_demos=4))
    with pytest.raises(FileNotFoundError, match=r"data.extra_paths\[0\] '.*gone.hdf5' does not exist"):
        Trainer(_config(tmp_path, a, [tmp_path / "gone.hdf5"], val_demos=1))   # before any demo is chosen

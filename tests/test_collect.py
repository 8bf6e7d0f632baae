"""Demonstration collection: file layout, seeds, resume, kill -9 safety, errors, CLI.

Most tests use the fake env/expert of tests/_collect_helpers.py (microseconds per step); one
test collects real ReMemBench lite episodes once tasks are registered.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from _collect_helpers import FAKE_FACTORIES
from prism.data.hdf5 import DemoFile
from remembench.collect import (CollectConfig, CollectionError, add_arguments, collect, episode_seed,
                                run)

TESTS_DIR = Path(__file__).parent
REPO_SRC = TESTS_DIR.parent / "src"


def _real_tasks() -> list[str]:
    try:
        import remembench

        return list(remembench.available_tasks())
    except (ImportError, AttributeError):
        return []


def fake_collect(out, episodes, **kw):
    kw.setdefault("workers", 1)
    kw.setdefault("seed", 3)
    kw.setdefault("camera_size", 8)
    kw.setdefault("progress", False)
    return collect("Fake", episodes, out, **{**FAKE_FACTORIES, **kw})


def demo_actions(path) -> list[np.ndarray]:
    with DemoFile(path) as f:
        return [f.actions(d) for d in f.demo_keys]


def subprocess_env(step_delay: float = 0.0) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(TESTS_DIR), str(REPO_SRC), env.get("PYTHONPATH", "")])
    env["FAKE_ENV_STEP_DELAY"] = str(step_delay)
    return env


def cli_command(out: Path, episodes: int, workers: int) -> list[str]:
    return [sys.executable, "-m", "remembench.collect", "Fake", "--episodes", str(episodes),
            "--out", str(out), "--workers", str(workers), "--seed", "3", "--camera-size", "8",
            "--quiet", "--env-factory", FAKE_FACTORIES["env_factory"],
            "--expert-factory", FAKE_FACTORIES["expert_factory"]]


# ----------------------------------------------------------------------------- layout and seeds

def test_collected_file_has_robomimic_layout_with_robocasa_keys(tmp_path):
    out = fake_collect(tmp_path / "demos.hdf5", 6)
    with h5py.File(out, "r") as f:
        data = f["data"]
        env_args = json.loads(data.attrs["env_args"])
        assert env_args["env_name"] == "remembench/Fake-lite-v0" and "env_kwargs" in env_args
        assert sorted(data) == [f"demo_{i}" for i in range(6)]
        total = 0
        attempts = []
        for i in range(6):
            demo = data[f"demo_{i}"]
            n = int(demo.attrs["num_samples"])
            total += n
            assert demo["actions"].shape == (n, 11) and demo["actions"].dtype == np.float32
            assert demo["states"].shape[0] == n and demo["states"].dtype == np.float64
            obs = demo["obs"]
            assert sorted(obs) == ["robot0_agentview_center_image", "robot0_eef_pos",
                                   "robot0_eye_in_hand_image", "robot0_gripper_qpos"]
            assert "instruction" not in obs
            img = obs["robot0_agentview_center_image"]
            assert img.shape == (n, 8, 8, 3) and img.dtype == np.uint8
            assert obs["robot0_eef_pos"].shape == (n, 3)
            assert demo.attrs["model_file"].startswith("<mujoco")
            meta = json.loads(demo.attrs["ep_meta"])
            assert meta["lang"] == meta["instruction"] == f"press the button {meta['target_presses']} times"
            assert meta["episode_index"] == i and meta["memory_variable"] == "presses_remaining"
            assert meta["seed"] == episode_seed(3, i, meta["attempt"])
            assert meta["success"] is True and meta["solvable"] is True
            attempts.append(meta["attempt"])
            # the expert presses once per remembered count: the recorded actions carry it
            assert int((demo["actions"][:, 10] > 0.5).sum()) == meta["target_presses"]
        assert data.attrs["total"] == total
        assert max(attempts) > 0, "some seeds are unsolvable in the fake env; they must be skipped"
    assert not (tmp_path / "demos.hdf5.parts").exists(), "parts are removed after the merge"
    DemoFile(out).validate()


def test_obs_rows_are_the_observation_before_each_action(tmp_path):
    """obs[t] is what the expert saw when choosing actions[t] (robomimic's convention)."""
    out = fake_collect(tmp_path / "d.hdf5", 2, seed=11)
    with DemoFile(out) as f:
        for demo in f.demo_keys:
            presses = np.cumsum(f.actions(demo)[:, 10] > 0.5)
            qpos = f.obs(demo, "robot0_gripper_qpos")[:, 0]
            np.testing.assert_allclose(qpos[1:], 0.01 * presses[:-1], atol=1e-6)
            assert qpos[0] == 0.0


def test_episode_seeds_are_deterministic_and_distinct():
    seeds = {episode_seed(0, i, a) for i in range(200) for a in range(5)}
    assert len(seeds) == 1000
    assert episode_seed(7, 3, 1) == episode_seed(7, 3, 1)
    assert episode_seed(7, 3, 1) != episode_seed(8, 3, 1)
    assert all(2**31 <= s < 2**32 for s in seeds), "disjoint from evaluation seeds (< 2**31)"


def test_no_render_stores_only_low_dim_keys(tmp_path):
    out = fake_collect(tmp_path / "d.hdf5", 2, render=False)
    with DemoFile(out) as f:
        assert f.obs_keys == ["robot0_eef_pos", "robot0_gripper_qpos"]


def test_two_worker_processes_give_the_same_file_content(tmp_path):
    one = fake_collect(tmp_path / "one.hdf5", 5, workers=1)
    two = fake_collect(tmp_path / "two.hdf5", 5, workers=2)
    with DemoFile(one) as a, DemoFile(two) as b:
        assert a.content_hash() == b.content_hash()
        for d in a.demo_keys:
            np.testing.assert_array_equal(a.obs(d, "robot0_agentview_center_image"),
                                          b.obs(d, "robot0_agentview_center_image"))


def test_perturbed_collection_records_labels_and_what_was_executed(tmp_path):
    """DART-style: the env steps with the expert's action plus smooth noise on the arm's translation;
    ``actions`` stay the expert's, ``executed_actions`` replay the recorded states."""
    plain = fake_collect(tmp_path / "plain.hdf5", 2, seed=5)
    out = fake_collect(tmp_path / "pert.hdf5", 2, seed=5, perturb=0.3, perturb_steps=5)
    with h5py.File(plain, "r") as f:
        assert "executed_actions" not in f["data/demo_0"]
    with h5py.File(out, "r") as f:
        for d in f["data"]:
            g = f["data"][d]
            labels, executed, states = g["actions"][()], g["executed_actions"][()], g["states"][()]
            meta = json.loads(g.attrs["ep_meta"])
            assert meta["perturb"] == 0.3 and meta["perturb_steps"] == 5
            diff = executed - labels
            assert np.abs(diff[:, 3:]).max() == 0.0, "only the arm's translation is perturbed"
            assert np.abs(diff[:, :3]).max() > 0.01
            # smooth, not white: consecutive perturbations are strongly correlated (rho = exp(-1/5))
            moving = np.abs(labels[:, :3]).max(1) >= 0.999  # full-speed steps: the noise is unscaled
            noise = np.where(moving[:, None], diff[:, :3], np.nan)
            a, b = noise[:-1].ravel(), noise[1:].ravel()
            ok = np.isfinite(a) & np.isfinite(b)
            if ok.sum() > 10:
                assert np.corrcoef(a[ok], b[ok])[0, 1] > 0.5
            # the fake env integrates pos += 0.05 * executed action: states follow the executed actions
            np.testing.assert_allclose(states[1:, 2:5], states[:-1, 2:5] + 0.05 * executed[:-1, :3], atol=1e-5)
    DemoFile(out).validate()
    with pytest.raises(CollectionError, match=r"perturb: 0.3 there vs 0.0 now"):
        fake_collect(out, 2, seed=5)
    again = fake_collect(tmp_path / "again.hdf5", 2, seed=5, perturb=0.3, perturb_steps=5)
    with DemoFile(out) as a, DemoFile(again) as b:
        assert a.content_hash() == b.content_hash(), "the perturbation is seeded by the episode seed"


def test_driven_collection_labels_every_step_with_the_expert_and_hands_over_at_k(tmp_path):
    """DAgger-style: the driver executes the first K steps (K per episode seed, within the handover
    range of the horizon), the expert's actions are the labels throughout and are executed from K on."""
    kw = dict(seed=4, driver="_collect_helpers:make_fake_driver", driver_args="0.3", handover=(0.1, 0.3))
    out = fake_collect(tmp_path / "dagger.hdf5", 3, **kw)
    cfg = CollectConfig(task="Fake", episodes=3, out=tmp_path / "x.hdf5", **FAKE_FACTORIES, **kw)
    from remembench.collect import EpisodeRunner

    runner = EpisodeRunner(cfg)
    finished_by_expert = 0
    try:
        with h5py.File(out, "r") as f:
            for d in f["data"]:
                g = f["data"][d]
                labels, executed, states = g["actions"][()], g["executed_actions"][()], g["states"][()]
                meta = json.loads(g.attrs["ep_meta"])
                k = meta["handover_step"]
                assert k == runner.handover_step(meta["seed"]), "K is a function of the episode seed"
                assert 4 <= k <= 12, "within handover x horizon (40 steps)"
                assert meta["driver"] == kw["driver"] and meta["driver_args"] == "0.3"
                finished_by_expert += k < len(labels)
                k = min(k, len(labels))
                # the driver's actions were executed before K (its +0.3 drift), the expert's after
                np.testing.assert_allclose(executed[:k, 0], 0.3)
                assert not np.allclose(labels[:k, 0], 0.3), "labels stay the expert's while the driver acts"
                np.testing.assert_array_equal(executed[k:], labels[k:])
                np.testing.assert_allclose(states[1:, 2:5], states[:-1, 2:5] + 0.05 * executed[:-1, :3], atol=1e-5)
    finally:
        runner.close()
    assert finished_by_expert >= 1, "with these seeds the expert takes over and finishes some episodes"
    DemoFile(out).validate()
    assert len({runner.handover_step(s) for s in range(2**31, 2**31 + 50)}) > 3, "K varies with the seed"
    # resume refuses another driver (its args name the policy, so another policy is another collection)
    with pytest.raises(CollectionError, match=r"driver_args: '0.3' there vs '0.2' now"):
        fake_collect(out, 3, **{**kw, "driver_args": "0.2"})
    with pytest.raises(CollectionError, match=r"driver: '_collect_helpers:make_fake_driver' there vs None now"):
        fake_collect(out, 3, seed=4)
    assert fake_collect(out, 3, **kw) == out  # the same settings: finished, nothing to do


def test_driver_settings_are_checked(tmp_path):
    base = dict(task="Fake", episodes=1, out=tmp_path / "d.hdf5")
    with pytest.raises(CollectionError, match="only apply with a driver"):
        CollectConfig(**base, handover=(0.1, 0.2))
    for bad in ((0.5, 0.2), (-0.1, 0.5), (0.1, 1.5), (0.1,), "early"):
        with pytest.raises(CollectionError, match="handover"):
            CollectConfig(**base, driver="m:f", handover=bad)
    with pytest.raises(CollectionError, match="driver must be 'module:function'"):
        CollectConfig(**base, driver="nocolon")
    assert CollectConfig(**base, driver="m:f").handover == (0.2, 0.8), "the default handover range"
    with pytest.raises(CollectionError, match="the driver returned an action of shape"):
        fake_collect(tmp_path / "nan.hdf5", 1, driver="_collect_helpers:make_nan_driver")


def test_replan_hands_over_to_a_re_planned_expert_at_k(tmp_path):
    """--replan: the expert's replan() runs once, at the handover step; the labels from K on come from the
    re-planned expert, the ones before K from the plan that ran beside the driver."""
    from _collect_helpers import REPLAN_MARK

    kw = dict(seed=4, driver="_collect_helpers:make_fake_driver", driver_args="0.3", handover=(0.1, 0.3),
              replan=True, expert_factory="_collect_helpers:make_replanning_expert")
    out = fake_collect(tmp_path / "replan.hdf5", 3, **kw)
    taken_over = 0
    with h5py.File(out, "r") as f:
        for d in f["data"]:
            g = f["data"][d]
            labels, executed = g["actions"][()], g["executed_actions"][()]
            meta = json.loads(g.attrs["ep_meta"])
            k = meta["handover_step"]
            assert meta["replan"] is True
            taken_over += k < len(labels)
            np.testing.assert_array_equal(labels[:k, 9], 0.0)
            np.testing.assert_array_equal(labels[k:, 9], REPLAN_MARK)
            np.testing.assert_array_equal(executed[k:], labels[k:])
    assert taken_over >= 1, "with these seeds the expert takes over some episodes"
    with pytest.raises(CollectionError, match=r"replan: True there vs False now"):
        fake_collect(out, 3, **{**kw, "replan": False})
    # an expert without replan() is refused before any episode is kept, with what to do
    with pytest.raises(CollectionError, match="cannot re-plan from the scene; collect without --replan"):
        fake_collect(tmp_path / "plain.hdf5", 1, **{**kw, "expert_factory": "_collect_helpers:make_fake_expert"})
    base = dict(task="Fake", episodes=1, out=tmp_path / "d.hdf5")
    with pytest.raises(CollectionError, match="only apply with a driver"):
        CollectConfig(**base, replan=True)
    with pytest.raises(CollectionError, match="replan must be True or False"):
        CollectConfig(**base, driver="m:f", replan="yes")


# ----------------------------------------------------------------------------- resume

def test_rerun_is_a_noop_and_a_larger_n_extends_the_file(tmp_path):
    out = tmp_path / "d.hdf5"
    fake_collect(out, 3)
    first = demo_actions(out)
    mtime = out.stat().st_mtime_ns
    fake_collect(out, 3)
    assert out.stat().st_mtime_ns == mtime, "a complete file is left untouched"
    fake_collect(out, 5)
    extended = demo_actions(out)
    assert len(extended) == 5
    for a, b in zip(first, extended):
        np.testing.assert_array_equal(a, b)
    reference = demo_actions(fake_collect(tmp_path / "ref.hdf5", 5))
    for a, b in zip(reference, extended):
        np.testing.assert_array_equal(a, b)


def test_resume_refuses_other_settings_and_smaller_n(tmp_path):
    out = tmp_path / "d.hdf5"
    fake_collect(out, 3, seed=3)
    with pytest.raises(CollectionError, match=r"seed: 3 there vs 4 now"):
        fake_collect(out, 3, seed=4)
    with pytest.raises(CollectionError, match=r"already holds 3 episodes"):
        fake_collect(out, 2)


def test_refuses_to_overwrite_a_foreign_file(tmp_path):
    out = tmp_path / "theirs.hdf5"
    with h5py.File(out, "w") as f:
        f.create_group("data/demo_0").create_dataset("actions", data=np.zeros((2, 7)))
    with pytest.raises(CollectionError, match="not written by `remembench collect`"):
        fake_collect(out, 2)


def test_a_damaged_output_file_is_reported_not_overwritten(tmp_path):
    out = tmp_path / "d.hdf5"
    out.write_bytes(b"\x89HDF\r\n\x1a\n" + b"\0" * 100)
    with pytest.raises(CollectionError, match=r"d\.hdf5 is not a readable demonstration file .* move it away"):
        fake_collect(out, 2)
    assert out.read_bytes().startswith(b"\x89HDF")


def test_interrupted_merge_keeps_the_previous_file_and_resumes(tmp_path, monkeypatch):
    out = tmp_path / "d.hdf5"
    fake_collect(out, 3)
    before = DemoFile(out).content_hash()
    calls = {"n": 0}
    real_copy = h5py.Group.copy

    def failing_copy(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 4:
            raise KeyboardInterrupt("simulated interruption in the middle of the merge")
        return real_copy(self, *args, **kwargs)

    monkeypatch.setattr(h5py.Group, "copy", failing_copy)
    with pytest.raises(KeyboardInterrupt):
        fake_collect(out, 5)
    monkeypatch.setattr(h5py.Group, "copy", real_copy)
    assert DemoFile(out).content_hash() == before, "the old file is intact"
    assert not [p for p in tmp_path.iterdir() if ".tmp-" in p.name], "no temporary file is left"
    assert sorted(p.name for p in (tmp_path / "d.hdf5.parts").iterdir()) == [
        "episode_000003.hdf5", "episode_000004.hdf5"]
    fake_collect(out, 5)
    assert len(demo_actions(out)) == 5


def test_stale_temporaries_and_a_corrupt_part_are_cleaned_up(tmp_path, capsys):
    out = tmp_path / "d.hdf5"
    parts = tmp_path / "d.hdf5.parts"
    parts.mkdir()
    (tmp_path / ".d.hdf5.tmp-999999").write_bytes(b"half a merge")
    (parts / ".episode_000001.hdf5.tmp-999999").write_bytes(b"half an episode")
    (parts / "episode_000000.hdf5").write_bytes(b"\x89HDF\r\n\x1a\n" + b"\0" * 50)  # damaged
    fake_collect(out, 3)
    assert "removing unreadable part" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == [".d.hdf5.lock", "d.hdf5"]
    reference = demo_actions(fake_collect(tmp_path / "ref.hdf5", 3))
    for a, b in zip(reference, demo_actions(out)):
        np.testing.assert_array_equal(a, b)


def test_a_second_collection_on_the_same_file_is_refused(tmp_path):
    import fcntl

    out = tmp_path / "d.hdf5"
    with open(tmp_path / ".d.hdf5.lock", "a+") as fh:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
        with pytest.raises(CollectionError, match="another collection is writing"):
            fake_collect(out, 2)


def test_a_finished_file_is_shared_but_an_unfinished_one_is_not(tmp_path):
    """Two experiments reusing one data folder may check a finished file at the same moment; a file
    that still needs episodes is written by one collection only."""
    import fcntl

    out = fake_collect(tmp_path / "d.hdf5", 2)
    before = DemoFile(out).content_hash()
    with open(tmp_path / ".d.hdf5.lock", "a+") as fh:
        fcntl.flock(fh.fileno(), fcntl.LOCK_SH)  # another run is reading the finished file
        assert fake_collect(out, 2) == out
        assert DemoFile(out).content_hash() == before
        with pytest.raises(CollectionError, match="another collection is writing"):
            fake_collect(out, 3)
    with open(tmp_path / ".d.hdf5.lock", "a+") as fh:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX)  # a writer shuts readers out too
        with pytest.raises(CollectionError, match="another collection is writing"):
            fake_collect(out, 2)
    assert len(demo_actions(fake_collect(out, 3))) == 3


def _children_of(pid: int) -> set[int]:
    kids: set[int] = set()
    for task in Path(f"/proc/{pid}/task").iterdir():
        with open(task / "children") as fh:
            kids.update(int(x) for x in fh.read().split())
    return kids


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="needs Linux /proc")
def test_kill_9_during_collection_then_resume_gives_exactly_n(tmp_path):
    out = tmp_path / "demos.hdf5"
    parts = tmp_path / "demos.hdf5.parts"
    n = 12
    proc = subprocess.Popen(cli_command(out, n, workers=2), env=subprocess_env(step_delay=0.03),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline:
        done = list(parts.glob("episode_*.hdf5")) if parts.exists() else []
        if len(done) >= 3 or proc.poll() is not None:
            break
        time.sleep(0.05)
    assert proc.poll() is None, f"collection ended before it could be killed: {proc.communicate()}"
    workers = _children_of(proc.pid)
    assert len(workers) == 2
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10)
    proc.stdout.close()
    proc.stderr.close()
    deadline = time.monotonic() + 20
    while any(_alive(w) for w in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(_alive(w) for w in workers), "workers die with the killed collection"

    finished = sorted(parts.glob("episode_*.hdf5"))
    assert 3 <= len(finished) < n
    for p in finished:  # every finished episode is a readable robomimic file
        with DemoFile(p) as f:
            f.validate()
            assert f.num_samples("demo_0") > 0
    assert not out.exists()

    resumed = subprocess.run(cli_command(out, n, workers=2), env=subprocess_env(),
                             capture_output=True, text=True, timeout=120)
    assert resumed.returncode == 0, resumed.stderr
    reference = fake_collect(tmp_path / "uninterrupted.hdf5", n)
    with DemoFile(out) as got, DemoFile(reference) as want:
        got.validate()
        assert got.demo_keys == [f"demo_{i}" for i in range(n)]
        assert [got.ep_meta(d)["episode_index"] for d in got.demo_keys] == list(range(n))
        assert got.content_hash() == want.content_hash()
    assert not parts.exists()


# ----------------------------------------------------------------------------- errors and CLI

def test_config_errors_name_the_field():
    base = dict(task="Fake", episodes=2, out=Path("x.hdf5"))
    for field, value in [("episodes", 0), ("workers", 0), ("seed", -1), ("camera_size", 2),
                         ("horizon", 0), ("compression", "zstd"), ("env_factory", "no_colon"),
                         ("perturb", -0.1), ("perturb", 2.0), ("perturb_steps", 0.5)]:
        with pytest.raises(CollectionError, match=field):
            CollectConfig(**{**base, field: value})
    with pytest.raises(CollectionError, match=r"\.hdf5"):
        CollectConfig(**{**base, "out": Path("x.txt")})


@pytest.mark.skipif(not _real_tasks(), reason="no ReMemBench tasks are registered yet")
def test_unknown_task_lists_the_available_ones(tmp_path):
    with pytest.raises(CollectionError, match=f"unknown task 'NoSuchTask'; available: .*{_real_tasks()[0]}"):
        collect("NoSuchTask", 1, tmp_path / "d.hdf5", progress=False)
    assert not list(tmp_path.iterdir()), "nothing is written for a bad task name"


def test_expert_that_never_succeeds_gives_up_with_a_clear_error(tmp_path):
    with pytest.raises(CollectionError, match=r"failed on 3 consecutive seeds for episode 0"):
        fake_collect(tmp_path / "d.hdf5", 2, max_attempts=3,
                     expert_factory="_collect_helpers:make_lazy_expert")


def test_expert_action_of_the_wrong_shape_is_named(tmp_path):
    with pytest.raises(CollectionError, match=r"action of shape \(7,\); the Fake env expects \(11,\)"):
        fake_collect(tmp_path / "d.hdf5", 1, expert_factory="_collect_helpers:make_short_action_expert")


def test_episodes_with_different_observation_shapes_are_not_merged(tmp_path, monkeypatch):
    out = tmp_path / "d.hdf5"
    kw = dict(env_factory="_collect_helpers:make_growing_camera_env")
    monkeypatch.setenv("FAKE_ENV_CAMERA", "8")
    fake_collect(out, 2, **kw)
    monkeypatch.setenv("FAKE_ENV_CAMERA", "12")  # the env changed between runs
    with pytest.raises(CollectionError, match=r"episode 2 .* key 'obs/robot0_agentview_center_image'"):
        fake_collect(out, 3, **kw)
    with DemoFile(out) as f:
        assert len(f.demo_keys) == 2, "the consistent file is kept"


def test_worker_failure_is_reported_with_its_cause(tmp_path):
    with pytest.raises(CollectionError, match="simulated env construction failure"):
        fake_collect(tmp_path / "d.hdf5", 4, workers=2, env_factory="_collect_helpers:make_broken_env")


def test_cli_collects_and_reports_errors(tmp_path, capsys):
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    out = tmp_path / "cli.hdf5"
    args = parser.parse_args(["Fake", "--episodes", "2", "--out", str(out), "--camera-size", "8",
                              "--env-factory", FAKE_FACTORIES["env_factory"],
                              "--expert-factory", FAKE_FACTORIES["expert_factory"]])
    assert run(args) == 0
    assert "2 demos of Fake-lite" in capsys.readouterr().out
    with DemoFile(out) as f:
        assert len(f.demo_keys) == 2
    bad = parser.parse_args(["Fake", "--episodes", "0", "--out", str(out)])
    assert run(bad) == 2
    assert "episodes must be an integer >= 1" in capsys.readouterr().err


# ----------------------------------------------------------------------------- real tasks


@pytest.mark.skipif(not _real_tasks(), reason="no ReMemBench tasks are registered yet")
def test_collects_two_real_lite_episodes(tmp_path):
    import remembench

    task = _real_tasks()[0]
    out = collect(task, 2, tmp_path / "real.hdf5", workers=1, seed=0, camera_size=64, progress=False)
    with DemoFile(out) as f:
        f.validate()
        assert f.format == "remembench" and len(f.demo_keys) == 2
        assert {"robot0_agentview_center_image", "robot0_eye_in_hand_image"} <= set(f.obs_keys)
        assert set(remembench.PROPRIO_KEYS) <= set(f.obs_keys)
        for d in f.demo_keys:
            assert f.actions(d).shape[1] == 11
            assert f.instruction(d) and f.ep_meta(d)["memory_variable"]
            assert f.obs(d, "robot0_agentview_center_image", 0).shape == (64, 64, 3)


@pytest.mark.slow
@pytest.mark.parametrize("task", _real_tasks() or ["<none registered>"])
def test_collects_real_lite_episodes_of_every_task_with_two_workers(task, tmp_path):
    if task == "<none registered>":
        pytest.skip("no ReMemBench tasks are registered yet")
    out = collect(task, 3, tmp_path / f"{task}.hdf5", workers=2, seed=1, camera_size=64, progress=False)
    with DemoFile(out) as f:
        f.validate()
        assert len(f.demo_keys) == 3
        assert all(f.ep_meta(d)["success"] and f.instruction(d) for d in f.demo_keys)


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="needs Linux /proc")
def test_repeated_kill_9_at_random_moments_still_ends_with_the_uninterrupted_file(tmp_path):
    """Kills land anywhere: start-up, mid-episode, part writes, the merge."""
    out = tmp_path / "demos.hdf5"
    n = 8
    rng = np.random.default_rng(0)
    for _ in range(12):
        proc = subprocess.Popen(cli_command(out, n, workers=2), env=subprocess_env(step_delay=0.01),
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(float(rng.uniform(0.2, 2.5)))
        if proc.poll() is not None:
            break
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    final = subprocess.run(cli_command(out, n, workers=2), env=subprocess_env(), capture_output=True,
                           text=True, timeout=120)
    assert final.returncode == 0, final.stderr
    reference = fake_collect(tmp_path / "uninterrupted.hdf5", n)
    with DemoFile(out) as got, DemoFile(reference) as want:
        got.validate()
        assert got.content_hash() == want.content_hash()

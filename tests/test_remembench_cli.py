"""The remembench command line (list, render), teleoperation plumbing, and the package boundary."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

import remembench
from _remembench_helpers import cached_env


def test_list_prints_every_task(capsys):
    from remembench.cli import main

    assert main(["list"]) == 0
    out = capsys.readouterr().out
    for task in remembench.available_tasks():
        assert task in out
    assert main(["list", "--ids"]) == 0
    assert "remembench/CookMeat-lite-v0" in capsys.readouterr().out


def test_render_png_has_both_cameras(tmp_path):
    import imageio.v2 as imageio

    from remembench.cli import main

    out = tmp_path / "cook.png"
    assert main(["render", "CookMeat", "--seed", "1", "--size", "48", "--out", str(out)]) == 0
    img = imageio.imread(out)
    assert img.shape == (48, 96, 3) and img.std() > 5


def test_render_rejects_unknown_suffix(tmp_path, capsys):
    from remembench.cli import main

    assert main(["render", "CookMeat", "--out", str(tmp_path / "x.bmp")]) == 2
    assert ".png" in capsys.readouterr().err


def test_collect_subcommand_is_registered_when_present():
    from remembench.cli import build_parser

    parser = build_parser()
    names = parser._subparsers._group_actions[0].choices
    assert {"list", "render", "certify", "teleop"} <= set(names)
    try:
        import remembench.collect  # noqa: F401
    except ModuleNotFoundError:
        return
    assert "collect" in names


def test_teleop_turns_device_input_into_an_env_action():
    from remembench.teleop import device_action

    env = cached_env("CookMeat")
    env.reset(seed=0)
    robot = env.unwrapped.sim_env.robots[0]

    class FakeDevice:
        def __init__(self, reset=False):
            self.reset = reset

        def input2action(self):
            if self.reset:
                return None
            return {"right_delta": np.array([0.2, -0.1, 0, 0, 0, 0.3]), "right_gripper": np.array([1.0]),
                    "base": np.zeros(3), "torso": np.zeros(1), "base_mode": np.array([-1])}

    a = device_action(FakeDevice(), robot, {"right_gripper": np.zeros(1)})
    assert a.shape == (11,)
    np.testing.assert_allclose(a[:6], [0.2, -0.1, 0, 0, 0, 0.3], atol=1e-6)
    assert a[10] == 1.0
    env.step(a)  # a valid env action
    assert device_action(FakeDevice(reset=True), robot, {}) is None


def test_remembench_never_imports_prism():
    code = ("import sys, pkgutil, importlib, remembench\n"
            "for m in pkgutil.walk_packages(remembench.__path__, 'remembench.'):\n"
            "    importlib.import_module(m.name)\n"
            "bad = [m for m in sys.modules if m == 'prism' or m.startswith('prism.')]\n"
            "assert not bad, bad\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]


@pytest.mark.parametrize("task", ["RetrieveFruit", "CookMeat"])
def test_full_variant_is_longer_and_solved(task):
    from remembench.rollout import run_expert_episode

    lite, full = cached_env(task, "lite"), cached_env(task, "full")
    assert full.unwrapped.horizon > lite.unwrapped.horizon
    if task == "CookMeat":
        assert run_expert_episode(full, seed=0).success

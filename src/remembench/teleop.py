"""``remembench teleop TASK``: drive a task with robosuite's keyboard or SpaceMouse for human demonstrations.

The two policy cameras are shown side by side in an OpenCV window; the instruction is printed.
Each finished episode (success, horizon, or the device's reset key) can be saved as a one-demo
robomimic-layout HDF5 file in --out-dir (the layout `remembench collect` writes), so human and
scripted demonstrations load the same way. Needs a display (the keyboard device listens through
pynput) and, for the SpaceMouse, the `hidapi` package.
"""

from __future__ import annotations

import argparse
from copy import deepcopy
from pathlib import Path

import numpy as np


def _device(kind: str, sim_env, pos: float, rot: float):
    try:
        if kind == "keyboard":
            from robosuite.devices import Keyboard

            return Keyboard(env=sim_env, pos_sensitivity=pos, rot_sensitivity=rot)
        from robosuite.devices import SpaceMouse

        return SpaceMouse(env=sim_env, pos_sensitivity=pos, rot_sensitivity=rot)
    except ImportError as e:
        need = "pynput and a display (DISPLAY set)" if kind == "keyboard" else "`pip install hidapi` and a SpaceMouse"
        raise ValueError(f"the {kind} device could not start ({e}); it needs {need}") from e


def device_action(device, robot, prev_gripper: dict) -> np.ndarray | None:
    """One 11-dim env action from the device's input (None when the device asks for a reset)."""
    inp = device.input2action()
    if inp is None:
        return None
    action = deepcopy(inp)
    for arm in robot.arms:
        action[arm] = inp[f"{arm}_delta"]
    for key in prev_gripper:
        if key in action:
            prev_gripper[key] = action[key]
    return np.asarray(robot.create_action_vector(action), dtype=np.float32)


def teleoperate(task: str, variant: str, device_kind: str, seed: int, episodes: int, out_dir: Path | None,
                camera_size: int, pos_sensitivity: float, rot_sensitivity: float) -> int:
    import cv2

    from remembench.registry import make
    from remembench.render import side_by_side

    env = make(task, variant, camera_size=camera_size)
    sim_env = env.unwrapped.sim_env
    device = _device(device_kind, sim_env, pos_sensitivity, rot_sensitivity)
    robot = sim_env.robots[0]
    saved = 0
    for ep in range(episodes):
        obs, info = env.reset(seed=seed + ep)
        print(f"[episode {ep}] {obs['instruction']}")
        device.start_control()
        prev_gripper = {f"{a}_gripper": np.zeros(robot.gripper[a].dof) for a in robot.arms}
        actions, states, frames = [], [], {k: [] for k in obs if k != "instruction"}
        while True:
            cv2.imshow("remembench teleop (agent view | eye in hand)",
                       cv2.cvtColor(side_by_side(obs), cv2.COLOR_RGB2BGR))
            cv2.waitKey(1)
            a = device_action(device, robot, prev_gripper)
            if a is None:
                break
            states.append(env.unwrapped.get_state())
            for k in frames:
                frames[k].append(obs[k])
            obs, _, term, trunc, info = env.step(a)
            actions.append(a)
            if term or trunc:
                break
        print(f"[episode {ep}] success={info['success']} after {len(actions)} steps")
        if out_dir is not None and actions:
            from remembench.hdf5_writer import EpisodeRecord, write_episode_file

            rec = EpisodeRecord(actions=np.stack(actions), states=np.stack(states),
                                obs={k: np.stack(v) for k, v in frames.items()},
                                model_file=env.unwrapped.model_xml(),
                                ep_meta={**env.unwrapped.ep_meta(), "source": "teleop", "success": info["success"]})
            path = write_episode_file(Path(out_dir) / f"{task}-{variant}-teleop-{seed + ep}.hdf5", rec,
                                      env.unwrapped.env_args(), {"source": "teleop", "device": device_kind})
            saved += 1
            print(f"saved {path}")
    cv2.destroyAllWindows()
    env.close()
    return saved


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("task")
    parser.add_argument("--variant", default="lite", choices=["lite", "full"])
    parser.add_argument("--device", default="keyboard", choices=["keyboard", "spacemouse"])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--episodes", type=int, default=1)
    parser.add_argument("--out-dir", type=Path, default=None, help="save each episode as a robomimic HDF5 file here")
    parser.add_argument("--size", type=int, default=256, help="camera resolution of the preview and the saved frames")
    parser.add_argument("--pos-sensitivity", type=float, default=1.0)
    parser.add_argument("--rot-sensitivity", type=float, default=1.0)


def run(args) -> int:
    teleoperate(args.task, args.variant, args.device, args.seed, args.episodes, args.out_dir, args.size,
                args.pos_sensitivity, args.rot_sensitivity)
    return 0

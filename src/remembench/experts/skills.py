"""Closed-loop skills for the scripted experts, as generators that yield one 11-dim action per step.

A skill ends when its goal is reached (position and orientation converged) or its step budget
runs out; experts chain skills into a state machine. Arm deltas of the OSC_POSE controller are
in the base frame (``input_ref_frame: base``); world errors are rotated into it here.
"""

from __future__ import annotations

from typing import Iterator

import numpy as np

POS_SCALE = 0.05  # metres per unit action (OSC output_max)
ROT_SCALE = 0.5  # radians per unit action
GRIPPER_OPEN, GRIPPER_CLOSED = -1.0, 1.0
STALL_STEPS, STALL_RADIUS, STALL_MOTION = 6, 0.04, 0.0015
BASE_DEADBAND = 0.25  # base commands below this do not overcome the wheels' joint friction (ROBOSUITE-NOTES)


def _axis_angle(R: np.ndarray) -> np.ndarray:
    cos = np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)
    angle = np.arccos(cos)
    if angle < 1e-6:
        return np.zeros(3)
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return v / (2 * np.sin(angle)) * angle


class Skills:
    """Motion primitives for one robosuite kitchen env (env is the robosuite-level task env)."""

    def __init__(self, env, rng: np.random.Generator, noise: float = 0.0):
        self.env = env
        self.rng = rng
        self.noise = float(noise)
        self.arm_slice = slice(*env.robots[0]._action_split_indexes["right"])
        self.grip_index = env.robots[0]._action_split_indexes["right_gripper"][0]
        self.base_index = env.robots[0]._action_split_indexes["base"][0]
        self.action_dim = env.action_dim
        self.gripper = GRIPPER_OPEN
        self.target_rot = self.eef_rot().copy()  # hold the start orientation (fingers down)

    # --- state read-outs (the robot's own proprioception) ---
    def eef_pos(self) -> np.ndarray:
        return np.array(self.env.sim.data.get_site_xpos("gripper0_right_grip_site"))

    def eef_rot(self) -> np.ndarray:
        return np.array(self.env.sim.data.get_site_xmat("gripper0_right_grip_site")).reshape(3, 3)

    def base_rot(self) -> np.ndarray:
        return np.array(self.env.sim.data.get_site_xmat("robot0_right_center")).reshape(3, 3)

    # --- action building ---
    def action_toward(self, target, gain: float = 30.0, max_speed: float = 1.0) -> np.ndarray:
        a = np.zeros(self.action_dim, dtype=np.float32)
        err = np.asarray(target, float) - self.eef_pos()
        step = np.clip(gain * err * 1.0, -max_speed, max_speed)  # in units of POS_SCALE per step
        if self.noise > 0:
            step = step + self.rng.normal(0, self.noise, 3)
        Rb = self.base_rot()
        rot_err = _axis_angle(self.target_rot @ self.eef_rot().T)
        a[self.arm_slice] = np.concatenate([Rb.T @ step, np.clip(Rb.T @ rot_err * 3.0, -1, 1)])
        a[self.grip_index] = self.gripper
        return np.clip(a, -1, 1)

    def hold(self, target=None) -> np.ndarray:
        return self.action_toward(self.eef_pos() if target is None else target)

    # --- skills ---
    def move(self, target, tol: float = 0.008, budget: int = 80, max_speed: float = 1.0,
             until=None) -> Iterator[np.ndarray]:
        """Go to ``target``; stop early when the optional predicate ``until()`` holds (e.g. a lever flipped)."""
        target = np.asarray(target, float)
        recent = []
        for k in range(budget):
            pos = self.eef_pos()
            if np.linalg.norm(target - pos) < tol and self.rot_error() < 0.05:
                return
            if until is not None and until():
                return
            # blocked a little short of the goal (fingers on a drawer bottom, an object on the sink floor)
            recent = (recent + [pos])[-STALL_STEPS:]
            if (k >= STALL_STEPS and np.linalg.norm(target - pos) < STALL_RADIUS
                    and np.ptp(np.array(recent), axis=0).max() < STALL_MOTION):
                return
            yield self.action_toward(target, max_speed=max_speed)

    def drive(self, offset=(0.0, 0.0), tol: float = 0.01, budget: int = 600,
              settle: int = 10) -> Iterator[np.ndarray]:
        """Drive the base (forward/side, no yaw) to ``offset`` from its work pose, arm held in the
        base frame. The command adds the friction deadband, else the base stalls ~9 cm short."""
        goal = np.asarray(offset, float)
        for _ in range(budget):
            err = goal - self.env.base_offset()
            if np.abs(err).max() < tol:
                break
            cmd = np.where(np.abs(err) < tol / 2, 0.0, np.sign(err) * np.minimum(1.0, BASE_DEADBAND + 3.0 * np.abs(err)))
            if self.noise > 0:
                cmd = cmd + self.rng.normal(0, self.noise, 2)
            a = np.zeros(self.action_dim, dtype=np.float32)
            a[self.base_index:self.base_index + 2] = np.clip(cmd, -1, 1)
            a[self.grip_index] = self.gripper
            yield a
        for _ in range(settle):  # zero command brakes; let the arm catch up with the stopped base
            a = np.zeros(self.action_dim, dtype=np.float32)
            a[self.grip_index] = self.gripper
            yield a

    def move_via(self, waypoints, tol: float = 0.01, budget: int = 80) -> Iterator[np.ndarray]:
        for i, w in enumerate(waypoints):
            last = i == len(waypoints) - 1
            yield from self.move(w, tol=tol if last else 0.025, budget=budget)

    def rot_error(self) -> float:
        return float(np.linalg.norm(_axis_angle(self.target_rot @ self.eef_rot().T)))

    def set_gripper(self, value: float, steps: int = 12) -> Iterator[np.ndarray]:
        self.gripper = value
        target = self.eef_pos()
        for _ in range(steps):
            yield self.action_toward(target)

    def wait(self, steps: int, target=None) -> Iterator[np.ndarray]:
        target = self.eef_pos() if target is None else np.asarray(target, float)
        for _ in range(steps):
            yield self.action_toward(target)

    def pick(self, pos, lift_z: float, approach: float = 0.08, grasp_dz: float = 0.0) -> Iterator[np.ndarray]:
        """Top-down grasp at ``pos`` (object centre), then lift straight up to ``lift_z``."""
        pos = np.asarray(pos, float)
        yield from self.set_gripper(GRIPPER_OPEN, steps=1)
        yield from self.move(pos + [0, 0, approach], tol=0.015)
        yield from self.move(pos + [0, 0, grasp_dz], tol=0.006, max_speed=0.4)
        yield from self.set_gripper(GRIPPER_CLOSED, steps=10)
        yield from self.move([pos[0], pos[1], lift_z], tol=0.02)

    def place(self, pos, carry_z: float, release_dz: float = 0.02) -> Iterator[np.ndarray]:
        """Carry at ``carry_z`` over ``pos``, lower, release and lift back to ``carry_z``."""
        pos = np.asarray(pos, float)
        yield from self.move([pos[0], pos[1], carry_z], tol=0.015)
        yield from self.move(pos + [0, 0, release_dz], tol=0.008, max_speed=0.4)
        yield from self.set_gripper(GRIPPER_OPEN, steps=8)
        yield from self.move([pos[0], pos[1], carry_z], tol=0.02)

    def push_lever(self, tip, direction: float, height_below_tip: float = 0.018, clear_z: float = 0.06,
                   reach: float = 0.045, start_offset: float = 0.04, lift: bool = True,
                   until=None) -> Iterator[np.ndarray]:
        """Tip a sideways lever: come down beside its top on the opposite side, sweep along ``direction`` (+1/-1 in y)."""
        tip = np.asarray(tip, float)
        yield from self.set_gripper(GRIPPER_CLOSED, steps=1)
        side = tip + [0, -direction * start_offset, 0]
        yield from self.move([side[0], side[1], tip[2] + clear_z], tol=0.015)
        yield from self.move([side[0], side[1], tip[2] - height_below_tip], tol=0.008, max_speed=0.4)
        yield from self.move([tip[0], tip[1] + direction * reach, tip[2] - height_below_tip], tol=0.01, budget=30,
                             max_speed=0.35, until=until)
        if lift:
            yield from self.move([tip[0], tip[1] + direction * reach, tip[2] + clear_z], tol=0.02)

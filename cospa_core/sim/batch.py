"""Many simulations of a MuJoCo task stepped together in native code, each under its own z.

mujoco.batch runs the simulations on a thread pool with the GIL released; each simulation runs
on the cached MjModel of its episode's z (`Batch.set_models`), swapped at the episode's start.
A control step is one native call of `frame_skip` physics steps for every running simulation,
so Python costs one call per control step, not per simulation.

The reward and the terminations take their inputs here from MuJoCo's own quantities (the torso's
rotation matrix, the free joint's world-frame velocity), and their formulas from the task
(`tasks.legged.barkour_reward` and the others), which the task also applies to the published
messages: tests/test_mujoco_tasks.py checks the two agree.
"""
from __future__ import annotations

import mujoco
import numpy as np
from mujoco import batch as mj_batch

from cospa_core.tasks.legged import (
    BARKOUR_STACK,
    MujocoTask,
    RobotState,
    ant_healthy,
    ant_reward,
    barkour_healthy,
    barkour_reward,
    robot_state_of,
)


class BatchedEnv:
    """n_envs episodes of one task in lockstep: reset(z) starts one per env, step(a) advances.

    An env whose episode ended (a fall) is no longer stepped: it keeps its last state and gets
    reward 0 until the next reset.
    """

    def __init__(self, task: MujocoTask, n_envs: int, nthread: int = 2, seed: int = 0) -> None:
        self.task = task
        self.batch = mj_batch.Batch(task.model(1.0), n_envs, nthread)
        self.rng = np.random.default_rng(seed)
        self.qpos, self.qvel = self.batch.bind('qpos'), self.batch.bind('qvel')
        self.ctrl = self.batch.bind('ctrl')
        self.torso_rotation = self.batch.bind('xmat')[:, 1].reshape(n_envs, 3, 3)
        self.done = np.ones(n_envs, bool)
        self.z = np.ones(n_envs)
        self.models = [task.model(1.0)] * n_envs
        # The last BARKOUR_STACK states and BARKOUR_STACK - 1 commands: the stacked history.
        self.history: RobotState | None = None
        self.commands: np.ndarray | None = None

    @property
    def n_envs(self) -> int:
        return self.batch.nsim

    def state(self) -> RobotState:
        """The messages every env would publish now."""
        return robot_state_of(self.qpos.copy(), self.qvel.copy())

    def reset(self, z: np.ndarray, ids: np.ndarray | None = None) -> np.ndarray:
        """Start a new episode in the envs `ids` (default: all) under z [n_envs] or [len(ids)];
        the observations of every env [n_envs, obs]."""
        ids = np.arange(self.n_envs) if ids is None else np.asarray(ids, int)
        self.z[ids] = np.broadcast_to(np.asarray(z, np.float64), ids.shape)
        for i in ids:
            self.models[i] = self.task.model(self.z[i])
        self.batch.set_models(self.models)
        self.batch.reset(ids, stage=mujoco.mjtStage.mjSTAGE_NONE)
        for i in ids:
            self.qpos[i], self.qvel[i] = self.task.initial_state(self.models[i], self.rng)
        self.ctrl[ids] = self.task.safe_command
        self.batch.forward(ids, stage=mujoco.mjtStage.mjSTAGE_POS)
        self.done[ids] = False
        now = self.state()
        if self.history is None:
            self.history = RobotState(*(np.repeat(x[:, None], BARKOUR_STACK, 1) for x in now))
            self.commands = np.repeat(self.task.safe_command[None, None], self.n_envs, 0)
            self.commands = np.repeat(self.commands, BARKOUR_STACK - 1, 1)
        for h, x in zip(self.history, now, strict=True):
            h[ids] = x[ids, None]
        self.commands[ids] = self.task.safe_command
        return self._observation()

    def step(self, action: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Apply policy actions [n_envs, act_dim] for one control step.

        Returns (observations [n_envs, obs], rewards [n_envs], terminated [n_envs]): terminated
        is True from the step whose state ends the episode on.
        """
        command = self.task.command(np.asarray(action, np.float64))
        x_before = self.qpos[:, 0].copy()
        stage = mujoco.mjtStage.mjSTAGE_POS
        if self.done.any():
            running = np.flatnonzero(~self.done)
            self.ctrl[running] = command[running]
            if running.size:
                self.batch.step(running, nstep=self.task.frame_skip, stage=stage)
        else:  # every env: no index list to pass
            self.ctrl[:] = command
            self.batch.step(nstep=self.task.frame_skip, stage=stage)
        reward = np.where(self.done, 0.0, self._reward(x_before, command)).astype(np.float32)
        self.done |= self._fallen()
        if self.task.history > 1:
            now = self.state()
            self.history = RobotState(*(np.concatenate([h[:, 1:], x[:, None]], 1)
                                        for h, x in zip(self.history, now, strict=True)))
            self.commands = np.concatenate([self.commands[:, 1:], command[:, None]], 1)
        return self._observation(), reward, self.done.copy()

    def _observation(self) -> np.ndarray:
        if self.task.robot == 'ant':
            # The task's observation of the current state, straight from MuJoCo's: Brax's qpos
            # without x, y, z, then qvel (tests/test_mujoco_tasks.py checks it is the same).
            return np.concatenate([self.qpos[:, 3:], self.qvel], 1).astype(np.float32)
        return self.task.observation(self.history, self.commands)[:, -1]

    def _reward(self, x_before: np.ndarray, command: np.ndarray) -> np.ndarray:
        """The reward of the step just taken, from MuJoCo's state and rotation matrices."""
        task = self.task
        action = task.action(command)
        if task.robot == 'ant':
            return ant_reward((self.qpos[:, 0] - x_before) / task.control_dt, action)
        rotation = self.torso_rotation
        linear_base = np.einsum('nji,nj->ni', rotation, self.qvel[:, :3])
        angular_world = np.einsum('nij,nj->ni', rotation, self.qvel[:, 3:6])
        previous = task.action(self.commands[:, -1])
        return barkour_reward(linear_base[:, :2], self.qvel[:, 2], angular_world[:, :2],
                              rotation[:, :2, 2], action, previous, task.control_dt)

    def _fallen(self) -> np.ndarray:
        """The episode-ending states, from MuJoCo's state and rotation matrices."""
        height = self.qpos[:, 2]
        finite = np.isfinite(self.qpos).all(-1) & np.isfinite(self.qvel).all(-1)
        if self.task.robot == 'ant':
            healthy = ant_healthy(height)
        else:
            healthy = barkour_healthy(self.torso_rotation[:, 2, 2], height, self.qpos[:, 7:])
        return ~(healthy & finite)

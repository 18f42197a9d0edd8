"""Environment steps per second of the MuJoCo tasks on this CPU, and which native path to use.

Three ways to step n_envs simulations with a policy (here random actions) in the loop, one
control step (frame_skip physics steps) per Python call, each env on its z's model:
  loop     a Python loop of mj_step over one MjData per env;
  rollout  mujoco.rollout, one call of frame_skip steps per control step (it is open loop);
  batch    mujoco.batch, one call per control step (what cospa_core.sim.batch uses).
Then the whole BatchedEnv (observations, rewards, terminations in NumPy) for each task, counting
only the env steps it took (an env that fell stops). Each figure is the best of --repeats runs,
since the machine is shared; the load average is recorded beside them. Prints a table and
writes results/mujoco_step_rate.json. Short: seconds per configuration.

    nice .venv/bin/python benchmarks/mujoco_step_rate.py [--envs 64] [--steps 40]
"""
from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Callable
from pathlib import Path

import mujoco
import numpy as np
from mujoco import batch as mj_batch
from mujoco import rollout

from cospa_core.sim.batch import BatchedEnv
from cospa_core.tasks.legged import MUJOCO_TASKS, MujocoTask

FULL = mujoco.mjtState.mjSTATE_FULLPHYSICS


def models_and_controls(task: MujocoTask, n_envs: int, steps: int):
    """One model per env (z cycling over the schedule) and random commands [steps, n, nu]."""
    support = task.schedule.support()
    models = [task.model(support[i % len(support)]) for i in range(n_envs)]
    rng = np.random.default_rng(0)
    controls = task.command(0.3 * rng.uniform(-1, 1, (steps, n_envs, task.act_dim)))
    return models, controls


def home_datas(models: list[mujoco.MjModel]) -> list[mujoco.MjData]:
    datas = [mujoco.MjData(m) for m in models]
    for m, d in zip(models, datas, strict=True):
        mujoco.mj_resetDataKeyframe(m, d, 0)
    return datas


def run_loop(task: MujocoTask, n_envs: int, steps: int, nthread: int) -> tuple[float, int]:
    del nthread  # one Python thread
    models, controls = models_and_controls(task, n_envs, steps)
    datas = home_datas(models)
    start = time.perf_counter()
    for t in range(steps):
        for i, (m, d) in enumerate(zip(models, datas, strict=True)):
            d.ctrl[:] = controls[t, i]
            mujoco.mj_step(m, d, task.frame_skip)
    return time.perf_counter() - start, n_envs * steps


def run_rollout(task: MujocoTask, n_envs: int, steps: int, nthread: int) -> tuple[float, int]:
    models, controls = models_and_controls(task, n_envs, steps)
    datas = home_datas(models)
    state = np.stack([np.empty(mujoco.mj_stateSize(models[0], FULL)) for _ in datas])
    for row, (m, d) in zip(state, zip(models, datas, strict=True), strict=True):
        mujoco.mj_getState(m, d, row, FULL)
    with rollout.Rollout(nthread=nthread) as pool:
        threads = datas[:max(nthread, 1)]
        start = time.perf_counter()
        for t in range(steps):
            control = np.repeat(controls[t][:, None], task.frame_skip, 1)
            states, _ = pool.rollout(models, threads, state, control, nstep=task.frame_skip)
            state = states[:, -1]
        return time.perf_counter() - start, n_envs * steps


def run_batch(task: MujocoTask, n_envs: int, steps: int, nthread: int) -> tuple[float, int]:
    models, controls = models_and_controls(task, n_envs, steps)
    sims = mj_batch.Batch(models[0], n_envs, nthread)
    sims.set_models(models)
    sims.reset(keyframe=np.zeros(n_envs, np.int32))
    ctrl = sims.bind('ctrl')
    start = time.perf_counter()
    for t in range(steps):
        ctrl[:] = controls[t]
        sims.step(nstep=task.frame_skip)
    return time.perf_counter() - start, n_envs * steps


def run_env(task: MujocoTask, n_envs: int, steps: int, nthread: int) -> tuple[float, int]:
    env = BatchedEnv(task, n_envs, nthread)
    env.reset(task.schedule.support()[np.arange(n_envs) % len(task.schedule.support())])
    actions = 0.3 * np.random.default_rng(0).uniform(-1, 1, (steps, n_envs, task.act_dim))
    taken = 0
    start = time.perf_counter()
    for t in range(steps):
        taken += int((~env.done).sum())
        env.step(actions[t])
    return time.perf_counter() - start, taken


RUNNERS: dict[str, Callable[[MujocoTask, int, int, int], tuple[float, int]]] = {
    'loop': run_loop, 'rollout': run_rollout, 'batch': run_batch, 'env': run_env}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--envs', type=int, default=64)
    parser.add_argument('--steps', type=int, default=40, help='control steps per run')
    parser.add_argument('--repeats', type=int, default=5)
    parser.add_argument('--out', type=Path, default=Path('results/mujoco_step_rate.json'))
    args = parser.parse_args()
    results: dict = {'n_envs': args.envs, 'control_steps': args.steps,
                     'cpus': os.cpu_count(), 'load_average_before': os.getloadavg()[0],
                     'unit': 'env (control) steps per second, best of repeats', 'tasks': {}}
    configs = [(path, nthread) for path in RUNNERS for nthread in
               ((1,) if path == 'loop' else (1, 2))]
    print(f'{"task":16s} {"path":8s} {"threads":>7s} {"env steps/s":>12s} {"physics/s":>10s}')
    for name, task in MUJOCO_TASKS.items():
        best = dict.fromkeys(configs, 0.0)
        for _ in range(args.repeats):  # round robin: every path sees the same load
            for path, nthread in configs:
                seconds, taken = RUNNERS[path](task, args.envs, args.steps, nthread)
                best[path, nthread] = max(best[path, nthread], taken / seconds)
        rates = results['tasks'].setdefault(name, {'frame_skip': task.frame_skip})
        for (path, nthread), rate in best.items():
            rates[f'{path}_{nthread}thread'] = round(rate)
            print(f'{name:16s} {path:8s} {nthread:7d} {rate:12.0f} '
                  f'{rate * task.frame_skip:10.0f}')
    results['load_average_after'] = os.getloadavg()[0]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2) + '\n')
    print(f'wrote {args.out}')


if __name__ == '__main__':
    main()

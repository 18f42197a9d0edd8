"""How fast the legged robots simulate: batched with the policy in the loop, and over ROS.

    .venv/bin/python benchmarks/sim_speed.py [--task ant_weight] [--envs 64]
        [--checkpoint policies/ant_weight] [--node-steps 2000]

1. batched_fraction_of_raw: env steps per second of BatchedEnv (mujoco.batch on 2 threads,
   observations, rewards and falls in NumPy) with a jitted 256 x 256 actor acting on every
   control step, divided by the raw throughput of mujoco.batch on 2 threads replaying the same
   work: the same models, initial states and commands, stepping the envs that were running
   (nothing else in the loop). Measured round robin in one run, best of --repeats. The
   physics must be the same on both sides: the untrained actor's commands cost MuJoCo 20-35%
   more per step than random ones (docs/results.md), so open-loop random commands, which
   `rollout` and `batch` (benchmarks/mujoco_step_rate.py) and BatchedEnv without an actor
   (`env`) also run in the round robin, are a reference, not the denominator.
2. node_realtime_factor: sim_node in lockstep driven by policy_node (the checkpoint's policy,
   by default the behaviour policy shipped for the task in policies/) over ROS in a network
   namespace of its own: simulated seconds per wall second, from the first to the last state.

Writes both into results/sim.json (other entries are kept) and prints them.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / 'benchmarks'))
sys.path.insert(0, str(ROOT / 'tests'))


class Workload(NamedTuple):
    """What a policy-in-the-loop run made MuJoCo do, to replay without the loop."""

    models: list            # MjModel per env
    qpos: np.ndarray        # [n, nq] initial states
    qvel: np.ndarray        # [n, nv]
    commands: np.ndarray    # [steps, n, nu] as applied
    running: np.ndarray     # [steps, n] bool: the envs stepped
    final_qpos: np.ndarray  # [n, nq], which the replay must reach


def policy_in_loop_rate(task, n_envs: int, steps: int) -> tuple[float, Workload]:
    """Env steps per second of BatchedEnv with a jitted actor on every control step, and the
    work it did."""
    import jax

    from cospa_core.behaviour.legged import init, policy_act_fn
    from cospa_core.learners.td3_mujoco import MujocoTD3Config
    from cospa_core.sim.batch import BatchedEnv
    config = MujocoTD3Config(total_env_steps=8)
    actor = init(task, config, jax.random.key(0)).learner.actor
    act = policy_act_fn(task, config)
    env = BatchedEnv(task, n_envs, nthread=2)
    support = task.schedule.support()
    obs = env.reset(support[np.arange(n_envs) % len(support)])
    qpos, qvel = env.qpos.copy(), env.qvel.copy()
    jax.block_until_ready(act(actor, obs))
    commands, running = [], []
    taken, start = 0, time.perf_counter()
    for _ in range(steps):
        running.append(~env.done)
        taken += int(running[-1].sum())
        obs, _, _ = env.step(np.asarray(act(actor, obs)))
        commands.append(env.ctrl.copy())
    rate = taken / (time.perf_counter() - start)
    return rate, Workload(list(env.models), qpos, qvel, np.stack(commands), np.stack(running),
                          env.qpos.copy())


def replay_rate(task, work: Workload, nthread: int) -> float:
    """Env steps per second of mujoco.batch alone on a recorded workload (checked: it ends in
    the recorded run's states, so the physics was the same)."""
    import mujoco
    from mujoco import batch as mj_batch
    n = len(work.models)
    sims = mj_batch.Batch(work.models[0], n, nthread)
    sims.set_models(work.models)
    sims.reset(keyframe=np.zeros(n, np.int32))
    sims.bind('qpos')[:], sims.bind('qvel')[:] = work.qpos, work.qvel
    sims.forward(np.arange(n), stage=mujoco.mjtStage.mjSTAGE_POS)
    ctrl = sims.bind('ctrl')
    stage = mujoco.mjtStage.mjSTAGE_POS
    start = time.perf_counter()
    for commands, running in zip(work.commands, work.running, strict=True):
        if running.all():
            ctrl[:] = commands
            sims.step(nstep=task.frame_skip, stage=stage)
        elif running.any():
            ids = np.flatnonzero(running)
            ctrl[ids] = commands[ids]
            sims.step(ids, nstep=task.frame_skip, stage=stage)
    rate = int(work.running.sum()) / (time.perf_counter() - start)
    np.testing.assert_allclose(sims.bind('qpos'), work.final_qpos, atol=1e-9)
    return rate


NODE_SCRIPT = '''
from sensor_msgs.msg import JointState
from cospa_ros.node_runtime import DATA_QOS
rclpy.init()
mon = rclpy.create_node('monitor')
arrivals = []
mon.create_subscription(JointState, '/joint_states',
                        lambda m: arrivals.append(time.monotonic()), DATA_QOS)
ex = SingleThreadedExecutor()
ex.add_node(mon)
policy = start('policy', 'cospa_ros.policy_node', f'checkpoint:={ARGS[0]}')
sim = start('sim', 'sim_nodes.sim_node', f'task:={ARGS[1]}', f'horizon:={ARGS[2]}',
            'episodes:=2', 'wait_for_subscribers:=2')
spin_until(ex, lambda: sim.poll() is not None, 600, 'the simulator')
policy.send_signal(signal.SIGINT)
policy.wait(timeout=30)
(OUT / 'arrivals.json').write_text(json.dumps(arrivals))
'''


def node_realtime_factor(task, checkpoint: Path, steps: int, work: Path) -> float:
    from helpers import run_graph  # its own network namespace, as the tests run graphs
    run_graph(NODE_SCRIPT, work, domain=77, timeout=900,
              args=[str(checkpoint), task.name, str(steps // 2)])
    arrivals = json.loads((work / 'arrivals.json').read_text())
    return (len(arrivals) - 1) * task.control_dt / (arrivals[-1] - arrivals[0])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--task', default='ant_weight')
    parser.add_argument('--envs', type=int, default=64)
    parser.add_argument('--steps', type=int, default=100, help='control steps per batched run')
    parser.add_argument('--repeats', type=int, default=5)
    parser.add_argument('--checkpoint', type=Path, default=None,
                        help='policy checkpoint for the node run (default: the behaviour '
                             'policy shipped for the task, policies/TASK)')
    parser.add_argument('--node-steps', type=int, default=2000,
                        help='control steps of the node run (0: the batched part only)')
    parser.add_argument('--out', type=Path, default=ROOT / 'results' / 'sim.json')
    args = parser.parse_args()

    from mujoco_step_rate import run_batch, run_env, run_rollout

    from cospa_core.tasks.registry import get_task
    from cospa_ros.shipped import behaviour_policy
    task = get_task(args.task)
    checkpoint = args.checkpoint or behaviour_policy(task.name)  # checked before measuring
    if args.node_steps and checkpoint is None:
        parser.error(f'no behaviour policy ships for {task.name}: pass --checkpoint DIR, or '
                     '--node-steps 0 for the batched part only')
    if args.node_steps and not (checkpoint / 'checkpoint.json').is_file():
        parser.error(f'--checkpoint {checkpoint}: no checkpoint.json there')
    best = {'rollout': 0.0, 'batch': 0.0, 'env': 0.0, 'policy_in_loop': 0.0,
            'raw_same_work': 0.0}
    for _ in range(args.repeats):  # round robin: each path sees the same load
        for name, run in (('rollout', run_rollout), ('batch', run_batch), ('env', run_env)):
            seconds, taken = run(task, args.envs, args.steps, 2)
            best[name] = max(best[name], taken / seconds)
        rate, work = policy_in_loop_rate(task, args.envs, args.steps)
        best['policy_in_loop'] = max(best['policy_in_loop'], rate)
        best['raw_same_work'] = max(best['raw_same_work'], replay_rate(task, work, 2))
    raw = best['raw_same_work']
    fraction = best['policy_in_loop'] / raw
    print(f'{task.name}, {args.envs} envs, 2 threads: raw mujoco.batch on the policy run\'s work '
          f'{raw:.0f} env steps/s; with the policy in the loop {best["policy_in_loop"]:.0f} = '
          f'{fraction:.0%} of it. Open loop, random commands: rollout {best["rollout"]:.0f}, '
          f'batch {best["batch"]:.0f}, BatchedEnv without the actor {best["env"]:.0f}')
    results = json.loads(args.out.read_text()) if args.out.exists() else {}
    results['batched_fraction_of_raw'] = fraction
    results['batched_env_steps_per_s'] = {k: round(v) for k, v in best.items()}
    if args.node_steps:
        factor = node_realtime_factor(task, checkpoint, args.node_steps,
                                      ROOT / 'runs' / 'sim_speed')
        results.setdefault('node_realtime_factor', {})[task.name] = factor
        print(f'sim_node in lockstep driven by policy_node: {factor:.1f}x real time '
              f'(control step {task.control_dt:g} s)')
    results['load_average'] = os.getloadavg()[0]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=1))
    print(f'wrote {args.out}')


if __name__ == '__main__':
    main()

"""How fast the legged robots simulate: batched with the policy in the loop, and over ROS.

    .venv/bin/python benchmarks/sim_speed.py [--task ant_weight] [--envs 64]
        [--checkpoint runs/behaviour/ant_weight/policy] [--node-steps 2000]

1. batched_fraction_of_raw: env steps per second of BatchedEnv (mujoco.batch on 2 threads,
   observations, rewards and falls in NumPy) with a jitted 256 x 256 actor acting on every
   control step, divided by the raw throughput of the same models on 2 threads (the better of
   mujoco.rollout and mujoco.batch, open loop, nothing else), measured round robin in one run,
   best of --repeats. BatchedEnv with fixed random actions (no actor) runs in the same round
   robin, which splits the gap into the env's own NumPy work and the actor's call.
2. node_realtime_factor: sim_node in lockstep driven by policy_node (the checkpoint's policy,
   e.g. the behaviour policy of benchmarks/behaviour_mujoco.py) over ROS in a network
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

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / 'benchmarks'))
sys.path.insert(0, str(ROOT / 'tests'))


def policy_in_loop_rate(task, n_envs: int, steps: int) -> float:
    """Env steps per second of BatchedEnv with a jitted actor on every control step."""
    import jax

    from cospa_core.mujoco_batch import BatchedEnv
    from cospa_core.mujoco_behaviour import init, policy_act_fn
    from cospa_core.mujoco_td3 import MujocoTD3Config
    config = MujocoTD3Config(total_env_steps=8)
    actor = init(task, config, jax.random.key(0)).learner.actor
    act = policy_act_fn(task, config)
    env = BatchedEnv(task, n_envs, nthread=2)
    support = task.schedule.support()
    obs = env.reset(support[np.arange(n_envs) % len(support)])
    jax.block_until_ready(act(actor, obs))
    taken, start = 0, time.perf_counter()
    for _ in range(steps):
        taken += int((~env.done).sum())
        obs, _, _ = env.step(np.asarray(act(actor, obs)))
    return taken / (time.perf_counter() - start)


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
                        help='policy checkpoint for the node run (default: '
                             'runs/behaviour/TASK/policy; none there: the node run is skipped)')
    parser.add_argument('--node-steps', type=int, default=2000)
    parser.add_argument('--out', type=Path, default=ROOT / 'results' / 'sim.json')
    args = parser.parse_args()

    from mujoco_step_rate import run_batch, run_env, run_rollout

    from cospa_core.tasks import get_task
    task = get_task(args.task)
    best = {'rollout': 0.0, 'batch': 0.0, 'env': 0.0, 'policy_in_loop': 0.0}
    for _ in range(args.repeats):  # round robin: each path sees the same load
        for name, run in (('rollout', run_rollout), ('batch', run_batch), ('env', run_env)):
            seconds, taken = run(task, args.envs, args.steps, 2)
            best[name] = max(best[name], taken / seconds)
        best['policy_in_loop'] = max(best['policy_in_loop'],
                                     policy_in_loop_rate(task, args.envs, args.steps))
    raw = max(best['rollout'], best['batch'])
    fraction = best['policy_in_loop'] / raw
    print(f'{task.name}, {args.envs} envs, 2 threads: raw {raw:.0f} env steps/s (rollout '
          f'{best["rollout"]:.0f}, batch {best["batch"]:.0f}); BatchedEnv without the actor '
          f'{best["env"]:.0f} = {best["env"] / raw:.0%} of raw; with the policy in the loop '
          f'{best["policy_in_loop"]:.0f} = {fraction:.0%} of raw')
    results = json.loads(args.out.read_text()) if args.out.exists() else {}
    results['batched_fraction_of_raw'] = fraction
    results['batched_env_steps_per_s'] = {k: round(v) for k, v in best.items()}
    checkpoint = args.checkpoint or ROOT / 'runs' / 'behaviour' / task.name / 'policy'
    if checkpoint.exists():
        factor = node_realtime_factor(task, checkpoint, args.node_steps,
                                      ROOT / 'runs' / 'sim_speed')
        results.setdefault('node_realtime_factor', {})[task.name] = factor
        print(f'sim_node in lockstep driven by policy_node: {factor:.1f}x real time '
              f'(control step {task.control_dt:g} s)')
    else:
        print(f'{checkpoint}: no checkpoint, the node run is skipped '
              '(benchmarks/behaviour_mujoco.py writes one)')
    results['load_average'] = os.getloadavg()[0]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=1))
    print(f'wrote {args.out}')


if __name__ == '__main__':
    main()

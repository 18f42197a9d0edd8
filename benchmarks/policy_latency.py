"""The policy node's state -> command latency at 50 Hz and 500 Hz, across episode boundaries,
for both backends (`backend:=jax` and `backend:=onnx`) beside the floor, in one run.

    nice .venv/bin/python benchmarks/policy_latency.py [--tasks goal1d,ant_weight] [--seconds 60]
        [--rounds 3]

Per task, inside its own network namespace (loopback only), it starts `policy_node` (lockstep:
one command per state, none for s_H) with each backend, and the floor, each against a client
process, in `--rounds` rounds of seconds / rounds per rate, the three interleaved (their order
rotated every round, every round's commands pooled), so that a shared machine's load that comes
and goes weighs on the three alike. The client is an rclpy node that plays a robot: per episode
an `episode_start` event, H+1 states at a fixed rate from a dedicated thread (r_k published
just before s_{k+1}, as the simulator does; a floating base's /odom just before its JointState,
with the same stamp), then `episode_end`, in episodes of min(H, 100) steps (the
deployment_start says so: the Ant's 1000 would leave a minute few boundaries). goal1d runs a
tiny COSPA checkpoint, trained first (latency does not depend on how good the policy is), so
that every episode boundary makes the node encode the episode and predict the next code on its
worker thread while it keeps commanding; ant_weight the shipped behaviour policy
(policies/ant_weight: 26 observations, 8 joints, a floating base, no encoder). The client's
executor thread stamps each command as it arrives, and pairs it with the state that the
/cospa/command_stamp published after it names (the two share their DDS publication sequence
number), so that a lost or an extra command shifts no other pairing. The client freezes its
heap and turns its garbage collector off while a rate plays, so that its own collections
(20-50 ms over JAX's modules) do not count as the node's latency.

Per rate, over `--seconds` of whole episodes (all rounds):
* latency: command receipt - state publication (the client's monotonic clock): p50, p99, max,
  and each round's p99 (p99_ms_rounds: one round's stall stands out);
* dropped: commanded states (H per episode) that got no command by 2 s after the last state;
  unpaired: commands that name no state of the phase (or whose stamp never came);
* longest_gap_periods (500 Hz): the longest gap in the node's command stream as it published
  it (rmw's source timestamps), in control periods, with the state stream's own spacing taken
  out: 1 + max over consecutive commands of the growth of the state -> publication latency,
  divided by the period. longest_gap_periods_received is the same on the client's receipt
  times, which adds the delivery and the client's own stalls. Either is 1 for a stream that
  keeps pace with the states and counts s_H's slot (no command due) as no gap; a command held
  back by encoding or prediction raises it.
Targets (issue 7): p99 <= 2 ms at 50 Hz; 0 dropped at 500 Hz; longest gap <= 2 periods.

The same client plays against the floor: a bare rclpy node on the same topics and QoS that
answers each commanded state with its positions (`--role echo`). "floor" holds its figures,
and "over_floor" each backend's p99 and longest gap as ratios of the floor's, measured in the
same run: what rclpy and DDS cost on this machine, apart from what the node adds.
"meets_target" per backend: the 50 Hz p99 within TARGET_OVER_FLOOR times the floor's, and no
command dropped at either rate (issue 30, acceptance 3).

It also runs the node's controller (cospa_ros.policy_modes.LockstepController) in this process
on the same state stream at 500 Hz, with no ROS, per backend: "controller" in the results is
what the node's own work (observation, forward pass, context hand-off) costs per state.

Results go to results/policy_latency.json as {"<task>": {"checkpoint": "...", "rounds": 3,
"jax": {"hz50": {...}, "hz500": {...}}, "onnx": {...}, "floor": {"hz50", "hz500"},
"over_floor": {"jax": {...}, "onnx": {...}}, "meets_target": {"jax": bool, "onnx": bool},
"controller": {"jax": {...}, "onnx": {...}}}, "conditions": "..."}; "conditions" says when it
ran and the load average at the start.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from latency_roles import MAX_HORIZON, client, echo, states
from netns import rerun_in_own_netns

REPO = Path(__file__).resolve().parents[1]
TARGET_OVER_FLOOR = 1.25        # issue 30: the node's 50 Hz p99 within this many floor p99s
ANT = REPO / 'policies' / 'ant_weight'


def train_checkpoint(out: Path) -> Path:
    """A one-seed COSPA checkpoint at the tiny budget, from random-command goal1d data."""
    import jax
    import numpy as np

    from cospa_core.policy.deployed import save_policy_checkpoint
    from cospa_core.sim.point_mass import rollout
    from cospa_core.tasks.registry import get_task
    from cospa_core.tasks.schedules import sample_hidden_parameters
    from cospa_core.training.configs import default_config
    from cospa_core.training.pipeline import fit

    task = get_task('goal1d')
    config = default_config(task, 'tiny', n_deployments=40, seeds=1)
    hidden = sample_hidden_parameters(jax.random.key(1), task.schedule, 40,
                                      task.episodes_per_deployment, False)
    d = rollout(task, lambda obs, _, key: jax.random.uniform(key, (1,), minval=-0.1,
                                                             maxval=0.1),
                jax.random.key(2), hidden).to_numpy()
    d = d._replace(hidden=np.full_like(d.hidden, np.nan))
    results, _ = fit(task, d, config, ('cospa',), jax.random.key(0), progress=False)
    return save_policy_checkpoint(out, task, config, results['cospa'], [0])


def controller_cost(checkpoint: Path, backend: str, rate: float, seconds: float) -> dict:
    """The controller's time per state with `backend`, in this process, with its context
    worker running."""
    import numpy as np

    from cospa_core.policy.deployed import load_policy
    from cospa_ros.contract import DEPLOYMENT_START, EpisodeEvent
    from cospa_ros.policy_modes import LockstepController

    policy = load_policy(checkpoint)
    if backend == 'onnx':
        from cospa_core.policy.onnx_backend import use_onnx
        use_onnx(policy)
    policy.warm_up()
    task = policy.task
    h = min(task.horizon, MAX_HORIZON)
    log = logging.getLogger('latency')
    log.setLevel(logging.ERROR)   # the tiny checkpoint's drift alarms are no news here
    controller = LockstepController(policy, log, state_timeout=30.0)
    controller.on_event(EpisodeEvent(DEPLOYMENT_START, 0, fields=(
        ('task', {'horizon': h}),)))
    controller.activate(time.monotonic_ns())
    names, cost = list(task.joint_names), []
    walk = states(task, np.random.default_rng(0))
    t_next = time.perf_counter()
    for _ in range(max(1, round(seconds * rate / (h + 1)))):
        for k in range(h + 1):
            while time.perf_counter() < t_next:
                pass
            t_next += 1 / rate
            x, velocity, odometry = next(walk)
            start = time.perf_counter()
            if k:
                controller.on_reward(-1.0)
            controller.on_state(names, x, velocity, time.monotonic_ns(), odometry)
            controller.take_reports()
            cost.append(time.perf_counter() - start)
    controller.close()
    cost_ms = np.array(cost) * 1e3
    return {'p50_ms': float(np.percentile(cost_ms, 50)),
            'p99_ms': float(np.percentile(cost_ms, 99)), 'max_ms': float(cost_ms.max())}


def measure(responder: list[str], task: str, seconds: float, log: Path) -> dict:
    """Start `responder` (the policy node, or the echo), play the client against it, stop it
    with SIGINT: the client's samples per rate (and the responder's exit code as 'rc')."""
    process = subprocess.Popen(responder, stdout=open(log, 'a'), stderr=subprocess.STDOUT)
    try:
        out = subprocess.run([sys.executable, __file__, '--role', 'client', '--task', task,
                              '--seconds', str(seconds)], capture_output=True, text=True,
                             timeout=seconds * 4 + 300)
    finally:
        process.send_signal(signal.SIGINT)
        rc = process.wait(timeout=30)
    sys.stderr.write(out.stderr)
    if out.returncode != 0:
        raise SystemExit(f'client failed ({out.returncode}); responder log: {log}')
    return {**json.loads(out.stdout.strip().splitlines()[-1]), 'rc': rc}


def summarise(rounds: list[dict], rate: float) -> dict:
    """One responder's figures at one rate, every round's commands pooled (a gap lies within
    one round)."""
    import numpy as np
    latency, node, delivery = (np.concatenate([r[key] for r in rounds])
                               for key in ('latency_ms', 'node_ms', 'delivery_ms'))
    hops = {'to_command_publication': node, 'command_delivery': delivery,
            'client_dispatch': latency - node - delivery}
    worst = int(latency.argmax())  # which hop the slowest command lost its time in
    figures = {'p50_ms': float(np.percentile(latency, 50)),
               'p99_ms': float(np.percentile(latency, 99)), 'max_ms': float(latency.max()),
               'p99_ms_rounds': [float(np.percentile(r['latency_ms'], 99)) for r in rounds],
               'dropped': sum(r['dropped'] for r in rounds),
               'unpaired': sum(r['unpaired'] for r in rounds),
               'hops_ms': {name: {'p50': float(np.percentile(v, 50)),
                                  'p99': float(np.percentile(v, 99))}
                           for name, v in hops.items()},
               'worst_hops_ms': {name: float(v[worst]) for name, v in hops.items()}}
    if rate >= 500:
        # The node's command stream, as it published it; and as the client received it, which
        # adds the delivery and the client's own stalls.
        period_ms = 1e3 / rate
        gaps = np.concatenate([np.diff(r['node_ms']) for r in rounds])
        received = np.concatenate([np.diff(r['latency_ms']) for r in rounds])
        figures['longest_gap_periods'] = float(1 + gaps.max() / period_ms)
        figures['longest_gap_periods_received'] = float(1 + received.max() / period_ms)
        # Where in the episode (state 0 .. H-1) the 8 largest gaps ended: after the last
        # state is where the context worker encodes.
        slots = np.concatenate([r['slots'][1:] for r in rounds])
        figures['largest_gaps_at_state'] = slots[np.argsort(gaps)[-8:]].tolist()
    return figures


def run_task(task: str, checkpoint: Path, seconds: float, rounds: int, work: Path) -> dict:
    """Both backends and the floor on one task, interleaved: `rounds` rounds of each, the
    order rotated every round, so that a load that comes and goes falls on all three alike.
    The task's figures."""
    from cospa_core.policy.deployed import BACKENDS
    responders = {backend: [sys.executable, '-m', 'cospa_ros.policy_node', '--ros-args',
                            '-p', f'checkpoint:={checkpoint}', '-p', 'state_timeout:=30.0',
                            '-p', f'backend:={backend}'] for backend in BACKENDS}
    responders['floor'] = [sys.executable, __file__, '--role', 'echo', '--task', task]
    samples: dict[str, list[dict]] = {who: [] for who in responders}
    order = list(responders)
    for k in range(rounds):
        for who in order[k % len(order):] + order[:k % len(order)]:
            samples[who].append(measure(responders[who], task, seconds / rounds,
                                        work / f'{task}_{who}.log'))
            print(f'{task} round {k + 1}/{rounds}, {who}: exit {samples[who][-1]["rc"]}',
                  file=sys.stderr, flush=True)
    shown: dict = {'checkpoint': str(checkpoint), 'rounds': rounds, 'over_floor': {},
                   'meets_target': {}, 'controller': {}}
    for who, taken in samples.items():
        shown[who] = {rate: summarise([t[rate] for t in taken], float(rate[2:]))
                      for rate in ('hz50', 'hz500')}
    floor = shown['floor']
    for backend in BACKENDS:
        node = shown[backend]
        over = shown['over_floor'][backend] = {
            'hz50_p99': node['hz50']['p99_ms'] / floor['hz50']['p99_ms'],
            'hz500_p99': node['hz500']['p99_ms'] / floor['hz500']['p99_ms'],
            'hz500_longest_gap': (node['hz500']['longest_gap_periods']
                                  / floor['hz500']['longest_gap_periods'])}
        shown['meets_target'][backend] = (over['hz50_p99'] <= TARGET_OVER_FLOOR and
                                          node['hz50']['dropped'] == node['hz500']['dropped']
                                          == 0)
        shown['controller'][backend] = controller_cost(checkpoint, backend, 500.0,
                                                       min(seconds, 20.0))
    print(f'{task}: the floor (a bare echo node): ' + json.dumps(
        {rate: {k: f[k] for k in ('p50_ms', 'p99_ms', 'max_ms', 'dropped')}
         for rate, f in floor.items()}))
    print(f'{task}: policy node over the floor: {json.dumps(shown["over_floor"])}; meets '
          f'the target: {json.dumps(shown["meets_target"])}')
    print(f'{task}: controller alone: {json.dumps(shown["controller"])}')
    return shown


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--tasks', default='goal1d,ant_weight', help='comma-separated: goal1d '
                        '(a COSPA checkpoint) and/or ant_weight (policies/ant_weight)')
    parser.add_argument('--checkpoint', type=Path, help='goal1d COSPA checkpoint (default: '
                        'train a tiny one on random-command goal1d data first)')
    parser.add_argument('--seconds', type=float, default=60.0, help='per rate and responder')
    parser.add_argument('--rounds', type=int, default=3, help='rounds the seconds are split '
                        'into, the responders interleaved')
    parser.add_argument('--out', type=Path, default=REPO / 'results' / 'policy_latency.json')
    parser.add_argument('--domain', type=int, default=11, help='ROS_DOMAIN_ID of the run')
    parser.add_argument('--role', choices=('main', 'client', 'echo'), default='main',
                        help=argparse.SUPPRESS)
    parser.add_argument('--task', default='goal1d', help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.role == 'client':
        client(args.task, [50.0, 500.0], args.seconds)
        return
    if args.role == 'echo':
        echo(args.task)
        return
    rerun_in_own_netns(args.domain)
    conditions = (f'{" ".join(sys.argv)}, {time.strftime("%Y-%m-%d %H:%M")}, load average '
                  f'{os.getloadavg()[0]:.2f} at the start')
    work = Path(tempfile.mkdtemp(prefix='policy_latency_'))
    results = json.loads(args.out.read_text()) if args.out.exists() else {}
    for task in args.tasks.split(','):
        if task == 'goal1d':
            checkpoint = args.checkpoint or train_checkpoint(work / 'cospa')
        elif task == 'ant_weight':
            checkpoint = ANT
        else:
            raise SystemExit(f'--tasks: {task!r} is not goal1d or ant_weight')
        results[task] = run_task(task, checkpoint, args.seconds, args.rounds, work)
    results['conditions'] = conditions
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2) + '\n')
    print(f'wrote {args.out} (node logs in {work})')


if __name__ == '__main__':
    main()

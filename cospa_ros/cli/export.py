"""`cospa export`: a trained policy as an ONNX model, for a C++ controller (ros2_control) to run
at the robot's control rate; the graph and its metadata are cospa_core/policy/onnx_export.py.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from cospa_ros.cli.usage import UsageError, check_writable, positive_int

# The largest |difference| from the Python policy an export may show in its self-check: float64
# graphs agree to float32 rounding of the output; float32 ones differ by the accumulated
# rounding of the MLP (about 2e-5 on the Ant's commands in [-1, 1]).
TOLERANCE = {'float64': 1e-5, 'float32': 1e-3}
PRECISIONS = tuple(TOLERANCE)   # cospa_core.policy.onnx_export.PRECISIONS (the parser loads no JAX)

DESCRIPTION = """\
Write one seed of a trained policy (a <run>/checkpoints/<method> directory, or a behaviour
policy such as policies/ant_weight) as an ONNX model: the actor with its state normalisation
and the task's command map inside, so that a C++ controller turns the robot's observation into
the /commands values with ONNX Runtime alone, at 500 Hz to 1 kHz. The graph uses standard ONNX
operators (opset 17, IR version 8: ONNX Runtime 1.13 or later). After writing it the command
runs the model in ONNX Runtime beside the Python policy on 256 states and prints the largest
difference (exit 1 if it exceeds 1e-5; 1e-3 with --precision float32).

inputs (float32):
  observation    [batch, obs_dim]    Task.observation, unnormalised: what the policy node
                                     computes from /joint_states (and /odom, and the previous
                                     commands where the task observes them)
  episode_input  [batch, input_dim]  what the policy is conditioned on for this episode:
                                     COSPA: its predicted code (input_dim = the code's size),
                                       computed once per episode outside the graph (the policy
                                       node's "code only" mode) and held through the episode;
                                       before any, cospa.episode_input_default
                                     Oracle: z standardised over the schedule's support
                                     Blind, behaviour: nothing; input_dim is 0, feed an empty
                                       tensor of shape [batch, 0]
output (float32):
  command        [batch, act_dim]    the /commands values, in the joint order of
                                     cospa.joint_names and the task's units, clipped to its
                                     bounds: exactly task.command(policy.act(...)) of the
                                     deterministic policy (a behaviour policy's exploration
                                     noise is left out). No scaling or offset is left to do.

metadata (model.metadata_props, JSON unless text): cospa.joint_names, cospa.control_dt (s),
cospa.task, cospa.method, cospa.inputs and cospa.outputs (names, sizes, meaning),
cospa.episode_input, cospa.episode_input_default, cospa.command_map (offset, scale, lower,
upper per joint), cospa.safe_command (what a watchdog sends), cospa.cospa_version (of the
checkpoint), cospa.deterministic, cospa.exploration_noise_left_out, cospa.precision.

with ros2_control's ONNX policy controller (ros2_control_demos example 18, OnnxPolicyController):
  - export with --batch 1: the controller replaces a dynamic dimension by the observation's
    size, which fits a 1-D input only;
  - its ObservationFormatter builds the Open Duck Mini's observation: replace it with the
    task's (cospa.inputs says its size; Task.observation is the definition);
  - it runs models of one input: pass the second tensor too, episode_input (a COSPA code,
    updated once per episode; an empty [1, 0] tensor for Blind or a behaviour policy);
  - the output is already the joint command: set action_scale to 1 with no default offset
    (or bypass ActionProcessor); keep its rate and position limits as a safety net;
  - set controller_manager's update_rate (and training_control_period) to 1 / cospa.control_dt;
  - run the policy node beside it with -p code_only:=true -p control_rate:=<1 / control_dt>:
    it publishes each episode's code on /cospa/predicted_code (docs/ros2_control.md).
"""

EPILOG = """\
examples:
  cospa export runs/mine/checkpoints/cospa -o cospa.onnx
  cospa export policies/ant_weight -o ant.onnx --batch 1
"""


def cmd_export(args: argparse.Namespace) -> int:
    """Export a checkpoint as ONNX, check it against the Python policy, print the summary."""
    from cospa_core.policy.deployed import load_policy
    from cospa_core.policy.onnx_export import ExportError, export_policy, parity
    from cospa_ros.contract import POINT_MASS_STEP_NS
    from cospa_ros.shipped import resolve
    check_writable(args.out, '-o', folder=False)
    checkpoint = resolve(args.checkpoint)
    policy = load_policy(checkpoint, seed=args.seed)
    task = policy.task
    # The point masses have no time step of their own: the simulator node's step.
    control_dt = float(getattr(task, 'control_dt', POINT_MASS_STEP_NS / 1e9))
    try:
        model = export_policy(policy, control_dt, args.batch, args.seed, args.precision)
    except ExportError as error:
        raise UsageError(f'{checkpoint}: {error}') from None
    try:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_bytes(model.SerializeToString())
    except OSError as error:
        raise UsageError(f'-o {args.out}: cannot be written ({error.strerror})') from None
    difference = parity(policy, model)
    rows = args.batch or 'batch'
    print(f'wrote {args.out}: {policy.method} policy for {task.name} (seed {args.seed}), '
          f'observation [{rows}, {task.obs_dim}] + episode_input [{rows}, {policy.input_dim}] '
          f'-> command [{rows}, {task.act_dim}] ({", ".join(task.joint_names)}), control '
          f'period {control_dt:g} s, {args.precision}')
    print(f'checked in ONNX Runtime: largest difference from the Python policy '
          f'{difference:.2g} over 256 states')
    if not difference <= TOLERANCE[args.precision]:
        print(f'cospa export: the model differs from the policy by {difference:.3g}, more than '
              f'{TOLERANCE[args.precision]:g}; do not deploy it (please report it)',
              file=sys.stderr)
        return 1
    return 0


def register(commands: argparse._SubParsersAction) -> None:
    """Add `export` to the top-level commands."""
    export = commands.add_parser(
        'export', help='write a policy as ONNX for a C++ controller (ros2_control)',
        description=DESCRIPTION, epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter)
    export.add_argument('checkpoint', type=Path,
                        help='a <run>/checkpoints/<method> directory or a behaviour policy')
    export.add_argument('-o', '--out', type=Path, required=True, help='the .onnx file to write')
    export.add_argument('--seed', type=int, default=0,
                        help='which of the checkpoint\'s seeds (an index). Default: %(default)s')
    export.add_argument('--batch', type=positive_int,
                        help='a fixed batch size (1 for a controller of one robot). Default: any')
    export.add_argument('--precision', choices=PRECISIONS, default=PRECISIONS[0],
                        help='what the graph computes in (inputs and output stay float32): '
                             'float64, as the Python policy does, or float32 for an execution '
                             'provider without float64. Default: %(default)s')
    export.set_defaults(func=cmd_export)

"""The `cospa` command: its parser, each command group added by its own module, and `main`.

demo, train, run: cospa_ros/cli/train.py; report, evaluate, behaviour, export: a module each;
bags and cache: cospa_ros/cli/bags.py; launch: cospa_ros/cli/launch.py. What they share (the
usage error, the argument types, the checks of outputs and tasks, how errors are printed) is
cospa_ros/cli/usage.py.
"""
from __future__ import annotations

import argparse

from cospa_ros.cli import bags, behaviour, evaluate, export, launch, report, train, usage

EPILOG = """\
typical use:
  cospa demo                              train on the shipped archive, print the results table
  cospa bags inspect bags/goal2d          what is in an archive
  cospa bags validate my_archive/         check an archive before training (exit 2 on problems)
  cospa train --bags my_archive/ --out runs/mine
  cospa train --bags behaviour_archive/ --bags policy_archive/   retrain on the policy's own
  cospa evaluate runs/mine/checkpoints/cospa --closed-loop
  cospa behaviour --task goal1d --out policies/goal1d_behaviour   a policy to record with
  cospa export runs/mine/checkpoints/cospa -o cospa.onnx   for a C++ (ros2_control) controller
  cospa run --task wind2d --seeds 5       generate data in-process and train (benchmarks)
  cospa bags generate --task goal1d --out my_bags/goal1d --deployments 200
"""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog='cospa', formatter_class=argparse.RawDescriptionHelpFormatter, epilog=EPILOG,
        description='COSPA: offline RL for robots whose dynamics drift between deployments. '
                    'Learns a code of each episode\'s hidden parameter from recorded deployments '
                    '(contrastive predictive coding), a predictor of the next episode\'s code, '
                    'and a TD3+BC policy conditioned on it.')
    commands = parser.add_subparsers(dest='command', required=True, metavar='COMMAND')
    train.register_demo(commands)
    train.register_train(commands)
    report.register(commands)
    train.register_run(commands)
    evaluate.register(commands)
    behaviour.register(commands)
    export.register(commands)
    bags.register(commands)
    launch.register(commands)
    bags.register_cache(commands)
    return parser


def main(argv: list[str] | None = None) -> int:
    """`cospa COMMAND ...`: the command's exit code (2 for a usage error, said in one line)."""
    return usage.run(build_parser().parse_args(argv))

"""`cospa report`: every run under a folder on one self-contained HTML page."""
from __future__ import annotations

import argparse
from pathlib import Path

from cospa_ros.cli.usage import UsageError, check_writable


def cmd_report(args: argparse.Namespace) -> int:
    """Write every run under RUNS_DIR into one self-contained HTML page."""
    from cospa_core.analysis.html_report import write_report
    check_writable(args.out, '-o', folder=False)
    try:
        out = write_report(args.runs, args.out)
    except ValueError as error:
        raise UsageError(str(error)) from None
    print(f'wrote {out}')
    return 0


def register(commands: argparse._SubParsersAction) -> None:
    """Add `report` to the top-level commands."""
    report = commands.add_parser(
        'report', help='one HTML page of every run under a folder',
        description='Gather every run at or under RUNS_DIR (a folder with a metrics.json, as '
                    '`cospa train`, `demo` and `run` write) into one self-contained HTML page: '
                    'per run, the returns beside the paper\'s figures, the training diagnostics '
                    'that need no z, failed seeds, and its plots (learning curves, losses, the '
                    'codes). The page makes no network request.',
        epilog='example: cospa report runs/ -o report.html')
    report.add_argument('runs', type=Path, metavar='RUNS_DIR')
    report.add_argument('-o', '--out', type=Path, default=Path('report.html'),
                        help='the page to write. Default: %(default)s')
    report.set_defaults(func=cmd_report)

"""`cospa`: record, check, train and evaluate COSPA from the command line.

Run `cospa <command> --help` for each command's options. The parser and `main` are in
cospa_ros/cli/parser.py, each command group in a module of its own. No module of this package
imports `cospa_ros.cli` itself (only its modules), so `main` here loads the parser when called.
"""
from __future__ import annotations


def main(argv: list[str] | None = None) -> int:
    """`cospa COMMAND ...` (the console script): cospa_ros.cli.parser.main."""
    from cospa_ros.cli.parser import main as cospa
    return cospa(argv)

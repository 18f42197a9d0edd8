"""`python -m cospa_ros.cli COMMAND ...`: the same as `cospa COMMAND ...`."""
import sys

from cospa_ros.cli.parser import main

if __name__ == '__main__':
    sys.exit(main())

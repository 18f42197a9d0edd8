"""Deployment arrays <-> a bag archive: one rosbag2 bag (mcap, zstd chunks) per deployment.

The format is documented in docs/bag-format.md. One module per concept, as rosbags is laid out:

- `cdr`: CDR layouts, so that whole topics are read and written as numpy arrays;
- `writer`: a deployment's bag (MCAP chunks with CRCs, metadata.yaml), and
  `write_deployments` / `write_robot_deployments` for deployments generated in process;
- `storage`: the one place where a bag's bytes are read, and salvage of a cut-off bag;
- `checks`: the problems a bag can have, the one way to report them (`Problems`) and the one
  place they become a BagError (`strict`), and the episode windows;
- `decode`: a bag's topics decoded into arrays, in bulk or message by message;
- `realtime`: a realtime deployment's episodes, by the pairing rule of cospa_ros.pairing;
- `bag`: one bag decoded and checked, through the task's own functions of the messages;
- `archive`: an archive read and checked as a whole (`read_archive`, `validate_archive`,
  and `check_archive`, which also returns the salvage notes);
- `cache`: decoded archives, kept between runs (compiled programs are kept by
  cospa_ros.user_cache; `cache.clear` empties both);
- `inspection`: what an archive holds (`cospa bags inspect`).
"""
from cospa_ros.bag_format.archive import (
    ArchiveData,
    check_archive,
    find_bags,
    read_archive,
    task_difference,
    validate_archive,
)
from cospa_ros.bag_format.checks import BagError, BagProblem
from cospa_ros.bag_format.inspection import format_inspection, inspect_archive
from cospa_ros.bag_format.writer import (
    DeploymentBagWriter,
    write_deployments,
    write_robot_deployments,
)

__all__ = ['ArchiveData', 'BagError', 'BagProblem', 'DeploymentBagWriter', 'check_archive',
           'find_bags',
           'format_inspection', 'inspect_archive', 'read_archive', 'task_difference',
           'validate_archive', 'write_deployments', 'write_robot_deployments']

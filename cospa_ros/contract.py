"""The graph and bag contract: topic names, message types and episode events.

Every node and the bag format use these names, so that a deployment recorded from a robot,
from a simulator node, or written by the fast in-process path reads back the same way.

A deployment's `timing` (in its deployment_start) says how its streams line up. `lockstep`
(a simulator that steps on each command; the default): within an episode of H steps the robot
publishes H+1 states (s_0 .. s_H), H commands (a_0 .. a_{H-1}) and H rewards; the k-th reward
is for the k-th command. `realtime` (a robot, or a simulator on its own clock): states,
commands and rewards come at their own rates, and docs/bag-format.md's pairing rule turns
them into transitions at the control period. The policy node publishes, with each command,
the stamp of the state it acted on (COMMAND_STAMP_TOPIC), which makes the pairing exact.
"""
from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass

# 2 added /odom (nav_msgs/Odometry, for a floating base), JointState velocities for the legged
# robots, and bags without /reward where the task computes its reward from the states. 3 added
# realtime deployments (`timing`) and the command stamps. 4 made each MCAP message's publish time
# its DDS source timestamp, as rosbag2 writes it, by which a command and its stamp pair. Older bags
# read unchanged.
FORMAT_VERSION = '4'
READABLE_FORMAT_VERSIONS = ('1', '2', '3', '4')

JOINT_STATES_TOPIC = '/joint_states'
COMMANDS_TOPIC = '/commands'
REWARD_TOPIC = '/reward'
EPISODE_TOPIC = '/cospa/episode'
CLOCK_TOPIC = '/clock'
ODOMETRY_TOPIC = '/odom'   # a floating base's pose and twist, beside each JointState
# std_msgs/Header published with each command: its stamp is the header.stamp of the JointState
# the command was computed from (zero for a command that answered no state: the safe command).
COMMAND_STAMP_TOPIC = '/cospa/command_stamp'
# What a header.stamp must be: the bag reader refuses stamps that are zero or do not increase
# (bag_format.checks), and the policy node warns of them as they come.
STAMP_RULE = ('stamp each message with the time its state was sampled (the driver\'s clock, sim '
              'time in simulation; a stamp pairs commands and odometry with their state) and '
              'keep one clock per deployment')

# The policy node's monitoring topics (not recorded in bags).
PREDICTED_CODE_TOPIC = '/cospa/predicted_code'   # std_msgs/Float64MultiArray, once per episode
EPISODE_RETURN_TOPIC = '/cospa/episode_return'   # std_msgs/Float64, each finished episode
ESTOP_TOPIC = '/cospa/estop'                     # std_msgs/Bool (True latches) and std_srvs/Trigger
DIAGNOSTICS_TOPIC = '/diagnostics'               # diagnostic_msgs/DiagnosticArray (ROS standard)

JOINT_STATE_TYPE = 'sensor_msgs/msg/JointState'
COMMANDS_TYPE = 'std_msgs/msg/Float64MultiArray'
REWARD_TYPE = 'std_msgs/msg/Float64'
EPISODE_TYPE = 'std_msgs/msg/String'
ODOMETRY_TYPE = 'nav_msgs/msg/Odometry'
COMMAND_STAMP_TYPE = 'std_msgs/msg/Header'

TIMING_LOCKSTEP = 'lockstep'   # a deployment_start without `timing` is lockstep
TIMING_REALTIME = 'realtime'
TIMINGS = (TIMING_LOCKSTEP, TIMING_REALTIME)

TOPIC_TYPES = {  # every recorded topic
    JOINT_STATES_TOPIC: JOINT_STATE_TYPE,
    COMMANDS_TOPIC: COMMANDS_TYPE,
    REWARD_TOPIC: REWARD_TYPE,
    EPISODE_TOPIC: EPISODE_TYPE,
    ODOMETRY_TOPIC: ODOMETRY_TYPE,
    COMMAND_STAMP_TOPIC: COMMAND_STAMP_TYPE,   # optional: a bag without it pairs by time
}
STEP_TOPICS = (JOINT_STATES_TOPIC, COMMANDS_TOPIC, REWARD_TOPIC,  # s_t, a_t, r_t of each step
               ODOMETRY_TOPIC)                                   # and s_t's base, if floating
STATE_TOPICS = (JOINT_STATES_TOPIC, ODOMETRY_TOPIC)  # one message per state (lockstep: H+1)


def recorded_topics(odometry: bool, command_stamps: bool = False) -> dict[str, str]:
    """The topics (and types) a bag of a task records: /odom for a floating base only, and the
    command stamps where a policy node may send them (the logger's bags; a bag written in
    process has none)."""
    return {t: m for t, m in TOPIC_TYPES.items()
            if (odometry or t != ODOMETRY_TOPIC) and (command_stamps or t != COMMAND_STAMP_TOPIC)}

# QoS of the contract topics, all reliable: a lost state or command stalls a lockstep simulator
# and a lost message breaks a bag's episode. The episode topic is also transient_local, so that
# a logger started late still receives the deployment_start of the running deployment.
DATA_DEPTH = 1000     # states, commands and rewards: 500 Hz bursts while a bag flushes a chunk
EPISODE_DEPTH = 100   # latched episode events

# Custom metadata of each bag (rosbag2 custom_data, string values).
META_FORMAT_VERSION = 'cospa.format_version'
META_TASK = 'cospa.task'                  # JSON of cospa_core.tasks.registry.task_to_dict
META_JOINT_NAMES = 'cospa.joint_names'    # JSON list, the order of states and commands
META_DEPLOYMENT_ID = 'cospa.deployment_id'
META_HIDDEN_RECORDED = 'cospa.hidden_recorded'  # 'true' in simulation only

# Sim time per step of a point mass (the paper's tasks have no time step), in the stamps the
# simulator node and the in-process writer give.
POINT_MASS_STEP_NS = 20_000_000


def control_period(task: object) -> float:
    """Seconds a task's policy was trained to command at: a legged or YAML robot's
    `control_dt`, a point mass's step."""
    return float(getattr(task, 'control_dt', POINT_MASS_STEP_NS / 1e9))

# One bag per deployment, named by its id: five digits keep an archive's bags in order.
MAX_DEPLOYMENT_ID = 99_999


def bag_name(deployment: int) -> str:
    """The folder name of a deployment's bag in its archive."""
    return f'deployment_{deployment:05d}'


# Episode events, sent as JSON in std_msgs/String on EPISODE_TOPIC.
DEPLOYMENT_START = 'deployment_start'  # {deployment, task, joint_names, hidden_recorded?, timing?}
EPISODE_START = 'episode_start'        # {deployment, episode, hidden?}  (hidden: sim only)
EPISODE_END = 'episode_end'            # {deployment, episode, steps}
DEPLOYMENT_END = 'deployment_end'      # {deployment, episodes}
EVENTS = (DEPLOYMENT_START, EPISODE_START, EPISODE_END, DEPLOYMENT_END)
FIELD_TYPES = {'task': dict, 'joint_names': list, 'steps': int, 'episodes': int, 'timing': str}
FIELD_NAMES = {dict: 'object', list: 'array', int: 'integer', str: 'string'}


@dataclass(frozen=True)
class EpisodeEvent:
    """One message of the episode-event topic."""

    event: str
    deployment: int
    episode: int = -1
    fields: tuple[tuple[str, object], ...] = ()

    def to_json(self) -> str:
        body = {'event': self.event, 'deployment': self.deployment, **dict(self.fields)}
        if self.episode >= 0:
            body['episode'] = self.episode
        return json.dumps(body, sort_keys=True)

    @staticmethod
    def from_json(text: str) -> EpisodeEvent:
        """Parse an event; raises ValueError with the reason when it is not one, so that a
        foreign publisher's message is refused here and never reaches a node's callbacks."""
        try:
            body = json.loads(text)
            if not isinstance(body, dict):
                raise TypeError('not a JSON object')
            event, deployment = body.pop('event'), body.pop('deployment')
            episode = body.pop('episode', -1)
        except (ValueError, KeyError, TypeError, AttributeError) as error:
            raise ValueError(f'not a cospa episode event ({error}): {text[:80]!r}') from None
        if event not in EVENTS:
            raise ValueError(f'unknown episode event {event!r}; expected one of {EVENTS}')
        for name, value in (('deployment', deployment), ('episode', episode),
                            *((n, body[n]) for n in FIELD_TYPES if n in body)):
            kind = FIELD_TYPES.get(name, int)
            if not isinstance(value, kind) or isinstance(value, bool):
                raise ValueError(f'{event}: {name} must be a JSON {FIELD_NAMES[kind]}, not '
                                 f'{value!r:.40}')
        if body.get('timing', TIMING_LOCKSTEP) not in TIMINGS:
            raise ValueError(f'{event}: timing {body["timing"]!r} is not one of {TIMINGS}')
        return EpisodeEvent(event, deployment, episode, tuple(sorted(body.items())))

    def get(self, name: str, default: object = None) -> object:
        """A field beyond deployment and episode (task, hidden, steps, ...), or `default`."""
        return dict(self.fields).get(name, default)


# A deployment's own task fields, which a variant of the policy's task may change; every other
# field (the robot or dynamics, its drift, joints, control step, command scale) it shares with
# the policy that drives it.
DEPLOYMENT_TASK_FIELDS = ('name', 'horizon', 'episodes_per_deployment', 'schedule', 'defaults',
                          'reward', 'termination')


def deployment_mismatch(start: EpisodeEvent, task: dict, joint_names: Sequence[str]
                        ) -> str | None:
    """What a deployment_start says that a policy of `task` (its dict, `task_to_dict`) cannot
    drive as trained: another robot or drift (a field beyond DEPLOYMENT_TASK_FIELDS that
    differs), or joint names without some of `joint_names` (each state is then dropped). The
    fields a deployment leaves out are not compared."""
    problems = []
    theirs = start.get('task')
    if isinstance(theirs, dict) and (differ := [
            f'{k} {theirs[k]!r:.60} vs {task.get(k)!r:.60}' for k in sorted(theirs)
            if k not in DEPLOYMENT_TASK_FIELDS and theirs[k] != task.get(k)]):
        problems.append(f'runs task {theirs.get("name")!r}, unlike the policy\'s '
                        f'{task.get("name")!r} in {", ".join(differ)}')
    names = start.get('joint_names')
    if isinstance(names, list) and (missing := [n for n in joint_names if n not in names]):
        problems.append(f'names joints {names}, without the task\'s {missing}: every state will '
                        'be dropped (remap the driver\'s names, or use a checkpoint of this '
                        'robot)')
    if not problems:
        return None
    return f'deployment {start.deployment} ' + '; it '.join(problems)

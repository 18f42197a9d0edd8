"""A trained policy as an ONNX graph that a C++ controller runs (`cospa export`); ROS-free.

The graph is the deployed policy's step, end to end: the observation and the episode input in,
the /commands values out, exactly `task.command(DeployedPolicy.act(obs, episode_input))` for a
deterministic policy (a behaviour policy's exploration noise is left out):

    state   = concat(observation, episode_input)              [batch, obs_dim + input_dim]
    x       = (state - state_norm.mean) / state_norm.std      (where the checkpoint has one)
    x       = relu(x @ W_i + b_i)                             each hidden layer
    u       = tanh(x @ W_out + b_out), a NaN replaced by 0    the action in [-1, 1]
    command = min(max(offset + scale * u, lower), upper)      per joint, the task's units

The last line is the task's command map (`Task.command` of the action max_action * u) written
as one affine map and clip per joint: the point masses and the Ant clip the action itself,
Barkour sends home + 0.3 a clipped to its joint bounds, a YAML robot maps [-1, 1] linearly onto
each joint's [lower, upper]. A task whose map is not of that form is refused (ExportError).

The graph uses the standard ONNX domain only (opset 17, IR version 8: any ONNX Runtime since
1.13 loads it). It is built with `onnx.helper` from the checkpoint's arrays, no tracing: the
actor is an MLP (cospa_core.policy.actor is its one forward pass, and this is that pass again).

An episode input of width 0 (Blind, a behaviour policy) is still the graph's second input, of
shape [batch, 0]: feed an empty float tensor (in C++, `Ort::Value::CreateTensor<float>(info,
nullptr, 0, shape, 2)` with shape {1, 0}). Every input and output keeps its name and rank for
every method, so one controller serves them all, and the metadata (`cospa.*` keys of
model.metadata_props, JSON values) says what each is.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from cospa_core import __version__
from cospa_core.policy.actor import actor_layers
from cospa_core.policy.deployed import DeployedPolicy
from cospa_core.tasks.interface import Task
from cospa_core.tasks.registry import task_to_dict

FORMAT = 'cospa_onnx_policy'
FORMAT_VERSION = 1
OPSET = 17
IR_VERSION = 8
OBSERVATION, EPISODE_INPUT, COMMAND = 'observation', 'episode_input', 'command'
UNIT_ACTION = 'unit_action'   # the tanh output, a NaN replaced by 0
TANH_OUTPUT = 'tanh'          # the tanh output as computed (what onnx_backend reads)
PRECISIONS = ('float64', 'float32')   # what the graph computes in; its inputs, output float32
META = 'cospa.'   # the prefix of every metadata key, as in the bags' custom metadata
# Metadata values that are plain text; every other value is JSON (numbers, lists, objects).
TEXT_KEYS = ('format', 'cospa_version', 'exported_by', 'method', 'kind', 'task_name',
             'episode_input')


class ExportError(ValueError):
    """A policy or task that this exporter cannot write as a graph, and why."""


@dataclass(frozen=True)
class CommandMap:
    """A task's command map as command = clip(offset + scale * u, lower, upper) per joint,
    u = the actor's tanh output in [-1, 1] (the policy's action is max_action * u)."""

    offset: np.ndarray
    scale: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    formula: str

    def __call__(self, unit_action: np.ndarray) -> np.ndarray:
        return np.clip(self.offset + self.scale * np.asarray(unit_action, np.float64),
                       self.lower, self.upper)

    def to_dict(self) -> dict[str, Any]:
        return {'formula': self.formula, 'u': 'the tanh output, in [-1, 1]',
                **{name: getattr(self, name).tolist()
                   for name in ('offset', 'scale', 'lower', 'upper')}}


def _task_command_map(task: Task) -> CommandMap:
    """The map each known task's `command` implements (cospa_core/tasks), or ExportError."""
    from cospa_core.tasks import legged
    from cospa_core.tasks.point_mass import PointMassTask
    from cospa_core.tasks.robot import RobotTask
    m, n = float(task.max_action), task.act_dim
    full = np.full(n, m)
    if isinstance(task, PointMassTask) or (isinstance(task, legged.MujocoTask)
                                           and task.robot == 'ant'):
        what = 'displacement per step' if isinstance(task, PointMassTask) else 'motor control'
        return CommandMap(np.zeros(n), full, -full, full,
                          f'the action itself ({what}): max_action * u, within +-max_action')
    if isinstance(task, legged.MujocoTask) and task.robot == 'barkour':
        return CommandMap(np.asarray(legged.BARKOUR_HOME, np.float64),
                          legged.BARKOUR_ACTION_SCALE * full,
                          np.asarray(legged.BARKOUR_LOWER, np.float64),
                          np.asarray(legged.BARKOUR_UPPER, np.float64),
                          f'joint position targets (rad): home + {legged.BARKOUR_ACTION_SCALE:g} '
                          'a, clipped to the joint bounds')
    if isinstance(task, RobotTask):
        lower, upper = np.asarray(task.lower, np.float64), np.asarray(task.upper, np.float64)
        return CommandMap((lower + upper) / 2, m * (upper - lower) / 2, lower, upper,
                          f'{task.command_mode} commands: lower + (a + 1) / 2 (upper - lower) '
                          'per joint, a in [-1, 1]')
    raise ExportError(f'task {task.name!r} ({type(task).__name__}): its command map is not one '
                      'this exporter knows to be a per-joint affine map and clip, which is all '
                      'an exported graph holds; add it to cospa_core/policy/onnx_export.py')


def command_map(task: Task, probes: int = 256) -> CommandMap:
    """The task's command map, checked against `task.command` itself at the corners, the
    centre and `probes` random actions: ExportError if they differ (the map is not affine
    and clipped per joint, or the task's code changed)."""
    cmap = _task_command_map(task)
    n = task.act_dim
    rng = np.random.default_rng(0)
    units = np.concatenate([np.zeros((1, n)), np.eye(n), -np.eye(n), np.ones((1, n)),
                            -np.ones((1, n)), rng.uniform(-1, 1, (probes, n))])
    wanted = np.stack([np.asarray(task.command(task.max_action * u), np.float64)
                       for u in units])
    error = float(np.max(np.abs(wanted - cmap(units)), initial=0.0))
    if not error <= 1e-9 * (1.0 + float(np.max(np.abs(wanted), initial=0.0))):
        raise ExportError(f'task {task.name!r}: its commands differ from the per-joint affine '
                          f'map and clip "{cmap.formula}" by up to {error:.3g}; a graph cannot '
                          'hold this command map')
    return cmap


def episode_input_doc(policy: DeployedPolicy) -> str:
    """What the graph's second input is for this policy's method, in words."""
    if policy.input_dim == 0:
        return (f'none: a {policy.method} policy is blind to z, so the input is 0 wide; feed '
                'an empty float tensor of shape [batch, 0]')
    if policy.uses_context:
        return (f"COSPA's predicted code of the coming episode: {policy.input_dim} floats, "
                f'standardised, the predictor\'s forecast from the codes of the latest '
                f'{policy.n_context} episodes (DeployedPolicy.predict). It is computed once '
                'per episode outside this graph, by the policy node\'s "code only" mode '
                '(on /cospa/predicted_code at each episode\'s start: docs/ros2_control.md), and '
                'held for the whole episode; before any episode has been coded, '
                f'{META}episode_input_default (the forecast from no codes)')
    support = policy.task.schedule.support()
    noisy = ', a noisy z in training' if policy.method == 'noisy_oracle' else ''
    return (f"the episode's hidden parameter z standardised over the schedule's support{noisy}:"
            f' (z - {support.mean():.9g}) / {support.std() + 1e-6:.9g} '
            f'(DeployedPolicy.oracle_input); {META}episode_input_default before z is known')


def episode_input_default(policy: DeployedPolicy) -> np.ndarray:
    """The episode input before any is known: COSPA's forecast from no codes, else zeros."""
    if policy.uses_context:
        return np.asarray(policy.predict(np.zeros((0, policy.latent_dim))), np.float64)
    return np.asarray(policy.fallback_input(), np.float64)


def _graph(policy: DeployedPolicy, cmap: CommandMap, batch: int | None,
           precision: str) -> onnx.GraphProto:
    """The graph of the module docstring, its weights initializers of `precision`."""
    if precision not in PRECISIONS:
        raise ExportError(f'precision {precision!r}: choose one of {", ".join(PRECISIONS)}')
    dtype = np.float64 if precision == 'float64' else np.float32
    nodes: list[onnx.NodeProto] = []
    weights: list[onnx.TensorProto] = []

    def constant(name: str, value: Any) -> str:
        weights.append(numpy_helper.from_array(np.asarray(value, dtype), name))
        return name

    def node(op: str, inputs: list[str], name: str, **attributes: Any) -> str:
        nodes.append(helper.make_node(op, inputs, [name], name=name, **attributes))
        return name

    rows = 'batch' if batch is None else batch
    task, width = policy.task, policy.task.obs_dim + policy.input_dim
    x = node('Concat', [OBSERVATION, EPISODE_INPUT], 'state', axis=1)
    if dtype == np.float64:
        x = node('Cast', [x], 'state_float64', to=TensorProto.DOUBLE)
    norm = policy.arrays.get('state_norm')
    if norm is not None:
        mean, std = np.asarray(norm['mean']), np.asarray(norm['std'])
        if mean.shape != (width,) or std.shape != (width,):
            raise ExportError(f'its state normaliser is {mean.shape} wide, the policy\'s state '
                              f'(observation and episode input) {width}')
        x = node('Div', [node('Sub', [x, constant('state_mean', mean)], 'centred'),
                         constant('state_std', std)], 'normalised')
    layers = actor_layers(policy.arrays['actor'])
    for i, (kernel, bias) in enumerate(layers):
        pre = node('Add', [node('MatMul', [x, constant(f'kernel_{i}', kernel)], f'matmul_{i}'),
                           constant(f'bias_{i}', bias)], f'linear_{i}')
        x = node('Relu', [pre], f'hidden_{i}') if i < len(layers) - 1 else pre
    unit = node('Where', [node('IsNaN', [node('Tanh', [x], TANH_OUTPUT)], 'is_nan'),
                          constant('zero', 0.0), TANH_OUTPUT], UNIT_ACTION)
    affine = node('Add', [node('Mul', [unit, constant('command_scale', cmap.scale)], 'scaled'),
                          constant('command_offset', cmap.offset)], 'affine')
    low = node('Max', [affine, constant('command_lower', cmap.lower)], 'above_lower')
    if dtype == np.float64:
        low = node('Cast', [node('Min', [low, constant('command_upper', cmap.upper)],
                                 'clipped')], COMMAND, to=TensorProto.FLOAT)
    else:
        node('Min', [low, constant('command_upper', cmap.upper)], COMMAND)
    return helper.make_graph(
        nodes, f'cospa_{policy.method}_{task.name}',
        [helper.make_tensor_value_info(OBSERVATION, TensorProto.FLOAT, [rows, task.obs_dim]),
         helper.make_tensor_value_info(EPISODE_INPUT, TensorProto.FLOAT, [rows, policy.input_dim])],
        [helper.make_tensor_value_info(COMMAND, TensorProto.FLOAT, [rows, task.act_dim])],
        weights)


def export_policy(policy: DeployedPolicy, control_dt: float, batch: int | None = None,
                  seed: int = 0, precision: str = 'float64') -> onnx.ModelProto:
    """The ONNX model of one seed (`seed`, the index it was loaded with) of `policy`, its
    metadata filled in; `control_dt` is the task's control period in seconds, `batch` a fixed
    batch size (None: any)."""
    task, meta = policy.task, policy.meta
    width = np.shape(actor_layers(policy.arrays['actor'])[0][0])[0]
    if width != task.obs_dim + policy.input_dim:
        raise ExportError(f'its actor takes {width} inputs, the observation and episode input '
                          f'are {task.obs_dim} + {policy.input_dim}')
    cmap = command_map(task)
    model = helper.make_model(_graph(policy, cmap, batch, precision),
                              opset_imports=[helper.make_opsetid('', OPSET)],
                              ir_version=IR_VERSION, producer_name='cospa',
                              producer_version=__version__,
                              doc_string=f'cospa {policy.method} policy for {task.name}: '
                                         f'{OBSERVATION} and {EPISODE_INPUT} in, {COMMAND} '
                                         'out (the /commands values); see the cospa.* metadata')
    noise = float(meta.get('expl_noise', 0.0))
    values: dict[str, Any] = {
        'format': FORMAT, 'format_version': FORMAT_VERSION,
        'cospa_version': str(meta.get('cospa_version', 'unknown')), 'exported_by': __version__,
        'method': policy.method, 'kind': meta.get('kind'), 'seed': int(meta['seeds'][seed]),
        'task': task_to_dict(task), 'task_name': task.name,
        'joint_names': list(task.joint_names), 'control_dt': float(control_dt),
        'inputs': [{'name': OBSERVATION, 'size': task.obs_dim, 'what':
                    f'the observation of {task.name} (Task.observation of the latest '
                    f'{task.history} state(s) and commands), unnormalised'},
                   {'name': EPISODE_INPUT, 'size': policy.input_dim,
                    'what': episode_input_doc(policy)}],
        'outputs': [{'name': COMMAND, 'size': task.act_dim, 'what': '/commands values in the '
                     'joint order of joint_names and the task\'s units, clipped to its bounds'}],
        'episode_input': episode_input_doc(policy),
        'episode_input_default': episode_input_default(policy).tolist(),
        'command_map': cmap.to_dict(), 'max_action': float(task.max_action),
        'safe_command': np.asarray(task.safe_command, np.float64).tolist(),
        'deterministic': True, 'precision': precision,
        'exploration_noise_left_out': noise,
        'checkpoint_arrays_sha256': meta.get('arrays_sha256'),
    }
    helper.set_model_props(model, {META + key: value if key in TEXT_KEYS else json.dumps(value)
                                   for key, value in values.items()})
    onnx.checker.check_model(model, full_check=True)
    return model


def read_metadata(model: onnx.ModelProto | Path | str) -> dict[str, Any]:
    """The `cospa.*` metadata of an exported model (or its file), each value decoded: the
    prefix dropped, JSON values parsed (TEXT_KEYS are text)."""
    if not isinstance(model, onnx.ModelProto):
        model = onnx.load(str(model))
    out: dict[str, Any] = {}
    for prop in model.metadata_props:
        if prop.key.startswith(META):
            key = prop.key[len(META):]
            out[key] = prop.value if key in TEXT_KEYS else json.loads(prop.value)
    return out


def sample_states(policy: DeployedPolicy, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """`n` float32 (observation, episode input) pairs to compare the graph with the policy on:
    within two standard deviations of the training states where the checkpoint has a state
    normaliser; else unit normal draws scaled by 0.1, 1 or 5 (an Ant's velocities)."""
    rng = np.random.default_rng(seed)
    width = policy.task.obs_dim + policy.input_dim
    norm = policy.arrays.get('state_norm')
    if norm is None:
        state = rng.standard_normal((n, width)) * rng.choice([0.1, 1.0, 5.0], (n, 1))
    else:
        state = (np.asarray(norm['mean'], np.float64) + 2.0 * np.asarray(norm['std'], np.float64)
                 * rng.standard_normal((n, width)))
    state = state.astype(np.float32)
    return state[:, :policy.task.obs_dim], state[:, policy.task.obs_dim:]


def reference_commands(policy: DeployedPolicy, obs: np.ndarray,
                       episode_inputs: np.ndarray) -> np.ndarray:
    """What the Python policy commands, deterministic: task.command(act(obs, input)) per
    state, the exploration noise off."""
    noise, policy.noise_std = policy.noise_std, 0.0
    try:
        return np.stack([policy.task.command(policy.act(o, i))
                         for o, i in zip(obs, episode_inputs, strict=True)])
    finally:
        policy.noise_std = noise


def model_batch(model: onnx.ModelProto) -> int | None:
    """The model's fixed batch size, or None where any batch goes."""
    return model.graph.input[0].type.tensor_type.shape.dim[0].dim_value or None


def run_model(model: onnx.ModelProto, obs: np.ndarray, episode_inputs: np.ndarray) -> np.ndarray:
    """The model's commands for a batch of states, in ONNX Runtime on the CPU."""
    import onnxruntime
    options = onnxruntime.SessionOptions()
    options.intra_op_num_threads = 1
    session = onnxruntime.InferenceSession(model.SerializeToString(), options,
                                           providers=['CPUExecutionProvider'])
    batch = model_batch(model) or len(obs)
    if len(obs) % batch:
        raise ValueError(f'{len(obs)} states do not split into batches of {batch}')
    feeds = [(obs[i:i + batch], episode_inputs[i:i + batch]) for i in range(0, len(obs), batch)]
    return np.concatenate([session.run([COMMAND], {OBSERVATION: o.astype(np.float32),
                                                   EPISODE_INPUT: e.astype(np.float32)})[0]
                           for o, e in feeds])


def parity(policy: DeployedPolicy, model: onnx.ModelProto, n: int = 256) -> float:
    """The largest |difference| between the model's commands and the Python policy's
    (`reference_commands`) over `n` sampled states."""
    batch = model_batch(model) or 1
    obs, inputs = sample_states(policy, -(-n // batch) * batch)
    return float(np.max(np.abs(run_model(model, obs, inputs)
                               - reference_commands(policy, obs, inputs))))

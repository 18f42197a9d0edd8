"""The policy node's 'onnx' backend: the per-step forward pass in ONNX Runtime; ROS-free.

`use_onnx(policy)` builds the graph that `cospa export` writes (cospa_core.policy.onnx_export)
from the loaded policy, in memory, and makes it the policy's `actor`: each state then runs
through ONNX Runtime, the nodes and weights a C++ controller runs, while `DeployedPolicy.act`
still adds the exploration noise and the units and the controller's `Task.command` still clips:
one code path for both backends. In memory rather than from a .onnx file: the graph comes from
the checkpoint the node loads and checks anyway, so it cannot be the export of another
checkpoint or seed, and there is no file to keep beside it.

Two changes to that graph, none to its nodes: its inputs are float64, the node's observations
(the file takes the float32 that ros2_control feeds; float64 keeps the backends' commands within
9e-16 of each other, measured, instead of float32 rounding; tests/test_onnx_backend.py asserts
1e-5), and the tanh output `unit_action` is an output too, to which `act` adds the noise (the
file's `command` output has the command map and clip applied already).

Without JAX: a state's way to its command (observation, this forward pass, noise, command) is
NumPy and ONNX Runtime only. The process still loads JAX: `load_policy` reads the checkpoint
into JAX arrays, and COSPA's episode encoder and predictor run in JAX on the context worker,
once per episode.
"""
from __future__ import annotations

import numpy as np
import onnxruntime
from onnx import TensorProto, helper

from cospa_core.policy.deployed import DeployedPolicy
from cospa_core.policy.onnx_export import EPISODE_INPUT, OBSERVATION, TANH_OUTPUT, export_policy


class OnnxActor:
    """`DeployedPolicy.actor` in ONNX Runtime, on one CPU thread: (observation, episode input)
    -> the actor's tanh output, NaN where the JAX pass gives NaN: read before the graph's own
    NaN-to-0, so that `act` adds the noise and zeroes a NaN for both backends alike."""

    def __init__(self, policy: DeployedPolicy) -> None:
        task = policy.task
        # control_dt is metadata, which nothing reads here.
        model = export_policy(policy, float(getattr(task, 'control_dt', 0.0)), batch=1)
        for value in model.graph.input:
            value.type.tensor_type.elem_type = TensorProto.DOUBLE
        model.graph.output.append(helper.make_tensor_value_info(TANH_OUTPUT, TensorProto.DOUBLE,
                                                                [1, task.act_dim]))
        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = options.inter_op_num_threads = 1
        self._session = onnxruntime.InferenceSession(model.SerializeToString(), options,
                                                     providers=['CPUExecutionProvider'])
        self._shapes = (1, task.obs_dim), (1, policy.input_dim)

    def __call__(self, obs: np.ndarray, episode_input: np.ndarray) -> np.ndarray:
        feeds = {OBSERVATION: np.asarray(obs, np.float64).reshape(self._shapes[0]),
                 EPISODE_INPUT: np.asarray(episode_input, np.float64).reshape(self._shapes[1])}
        return self._session.run([TANH_OUTPUT], feeds)[0][0]


def use_onnx(policy: DeployedPolicy) -> None:
    """Make ONNX Runtime the policy's per-step forward pass (the 'onnx' backend). Raises
    cospa_core.policy.onnx_export.ExportError for a task whose commands no graph holds."""
    policy.actor = OnnxActor(policy)

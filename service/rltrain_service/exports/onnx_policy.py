"""A checkpoint's deterministic policy as an ONNX model, to act outside Python's training stack.

The graph, for a batch of ``N`` raw observations:

* input ``observation``: ``float32 [N, *obs_shape]`` for a Box observation (flattened inside), ``int64
  [N]`` for a Discrete one (one-hot encoded inside, as the network saw it in training);
* the policy network (one ``Gemm`` per layer, ``Relu`` or ``Tanh`` between them);
* output ``action``: the greedy action, ``int64 [N]`` (``ArgMax``, ties to the lowest index as in
  training) for Discrete actions; for Box actions the Gaussian mean clipped to the action bounds,
  ``float32 [N, act_dim]`` (our networks output actions in the env's own units, so nothing is unscaled);
* output ``values``: what the action is taken from (Q-values, logits, or the unclipped mean).

Spaces, the policy's kind, the job, the checkpoint and library versions are in the model's metadata
(``metadata_props``). The graph is built with ``onnx.helper`` from the checkpoint's tensors: the policies
are plain MLPs, and torch 2.13's exporter (the ``torch.export`` one; the TorchScript one is deprecated)
took seconds per export and warned from inside torch. Tabular policies have no network: their export is
the JSON Q-table of ``GET /jobs/{id}/policy``.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import onnx
from gymnasium import spaces
from onnx import TensorProto, helper, numpy_helper

from rltrain.policy import Policy
from rltrain_service import __version__
from rltrain_service.envs.catalog import env_spaces
from rltrain_service.errors import Conflict

OPSET = 17
NETWORK_POLICIES = ("mlp_q", "mlp_categorical", "mlp_gaussian")


def _space(space: spaces.Space) -> dict[str, Any]:
    if isinstance(space, spaces.Discrete):
        return {"type": "Discrete", "n": int(space.n), "start": int(space.start)}
    if isinstance(space, spaces.Box):
        return {"type": "Box", "shape": list(space.shape), "low": space.low.tolist(), "high": space.high.tolist()}
    return {"type": type(space).__name__}


def policy_onnx(policy: Policy, tensors: dict[str, np.ndarray], *, job_id: str, checkpoint_id: str,
                timestep: int, env_kwargs: dict[str, Any]) -> bytes:
    """The ONNX model (serialised) of a network policy read from a checkpoint; 409 for a tabular one."""
    spec = policy.spec
    kind = spec.get("type")
    if kind not in NETWORK_POLICIES:
        raise Conflict(f"a {kind} policy has no network to export as ONNX; a tabular agent's policy is exported "
                       f"as JSON by GET /jobs/{job_id}/policy", detail={"policy": kind})
    observation_space, action_space = env_spaces(policy.env, env_kwargs)
    nodes: list[onnx.NodeProto] = []
    initializers: list[onnx.TensorProto] = []

    def constant(name: str, value: np.ndarray) -> str:
        initializers.append(numpy_helper.from_array(value, name))
        return name

    encoding = spec.get("observation", {"type": "box"})
    if encoding["type"] == "one_hot":
        observation = helper.make_tensor_value_info("observation", TensorProto.INT64, ["N"])
        start = constant("obs_start", np.asarray(int(encoding.get("start", 0)), dtype=np.int64))
        nodes.append(helper.make_node("Sub", ["observation", start], ["obs_index"]))
        eye = constant("one_hot", np.eye(int(encoding["n"]), dtype=np.float32))
        nodes.append(helper.make_node("Gather", [eye, "obs_index"], ["x0"], axis=0))
    else:
        shape: list[str | int | None] = ["N", *(int(d) for d in observation_space.shape or ())]
        observation = helper.make_tensor_value_info("observation", TensorProto.FLOAT, shape)
        nodes.append(helper.make_node("Flatten", ["observation"], ["x0"], axis=1))

    layers = spec["layers"]
    activation = {"relu": "Relu", "tanh": "Tanh"}[spec.get("activation", "relu")]
    x = "x0"
    for i, name in enumerate(layers):
        weight = constant(f"{name}.weight", np.asarray(tensors[f"{name}.weight"], dtype=np.float32))
        bias = constant(f"{name}.bias", np.asarray(tensors[f"{name}.bias"], dtype=np.float32))
        out = "values" if i == len(layers) - 1 else f"h{i}"
        nodes.append(helper.make_node("Gemm", [x, weight, bias], [out], transB=1))
        if i < len(layers) - 1:
            nodes.append(helper.make_node(activation, [out], [f"a{i}"]))
            out = f"a{i}"
        x = out

    width = int(np.asarray(tensors[f"{layers[-1]}.bias"]).shape[0])
    if kind == "mlp_gaussian":
        low = constant("action_low", np.asarray(spec["low"], dtype=np.float32))
        high = constant("action_high", np.asarray(spec["high"], dtype=np.float32))
        nodes.append(helper.make_node("Min", ["values", high], ["below_high"]))
        nodes.append(helper.make_node("Max", ["below_high", low], ["action"]))
        action = helper.make_tensor_value_info("action", TensorProto.FLOAT, ["N", width])
    else:
        nodes.append(helper.make_node("ArgMax", ["values"], ["action"], axis=1, keepdims=0, select_last_index=0))
        action = helper.make_tensor_value_info("action", TensorProto.INT64, ["N"])
    values = helper.make_tensor_value_info("values", TensorProto.FLOAT, ["N", width])

    graph = helper.make_graph(nodes, f"{policy.agent}_{policy.env}_policy", [observation], [action, values],
                              initializer=initializers)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="rltrain",
                              producer_version=__version__)
    model.doc_string = (f"The deterministic policy of {policy.agent} on {policy.env} (job {job_id}, checkpoint "
                        f"{checkpoint_id}, timestep {timestep}): input 'observation', outputs 'action' and 'values'.")
    manifest = policy.metadata.get("manifest") or {}
    helper.set_model_props(model, {
        "rltrain_version": __version__,
        "agent": policy.agent,
        "env": policy.env,
        "env_kwargs": json.dumps(env_kwargs),
        "policy_type": kind,
        "observation_space": json.dumps(_space(observation_space)),
        "action_space": json.dumps(_space(action_space)),
        "job_id": job_id,
        "checkpoint_id": checkpoint_id,
        "timestep": str(timestep),
        "versions": json.dumps(manifest.get("versions") or policy.metadata.get("versions") or {}),
    })
    onnx.checker.check_model(model, full_check=True)
    return model.SerializeToString()

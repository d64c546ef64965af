"""Acting from a checkpoint with numpy alone (public): the trained policy without torch or the service.

    from rltrain.policy import Policy
    policy = Policy.from_file("model.safetensors")
    action = policy.act(observation)

Needs the ``policy`` extra (numpy and safetensors): ``pip install 'rltrain[policy]'``; without it,
loading a policy raises ``rltrain.MissingExtra`` naming the extra.

The checkpoint's ``policy`` spec says how to turn an observation into an action:

* ``q_table``: look the observation's row up (directly, or through per-dimension bin edges) and take
  the best action;
* ``mlp_q``: a ReLU network over the (one-hot or flat) observation; take the best action;
* ``mlp_categorical``: the actor network's logits; take the most likely action;
* ``mlp_gaussian``: the actor network's mean, clipped to the action bounds (a list of floats).

Ties go to the lowest action index, as with ``argmax`` during training.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from rltrain._errors import MissingExtra
from rltrain.checkpoint import CheckpointFormatError, read_checkpoint


class Policy:
    """A trained policy; ``act(obs)`` returns the greedy action for one observation."""

    def __init__(self, tensors: dict[str, Any], metadata: dict[str, Any]):
        try:
            import numpy as np
        except ModuleNotFoundError:
            raise MissingExtra("a policy", "policy", "numpy") from None

        self._np = np
        self.metadata = metadata
        self.spec: dict[str, Any] = metadata.get("policy") or {}
        self.agent: str = metadata.get("agent", "")
        self.env: str = metadata.get("env", "")
        kind = self.spec.get("type")
        if kind == "q_table":
            self._q_table = np.asarray(tensors["q_table"])
            obs = self.spec["observation"]
            self._edges = [np.asarray(e) for e in obs["edges"]] if obs["type"] == "bins" else None
            self._start = int(obs.get("start", 0))
        elif kind in ("mlp_q", "mlp_categorical", "mlp_gaussian"):
            self._layers = [
                (np.asarray(tensors[f"{name}.weight"], dtype=np.float32),
                 np.asarray(tensors[f"{name}.bias"], dtype=np.float32))
                for name in self.spec["layers"]
            ]
        else:
            raise CheckpointFormatError(f"unknown policy type {kind!r}; upgrade the rltrain SDK")

    @property
    def nbytes(self) -> int:
        """Bytes of the arrays this policy holds (the API budgets its cache of policies with it)."""
        if self.spec.get("type") == "q_table":
            return int(self._q_table.nbytes + sum(e.nbytes for e in self._edges or []))
        return int(sum(w.nbytes + b.nbytes for w, b in self._layers))

    @classmethod
    def from_bytes(cls, payload: bytes) -> Policy:
        """Load a policy from checkpoint bytes (as downloaded)."""
        checkpoint = read_checkpoint(payload)
        return cls(checkpoint.tensors, checkpoint.metadata)

    @classmethod
    def from_file(cls, path: str) -> Policy:
        """Load a policy from a downloaded checkpoint file."""
        with open(path, "rb") as f:
            return cls.from_bytes(f.read())

    @property
    def table(self) -> Any:
        """A tabular policy's Q-table, one row per state (``q_table`` policies only)."""
        if self.spec["type"] != "q_table":
            raise AttributeError("only q_table policies have a table")
        return self._q_table

    def _table_row(self, obs: Any) -> int:
        np = self._np
        if self._edges is None:
            return int(obs) - self._start
        index = 0
        for value, edges in zip(np.asarray(obs, dtype=np.float64).reshape(-1), self._edges, strict=True):
            index = index * (len(edges) + 1) + int(np.digitize(value, edges))
        return index

    def _encode(self, observations: Sequence[Any]) -> Any:
        np = self._np
        obs_spec = self.spec.get("observation", {"type": "box"})
        if obs_spec["type"] == "one_hot":
            index = np.asarray(observations, dtype=np.int64).reshape(-1) - int(obs_spec.get("start", 0))
            out = np.zeros((index.shape[0], int(obs_spec["n"])), dtype=np.float32)
            out[np.arange(index.shape[0]), index] = 1.0
            return out
        x = np.asarray(observations, dtype=np.float32)
        return x.reshape(x.shape[0], -1)

    def q_values(self, observations: Sequence[Any]) -> Any:
        """Action values (or logits, or Gaussian means) for a batch of observations, one row each."""
        if self.spec["type"] == "q_table":
            return self._q_table[[self._table_row(o) for o in observations]]
        return self._forward(observations)

    def _forward(self, observations: Sequence[Any]) -> Any:
        np = self._np
        x = self._encode(observations)
        activation = self.spec.get("activation", "relu")
        for i, (weight, bias) in enumerate(self._layers):
            x = x @ weight.T + bias
            if i < len(self._layers) - 1:
                x = np.tanh(x) if activation == "tanh" else np.maximum(x, 0.0)
        return x

    def act_batch(self, observations: Sequence[Any]) -> list[Any]:
        """Greedy actions for a batch of observations: ints, or lists of floats for continuous actions."""
        np = self._np
        if self.spec["type"] == "mlp_gaussian":
            low = np.asarray(self.spec["low"], dtype=np.float32)
            high = np.asarray(self.spec["high"], dtype=np.float32)
            return np.clip(self._forward(observations), low, high).tolist()
        return [int(a) for a in np.argmax(self.q_values(observations), axis=1)]

    def act(self, observation: Any) -> Any:
        """The greedy action for one observation."""
        return self.act_batch([observation])[0]

"""Training state as data: torch modules, optimizers and random generators to and from numpy arrays
plus JSON, so a requeued job resumes exactly where its checkpoint left it, without pickle."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch


def module_state(prefix: str, module: torch.nn.Module) -> dict[str, np.ndarray]:
    return {f"{prefix}.{k}": v.detach().cpu().numpy().copy() for k, v in module.state_dict().items()}


def load_module_state(prefix: str, module: torch.nn.Module, tensors: dict[str, np.ndarray]) -> None:
    own = module.state_dict()
    module.load_state_dict({k: torch.from_numpy(np.array(tensors[f"{prefix}.{k}"])) for k in own})


def optimizer_state(prefix: str, optimizer: torch.optim.Optimizer) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Per-parameter buffers as tensors; the hyperparameter groups as JSON."""
    sd = optimizer.state_dict()
    tensors: dict[str, np.ndarray] = {}
    keys: dict[str, list[str]] = {}
    for index, buffers in sd["state"].items():
        keys[str(index)] = sorted(buffers)
        for name, value in buffers.items():
            array = value.detach().cpu().numpy() if torch.is_tensor(value) else np.asarray(value)
            tensors[f"{prefix}.{index}.{name}"] = np.array(array, copy=True)
    groups = [{k: v for k, v in g.items()} for g in sd["param_groups"]]
    return tensors, {"param_groups": groups, "keys": keys}


def load_optimizer_state(prefix: str, optimizer: torch.optim.Optimizer, tensors: dict[str, np.ndarray],
                         meta: dict[str, Any]) -> None:
    state = {
        int(index): {name: torch.from_numpy(np.array(tensors[f"{prefix}.{index}.{name}"])) for name in names}
        for index, names in meta["keys"].items()
    }
    groups = [dict(g, betas=tuple(g["betas"])) if "betas" in g else dict(g) for g in meta["param_groups"]]
    optimizer.load_state_dict({"state": state, "param_groups": groups})


def rng_state(rng: np.random.Generator, torch_generator: torch.Generator | None = None,
              device: torch.device | None = None) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The numpy generator (JSON) and the torch generator the agent draws from (a byte tensor): torch's
    global one, or ``torch_generator`` where it has its own (a packed seed, ``agents/packed.py``). On a
    CUDA ``device`` also that device's generator (``rng.cuda``): sampling from tensors on the GPU draws
    from it, so without it a resumed GPU job would draw other numbers than the run it continues."""
    state = torch_generator.get_state() if torch_generator is not None else torch.get_rng_state()
    tensors = {"rng.torch": state.numpy().copy()}
    if device is not None and device.type == "cuda":
        tensors["rng.cuda"] = torch.cuda.get_rng_state(device).numpy().copy()
    return tensors, {"numpy": rng.bit_generator.state}


def load_rng_state(rng: np.random.Generator, tensors: dict[str, np.ndarray], meta: dict[str, Any],
                   torch_generator: torch.Generator | None = None, device: torch.device | None = None) -> None:
    """Restore what ``rng_state`` saved. A CUDA generator's state is restored on a CUDA ``device`` and
    ignored elsewhere (an ``auto`` job that resumes on a worker without a GPU); a checkpoint from the CPU
    leaves a GPU's generator as seeded."""
    rng.bit_generator.state = meta["numpy"]
    state = torch.from_numpy(np.array(tensors["rng.torch"], dtype=np.uint8))
    if torch_generator is not None:
        torch_generator.set_state(state)
    else:
        torch.set_rng_state(state)
    if "rng.cuda" in tensors and device is not None and device.type == "cuda":
        torch.cuda.set_rng_state(torch.from_numpy(np.array(tensors["rng.cuda"], dtype=np.uint8)), device)

"""A stable-baselines3 DQN ``.zip`` read for acting, without SB3's loader and without unpickling.

``DQN.load`` cloudpickles parts of the zip's ``data`` JSON back into objects and hands other fields to
``gym.make`` (an ``"env": "module:Env"`` string imports ``module``): a model file from elsewhere could run
code. This reader takes from ``data`` only the readable fields that fix the Q-network (the spaces' shape
and size, ``policy_kwargs``' ``net_arch`` and activation, the step count and exploration rate) and reads
the weights, ``policy.pth``, with ``torch.load(weights_only=True)``. The network is built afresh from
those fields; a state dict that does not fit it (a CNN policy, another width) is refused by
``load_state_dict``. Acting needs nothing else: greedy actions are the Q-network's argmax.
"""

from __future__ import annotations

import io
import json
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

#: The activations ``policy_kwargs`` may name, as SB3 writes a class beside its pickle.
ACTIVATIONS = {f"<class 'torch.nn.modules.activation.{name}'>": name
               for name in ("ReLU", "Tanh", "ELU", "LeakyReLU", "GELU", "SiLU", "Sigmoid")}
#: ``policy_kwargs`` keys that shape only training (the optimiser), never the greedy action.
TRAINING_ONLY_KWARGS = ("optimizer_class", "optimizer_kwargs")
#: Sizes beyond which a file is refused before anything is built (a hostile file could ask for any size).
MAX_FILE_BYTES, MAX_DATA_BYTES, MAX_OBS_SIZE, MAX_ACTIONS, MAX_LAYER_WIDTH, MAX_LAYERS = (
    256 << 20, 16 << 20, 100_000, 10_000, 8192, 16)


@dataclass
class LoadedPolicy:
    """A DQN's Q-network and the facts of its training that acting reads."""

    policy: Any  # stable_baselines3.dqn.policies.DQNPolicy
    num_timesteps: int
    exploration_rate: float

    @property
    def observation_space(self):
        return self.policy.observation_space

    @property
    def action_space(self):
        return self.policy.action_space

    @property
    def q_net(self):
        return self.policy.q_net

    def predict(self, observation: np.ndarray, deterministic: bool = True) -> tuple[np.ndarray, None]:
        """The greedy action, as ``DQN.predict(..., deterministic=True)`` gives it (exploration is the
        caller's: ``deterministic=False`` is refused rather than silently greedy)."""
        if not deterministic:
            raise ValueError("a LoadedPolicy acts greedily: draw exploration yourself (see exploration_rate)")
        return self.policy.predict(observation, deterministic=True)


class PolicyFileError(ValueError):
    """A DQN file that this reader refuses; the message names the file and the field."""


def read_dqn_policy(path: Path) -> LoadedPolicy:
    """The Q-network of the SB3 DQN zip at ``path``, on the CPU, in evaluation mode."""
    import torch
    from stable_baselines3.dqn.policies import DQNPolicy

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"model not found: {path}")
    if path.stat().st_size > MAX_FILE_BYTES:
        raise PolicyFileError(f"{path} is {path.stat().st_size >> 20} MiB, more than a DQN policy's zip")
    raw = path.read_bytes()  # read once: what is checked is what is loaded
    try:
        with zipfile.ZipFile(io.BytesIO(raw)) as archive:
            if archive.getinfo("data").file_size > MAX_DATA_BYTES:
                raise PolicyFileError(f"{path}: its data member unpacks to more than {MAX_DATA_BYTES >> 20} MiB")
            data = json.loads(archive.read("data"))
            weights = archive.read("policy.pth")
    except (zipfile.BadZipFile, KeyError, ValueError, OSError) as error:
        if isinstance(error, PolicyFileError):
            raise
        raise PolicyFileError(f"{path} is not a stable-baselines3 DQN model: {error}") from error
    if not isinstance(data, dict):
        raise PolicyFileError(f"{path}: its data is not a JSON object")
    observation_space, action_space = _observation_space(path, data), _action_space(path, data)
    policy = DQNPolicy(observation_space, action_space, lr_schedule=lambda _: 0.0, **_policy_kwargs(path, data))
    try:
        state = torch.load(io.BytesIO(weights), map_location="cpu", weights_only=True)
        policy.load_state_dict(state)
    except Exception as error:  # noqa: BLE001 - refused objects, cut-short files, a network of another shape
        raise PolicyFileError(f"{path}: its policy.pth does not fit a DQN MLP policy of these sizes "
                              f"({type(error).__name__}: {str(error).splitlines()[0] if str(error) else ''})") from error
    policy.set_training_mode(False)
    return LoadedPolicy(policy, _number(path, data, "num_timesteps", int, 0), _number(path, data, "exploration_rate", float, 0.0))


def _field(item: dict, name: str) -> Any:
    """A readable field of a ``data`` entry, parsed where SB3 wrote it as text (``"[10]"``, ``"7"``)."""
    value = item.get(name)
    return json.loads(value) if isinstance(value, str) and value[:1] in "[0123456789-" else value


def _observation_space(path: Path, data: dict):
    import gymnasium as gym

    item = data.get("observation_space")
    if not (isinstance(item, dict) and "gymnasium.spaces.box.Box" in str(item.get(":type:"))):
        raise PolicyFileError(f"{path}: observation_space is not a gymnasium Box")
    try:
        shape = tuple(int(n) for n in _field(item, "_shape"))
    except (TypeError, ValueError) as error:
        raise PolicyFileError(f"{path}: observation_space's _shape {item.get('_shape')!r} is not a shape") from error
    if not shape or min(shape) < 1 or int(np.prod(shape)) > MAX_OBS_SIZE:
        raise PolicyFileError(f"{path}: observation_space's shape {shape} is not a vector observation's")
    if item.get("dtype") not in ("float32", "float64"):
        raise PolicyFileError(f"{path}: observation_space's dtype {item.get('dtype')!r} is not float32 or float64")
    # The bounds shape nothing a greedy action depends on (SB3 scales only image spaces).
    return gym.spaces.Box(-np.inf, np.inf, shape=shape, dtype=np.dtype(item["dtype"]))


def _action_space(path: Path, data: dict):
    import gymnasium as gym

    item = data.get("action_space")
    if not (isinstance(item, dict) and "gymnasium.spaces.discrete.Discrete" in str(item.get(":type:"))):
        raise PolicyFileError(f"{path}: action_space is not a gymnasium Discrete")
    try:
        n, start = int(_field(item, "n")), int(_field(item, "start") or 0)
    except (TypeError, ValueError) as error:
        raise PolicyFileError(f"{path}: action_space's n {item.get('n')!r} is not a count") from error
    if not 1 <= n <= MAX_ACTIONS or start != 0:
        raise PolicyFileError(f"{path}: action_space Discrete({n}, start={start}) is not one a DQN here acts in")
    return gym.spaces.Discrete(n)


def _policy_kwargs(path: Path, data: dict) -> dict[str, Any]:
    """``net_arch`` and ``activation_fn`` from ``policy_kwargs``: plain JSON, or the readable fields SB3
    writes beside the pickle of a dict holding a class."""
    import torch

    item = data.get("policy_kwargs") or {}
    if not isinstance(item, dict):
        raise PolicyFileError(f"{path}: policy_kwargs is not a dict")
    fields = {key: value for key, value in item.items() if key not in (":type:", ":serialized:")}
    unknown = set(fields) - {"net_arch", "activation_fn", "normalize_images", *TRAINING_ONLY_KWARGS}
    if unknown:
        raise PolicyFileError(f"{path}: policy_kwargs {sorted(unknown)} would need SB3's unpickling, which kukapick"
                              " does not do (it knows net_arch, activation_fn, normalize_images)")
    kwargs: dict[str, Any] = {}
    if "net_arch" in fields:
        net_arch = _field(fields, "net_arch")
        if not (isinstance(net_arch, list) and len(net_arch) <= MAX_LAYERS
                and all(isinstance(width, int) and 1 <= width <= MAX_LAYER_WIDTH for width in net_arch)):
            raise PolicyFileError(f"{path}: policy_kwargs' net_arch {fields['net_arch']!r} is not a list of layer widths")
        kwargs["net_arch"] = net_arch
    if "activation_fn" in fields:
        name = ACTIVATIONS.get(str(fields["activation_fn"]))
        if name is None:
            raise PolicyFileError(f"{path}: policy_kwargs' activation_fn {fields['activation_fn']!r} is none of "
                                  f"{', '.join(ACTIVATIONS.values())}")
        kwargs["activation_fn"] = getattr(torch.nn, name)
    return kwargs


def _number(path: Path, data: dict, key: str, kind: type, default: Any) -> Any:
    value = data.get(key, default)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise PolicyFileError(f"{path}: {key} {value!r} is not a number")
    return kind(value)

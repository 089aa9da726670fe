"""A stable-baselines3 DQN ``.zip`` read for acting, without SB3's loader and without unpickling.

``DQN.load`` cloudpickles parts of the zip's ``data`` JSON back into objects and hands other fields to
``gym.make`` (an ``"env": "module:Env"`` string imports ``module``): a model file from elsewhere could run
code. This reader takes from ``data`` only the readable fields that fix the Q-network (the spaces' shape
and size, ``policy_kwargs``' ``net_arch`` and activation, the step count and exploration rate) and reads
the weights, ``policy.pth``, with ``torch.load(weights_only=True)``. The network is built afresh from
those fields once the weights' count matches theirs (a hostile ``net_arch`` could ask for billions), and
a state dict of other shapes (a CNN policy, other widths) is refused by ``load_state_dict``. Acting needs
nothing else: greedy actions are the Q-network's argmax.
"""

from __future__ import annotations

import io
import json
import math
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

#: SB3's DQN MLP when ``policy_kwargs`` give no ``net_arch``.
DEFAULT_NET_ARCH = (64, 64)
#: The activations ``policy_kwargs`` may name, as SB3 writes a class beside its pickle.
ACTIVATIONS = {f"<class 'torch.nn.modules.activation.{name}'>": name
               for name in ("ReLU", "Tanh", "ELU", "LeakyReLU", "GELU", "SiLU", "Sigmoid")}
#: ``policy_kwargs`` keys that shape only training (the optimiser), never the greedy action.
TRAINING_ONLY_KWARGS = ("optimizer_class", "optimizer_kwargs")
#: Sizes beyond which a file is refused before anything is built (a hostile file could ask for any size;
#: a zip member's declared size can lie, so members are read only up to their cap).
MAX_FILE_BYTES, MAX_DATA_BYTES, MAX_WEIGHTS_BYTES = 256 << 20, 16 << 20, 128 << 20
MAX_OBS_SIZE, MAX_ACTIONS, MAX_LAYER_WIDTH, MAX_LAYERS = 100_000, 10_000, 8192, 16
#: What a malformed or hostile file can make the readers raise (beyond ValueError): a JSON nested past
#: the recursion limit, an infinite number, an encrypted member or an unknown compression method.
_MALFORMED = (zipfile.BadZipFile, KeyError, ValueError, OSError, OverflowError, RecursionError, RuntimeError,
              NotImplementedError, TypeError, EOFError)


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
    if path.is_dir():
        raise IsADirectoryError(f"{path} is a folder, not a DQN zip (a run's is RUN/model.zip)")
    if not path.is_file():
        raise FileNotFoundError(f"model not found: {path}")
    if path.stat().st_size > MAX_FILE_BYTES:
        raise PolicyFileError(f"{path} is {path.stat().st_size >> 20} MiB, more than a DQN policy's zip")
    raw = path.read_bytes()  # read once: what is checked is what is loaded
    try:
        with zipfile.ZipFile(io.BytesIO(raw)) as archive:
            data = json.loads(_member(path, archive, "data", MAX_DATA_BYTES))
            weights = _member(path, archive, "policy.pth", MAX_WEIGHTS_BYTES)
        if not isinstance(data, dict):
            raise PolicyFileError(f"{path}: its data is not a JSON object")
        observation_space, action_space = _observation_space(path, data), _action_space(path, data)
        kwargs = _policy_kwargs(path, data)
        num_timesteps, exploration_rate = (_number(path, data, "num_timesteps", int, 0),
                                           _number(path, data, "exploration_rate", float, 0.0))
    except PolicyFileError:
        raise
    except _MALFORMED as error:
        raise PolicyFileError(f"{path} is not a stable-baselines3 DQN model ({type(error).__name__}: "
                              f"{_short(str(error))})") from error
    try:
        state = torch.load(io.BytesIO(weights), map_location="cpu", weights_only=True)
    except Exception as error:  # noqa: BLE001 - refused objects, cut-short files
        raise PolicyFileError(f"{path}: its policy.pth is not a state dict of tensors ({type(error).__name__})") from error
    # Checked before the network is built: a hostile net_arch could ask for billions of parameters.
    layers = [math.prod(observation_space.shape), *kwargs.get("net_arch", DEFAULT_NET_ARCH), int(action_space.n)]
    needed = 2 * sum((fan_in + 1) * fan_out for fan_in, fan_out in zip(layers, layers[1:]))  # q_net and its target
    held = sum(value.numel() for value in state.values()) if isinstance(state, dict) and all(
        isinstance(value, torch.Tensor) for value in state.values()) else None
    if held != needed:
        raise PolicyFileError(f"{path}: its policy.pth holds {held if held is not None else 'no'} weights; a DQN MLP"
                              f" policy of layers {_short(str(layers))} holds {needed} (q-network and target)")
    policy = DQNPolicy(observation_space, action_space, lr_schedule=lambda _: 0.0, **kwargs)
    try:
        policy.load_state_dict(state)
    except RuntimeError as error:  # the same count, other shapes or names
        raise PolicyFileError(f"{path}: its policy.pth does not fit a DQN MLP policy of layers {layers}: "
                              f"{_short(' '.join(str(error).split()), 300)}") from error
    policy.set_training_mode(False)
    return LoadedPolicy(policy, num_timesteps, exploration_rate)


def _member(path: Path, archive: zipfile.ZipFile, name: str, limit: int) -> bytes:
    """The zip member ``name``, read up to ``limit`` bytes whatever size it declares."""
    with archive.open(name) as member:
        content = member.read(limit + 1)
    if len(content) > limit:
        raise PolicyFileError(f"{path}: its {name} unpacks to more than {limit:,} bytes")
    return content


def _short(text: str, limit: int = 80) -> str:
    """``text`` cut to ``limit`` characters: a hostile field can be megabytes long."""
    return text if len(text) <= limit else text[:limit] + "..."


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
    except _MALFORMED as error:
        raise PolicyFileError(f"{path}: observation_space's _shape {_short(repr(item.get('_shape')))} is not a shape") from error
    if not shape or min(shape) < 1 or math.prod(shape) > MAX_OBS_SIZE:
        raise PolicyFileError(f"{path}: observation_space's shape {_short(str(shape))} is not a vector observation's")
    if item.get("dtype") not in ("float32", "float64"):
        raise PolicyFileError(f"{path}: observation_space's dtype {_short(repr(item.get('dtype')))} is not float32 or float64")
    # The bounds shape nothing a greedy action depends on (SB3 scales only image spaces).
    return gym.spaces.Box(-np.inf, np.inf, shape=shape, dtype=np.dtype(item["dtype"]))


def _action_space(path: Path, data: dict):
    import gymnasium as gym

    item = data.get("action_space")
    if not (isinstance(item, dict) and "gymnasium.spaces.discrete.Discrete" in str(item.get(":type:"))):
        raise PolicyFileError(f"{path}: action_space is not a gymnasium Discrete")
    try:
        n, start = int(_field(item, "n")), int(_field(item, "start") or 0)
    except _MALFORMED as error:
        raise PolicyFileError(f"{path}: action_space's n {_short(repr(item.get('n')))} is not a count") from error
    if not 1 <= n <= MAX_ACTIONS or start != 0:
        raise PolicyFileError(f"{path}: action_space Discrete({_short(str(n))}, start={_short(str(start))}) is not one"
                              " a DQN here acts in")
    return gym.spaces.Discrete(n)


def _policy_kwargs(path: Path, data: dict) -> dict[str, Any]:
    """``net_arch`` and ``activation_fn`` from ``policy_kwargs``: plain JSON, or the readable fields SB3
    writes beside the pickle of a dict holding a class."""
    import torch

    item = data.get("policy_kwargs") or {}
    if not isinstance(item, dict):
        raise PolicyFileError(f"{path}: policy_kwargs is not a dict")
    fields = {key: value for key, value in item.items() if key not in (":type:", ":serialized:")}
    known = ("net_arch", "activation_fn", "normalize_images", *TRAINING_ONLY_KWARGS)
    unknown = set(fields) - set(known)
    if unknown:
        raise PolicyFileError(f"{path}: policy_kwargs {_short(str(sorted(unknown)))} would need SB3's unpickling, which"
                              f" kukapick does not do (it reads {', '.join(known)})")
    kwargs: dict[str, Any] = {}
    if fields.get("net_arch") is not None:  # None: SB3's default, as when it is absent
        net_arch = _field(fields, "net_arch")
        if not (isinstance(net_arch, list) and len(net_arch) <= MAX_LAYERS and all(
                isinstance(width, int) and not isinstance(width, bool) and 1 <= width <= MAX_LAYER_WIDTH
                for width in net_arch)):
            raise PolicyFileError(f"{path}: policy_kwargs' net_arch {_short(repr(fields['net_arch']))} is not a list of"
                                  f" at most {MAX_LAYERS} layer widths of 1 to {MAX_LAYER_WIDTH}")
        kwargs["net_arch"] = net_arch
    if "activation_fn" in fields:
        name = ACTIVATIONS.get(str(fields["activation_fn"]))
        if name is None:
            raise PolicyFileError(f"{path}: policy_kwargs' activation_fn {_short(repr(fields['activation_fn']))} is none"
                                  f" of {', '.join(ACTIVATIONS.values())}")
        kwargs["activation_fn"] = getattr(torch.nn, name)
    return kwargs


def _number(path: Path, data: dict, key: str, kind: type, default: Any) -> Any:
    value = data.get(key, default)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise PolicyFileError(f"{path}: {key} {_short(repr(value))} is not a finite number")
    return kind(value)

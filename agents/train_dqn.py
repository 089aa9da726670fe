"""Train a stable-baselines3 DQN on KukaPick-v0 (``kukapick train``), top to bottom in one function.

Hyperparameters come from ``agents/hyperparams/dqn.yml`` (rl-baselines3-zoo's format: one block per env id,
``policy_kwargs`` as a Python dict literal), overridable with ``--hp key=value``. ``--policy seed``
reproduces the original network instead: the 3-d "gripper to target" observation and a tanh MLP of
three hidden layers of 10 units (the report's Table 4.1). The default policy reads the 10-d ``state``
observation through a [64, 64] ReLU MLP; with the seed net and observation the agent cannot see its
own height or the gripper, so it learns slower (see docs/RESULTS.md).

The run folder holds ``config.yml`` (the resolved settings), ``model.zip`` (final), ``best_model.zip``
(best periodic evaluation), ``checkpoints/last.zip`` + ``last_replay_buffer.pkl`` (for ``--resume``),
``evaluations.npz`` (each of these written atomically), ``learning_curve.png`` and ``tensorboard/``. ``--resume`` needs the
settings config.yml holds (policy, envs, seed, hyperparameters); ``--timesteps`` (default: the run's own
total), the evaluation and checkpoint intervals and ``--device`` may change.
"""

from __future__ import annotations

import ast
import contextlib
import inspect
import math
import os
import zipfile
import zlib
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
import yaml
from stable_baselines3 import DQN
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, EvalCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.utils import LinearSchedule
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv

import kukapick  # noqa: F401  (registers KukaPick-v0)
from kukapick.agents.perception import PerceivedTargetWrapper, make_perception
from kukapick.io import save_atomic, save_figure_atomic, settings_changes, write_bytes_atomic

ENV_ID = "KukaPick-v0"
from kukapick.agents.hyperparams import DEFAULT_HYPERPARAMS  # noqa: E402
SEED_POLICY = {"obs_mode": "seed", "policy_kwargs": {"net_arch": [10, 10, 10], "activation_fn": torch.nn.Tanh}}
#: Keys of the zoo format that are not DQN constructor arguments, and that ``train`` applies itself.
_ZOO_ONLY_KEYS = ("n_timesteps", "policy")
#: Keys of the zoo format that ``train`` does not apply: refused, since dropping them would train otherwise
#: than ``config.yml`` (and rl_zoo3, on the same file) says.
_ZOO_UNAPPLIED_KEYS = {"n_envs": "pass --n-envs instead", "normalize": "kukapick train does not wrap VecNormalize",
                       "frame_stack": "kukapick train stacks no frames", "env_wrapper": "kukapick train adds no wrappers",
                       "callback": "kukapick train adds no callbacks"}
_DQN_PARAMETERS = inspect.signature(DQN.__init__).parameters
#: The keys a hyperparameter file or override may set: DQN's constructor arguments, less those that ``train``
#: passes itself (from its own options: a second value would be a TypeError), plus the zoo-only keys.
_HYPERPARAM_KEYS = frozenset(_DQN_PARAMETERS) - {
    "self", "policy", "env", "seed", "device", "tensorboard_log", "verbose", "_init_setup_model"} | set(_ZOO_ONLY_KEYS)
#: The keys whose value must be a number (DQN's numeric arguments, and the zoo's step count), and of those
#: the counts, which must be whole: a string would pass through to SB3 and fail there, thousands of steps
#: in for some (``gamma`` at the first gradient step).
_NUMBER_KEYS = frozenset(name for name, parameter in _DQN_PARAMETERS.items()
                         if isinstance(parameter.default, (int, float)) and not isinstance(parameter.default, bool)
                         ) | {"learning_rate", "n_timesteps"}
_COUNT_KEYS = frozenset({"n_timesteps", "buffer_size", "learning_starts", "batch_size", "train_freq", "gradient_steps", "n_steps",
                         "target_update_interval", "stats_window_size"})
#: The activation classes ``policy_kwargs`` may name, as the zoo writes them (the only names it may hold).
_ACTIVATIONS = ("nn.Tanh", "nn.ReLU", "th.nn.Tanh", "th.nn.ReLU")


#: A new run's evaluation and checkpoint intervals (steps) and evaluation episodes; a resumed run keeps its own.
RUN_INTERVAL_DEFAULTS = {"eval_every_steps": 10_000, "eval_episodes": 20, "checkpoint_every_steps": 10_000}


@dataclass
class TrainSettings:
    out_dir: Path
    policy: str = "default"  # or "seed"
    n_envs: int = 1
    seed: int = 0
    timesteps: int | None = None
    resume: bool = False
    hyperparams_file: Path = DEFAULT_HYPERPARAMS
    overrides: tuple[str, ...] = ()
    #: None: :data:`RUN_INTERVAL_DEFAULTS`' for a new run, the run's own (``config.yml``'s ``intervals``) on resume.
    eval_every_steps: int | None = None
    eval_episodes: int | None = None
    checkpoint_every_steps: int | None = None
    device: str = "auto"
    progress: bool = True


def load_hyperparams(path: Path, overrides: tuple[str, ...] = ()) -> dict[str, Any]:
    """The ``KukaPick-v0`` block of a zoo-format YAML file with ``key=value`` overrides applied."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"hyperparameter file not found: {path}")
    document = _read_yaml(path) or {}
    if not isinstance(document, dict):
        raise ValueError(f"{path} is not a zoo hyperparameter file: its YAML is a {type(document).__name__}, not a"
                         f" mapping with a {ENV_ID} block")
    if ENV_ID not in document:
        raise ValueError(f"{path} has no block for {ENV_ID} (found {sorted(document)})")
    params = dict(document[ENV_ID])
    params = {key: _checked_hyperparam(key, value, str(path)) for key, value in params.items()}
    for override in overrides:
        key, sep, value = override.partition("=")
        if not sep or not key:
            raise ValueError(f"override must look like key=value, got {override!r}")
        params[key] = _checked_hyperparam(key, _parse_override_value(value), f"override {override!r}")
    if isinstance(params.get("policy_kwargs"), str):
        params["policy_kwargs"] = _parse_policy_kwargs(params["policy_kwargs"])
    return params


def _read_yaml(path: Path) -> Any:
    """``path``'s YAML document; a file that is not YAML (or not text) is a ValueError naming it."""
    try:
        return yaml.safe_load(path.read_text(encoding="utf-8"))
    except (yaml.YAMLError, UnicodeDecodeError) as error:
        raise ValueError(f"{path} is not a YAML file: {error}") from None


def _checked_hyperparam(key: str, value: Any, source: str) -> Any:
    """``value``, a count as an int (``batch_size: 128.0`` or ``!!float 2.5e5``: SB3 needs ints there);
    refused where DQN does not take the key (a typo would otherwise fail deep inside SB3, or be ignored) or
    a numeric key's value is of the wrong kind (``train_freq`` may also be SB3's ``[4, "step"]``)."""
    if key in _ZOO_UNAPPLIED_KEYS:
        raise ValueError(f"{source}: the zoo's {key!r} is not applied here ({_ZOO_UNAPPLIED_KEYS[key]})")
    if key not in _HYPERPARAM_KEYS:
        raise ValueError(f"{source}: {key!r} is not a DQN hyperparameter "
                         f"(known: {', '.join(sorted(_HYPERPARAM_KEYS))})")
    if key == "train_freq" and isinstance(value, (list, tuple)):  # SB3's (frequency, "step" or "episode")
        if not value or isinstance(value[0], bool) or not isinstance(value[0], int) or value[0] < 1:
            raise ValueError(f"{source}: train_freq's frequency must be a whole number of at least 1, got {value!r}")
        return value
    if key not in _NUMBER_KEYS:
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{source}: {key} must be a number, got {value!r}")
    if key in _COUNT_KEYS:
        if not float(value).is_integer():
            raise ValueError(f"{source}: {key} must be a whole number, got {value!r}")
        # SB3 fails on a zero only once training runs (train_freq), or trains nothing (batch_size)
        lowest = 0 if key == "learning_starts" else 1
        if value < lowest and not (key == "gradient_steps" and value == -1):
            allowed = "-1 (as many as steps collected) or at least 1" if key == "gradient_steps" else f"at least {lowest}"
            raise ValueError(f"{source}: {key} must be {allowed}, got {value!r}")
        return int(value)
    return value


def _parse_override_value(text: str) -> Any:
    """An override's value as YAML reads it, except that a number YAML 1.1 leaves a string for want of a dot
    is a number: ``1e-4`` a float, ``1e4`` an int (the counts: buffer_size, learning_starts, ...)."""
    value = yaml.safe_load(text)
    if isinstance(value, str):
        with contextlib.suppress(ValueError):
            number = float(value)
            if math.isfinite(number):  # "inf" and "nan" stay as written
                return int(number) if number.is_integer() else number
    return value


def _parse_policy_kwargs(text: str) -> dict[str, Any]:
    """Parse the zoo's ``"dict(net_arch=[64, 64])"`` without evaluating code."""
    try:
        tree = ast.parse(text, mode="eval").body
    except SyntaxError:
        tree = None
    if not (isinstance(tree, ast.Call) and isinstance(tree.func, ast.Name) and tree.func.id == "dict"
            and not tree.args):
        raise ValueError(f"policy_kwargs must be dict(key=literal, ...), got {text!r}")
    parsed = {}
    for keyword in tree.keywords:
        value = keyword.value
        if isinstance(value, ast.Attribute) and ast.unparse(value) in _ACTIVATIONS:
            parsed[keyword.arg] = getattr(torch.nn, value.attr)
            continue
        try:
            parsed[keyword.arg] = ast.literal_eval(value)
        except ValueError:  # a name, call or other class: code, which is not run
            raise ValueError(f"policy_kwargs.{keyword.arg} must be a literal or one of {', '.join(_ACTIVATIONS)}, "
                             f"got {ast.unparse(value)!r}") from None
    return parsed


def make_env(obs_mode: str, perception: str = "oracle", perception_options: dict[str, Any] | None = None,
             **env_kwargs: Any) -> gym.Env:
    """KukaPick-v0 whose observed target comes from ``perception`` (picklable for SubprocVecEnv)."""
    env = gym.make(ENV_ID, obs_mode=obs_mode, **env_kwargs)
    return PerceivedTargetWrapper(env, make_perception(perception, perception_options))


class TrainingInterrupted(KeyboardInterrupt):
    """Ctrl-C or SIGTERM stopped :func:`train` after it saved the model (``model_path``, at ``steps``)
    and a checkpoint that ``--resume`` goes on from."""

    def __init__(self, model_path: Path, steps: int) -> None:
        super().__init__(f"interrupted at step {steps}; {model_path} holds the model")
        self.model_path, self.steps = model_path, steps


class AtomicCheckpoint(BaseCallback):
    """Every ``every_steps``: the model and its replay buffer, written to temp files then renamed."""

    def __init__(self, folder: Path, every_steps: int) -> None:
        super().__init__()
        self.folder = Path(folder)
        self.every_steps = every_steps
        self._last_saved = 0

    def _on_training_start(self) -> None:
        # A resumed model starts at its checkpoint's step: the next checkpoint is due every_steps after it.
        self._last_saved = self.model.num_timesteps

    def _on_step(self) -> bool:
        if self.num_timesteps - self._last_saved >= self.every_steps:
            self.save()
        return True

    def save(self) -> None:
        save_run_state(self.model, self.folder)
        self._last_saved = self.num_timesteps


class AtomicEvalCallback(EvalCallback):
    """SB3's ``EvalCallback`` with ``evaluations.npz`` and ``best_model.zip`` in ``out``, each written to a
    temp file then renamed: SB3 writes both in place, so a run stopped mid-write lost its evaluations,
    which ``--resume`` reads. A new best model is saved before the evaluations that record it."""

    def __init__(self, eval_env: VecEnv, out: Path, **options) -> None:
        super().__init__(eval_env, log_path=str(out), best_model_save_path=None, **options)
        self.evaluations_file = Path(out) / "evaluations.npz"
        self.best_model_file = Path(out) / "best_model.zip"
        self.log_path = str(Path(out) / ".evaluations.tmp")  # where SB3's np.savez writes (adding ".npz")

    def _init_callback(self) -> None:
        super()._init_callback()
        Path(self.log_path + ".npz").unlink(missing_ok=True)  # a stopped run's unfinished write

    def _on_step(self) -> bool:
        evaluates = self.eval_freq > 0 and self.n_calls % self.eval_freq == 0  # as EvalCallback decides
        best_before = self.best_mean_reward
        keep_going = super()._on_step()
        if evaluates:
            if self.best_mean_reward > best_before:
                save_atomic(self.model.save, self.best_model_file)
            os.replace(self.log_path + ".npz", self.evaluations_file)
        return keep_going


def save_run_state(model: DQN, folder: Path) -> None:
    save_atomic(model.save, folder / "last.zip")
    save_atomic(model.save_replay_buffer, folder / "last_replay_buffer.pkl")


def train(settings: TrainSettings) -> Path:
    """Train (or resume) a run in ``settings.out_dir``; returns the path of the final model. Ctrl-C or
    SIGTERM saves the model and a checkpoint, then raises :class:`TrainingInterrupted`."""
    out = Path(settings.out_dir)
    checkpoints = out / "checkpoints"
    if settings.policy not in ("default", "seed"):
        raise ValueError(f"policy must be 'default' or 'seed', got {settings.policy!r}")
    if settings.n_envs <= 0:
        raise ValueError(f"n_envs must be positive, got {settings.n_envs}")
    if settings.resume:
        for needed in (checkpoints / "last.zip", checkpoints / "last_replay_buffer.pkl", out / "config.yml"):
            if not needed.is_file():
                raise FileNotFoundError(f"nothing to resume: {needed} does not exist")
    if not settings.resume and (out / "config.yml").exists():
        raise FileExistsError(f"{out} already holds a run; pass --resume or choose another --out")

    # 1. Settings: zoo hyperparameters, then the seed policy's net and observation if asked. A resumed run
    # without --timesteps goes on to its own total, not the file's.
    saved = (_read_yaml(out / "config.yml") or {}) if settings.resume else None
    params = load_hyperparams(settings.hyperparams_file, settings.overrides)
    total_steps = settings.timesteps or (saved or {}).get("total_timesteps") or params.get("n_timesteps")
    if total_steps is None:
        raise ValueError(f"{settings.hyperparams_file} gives no n_timesteps for {ENV_ID}: pass --timesteps")
    total_steps = int(total_steps)
    obs_mode = "state"
    if settings.policy == "seed":
        if any(override.partition("=")[0] == "policy_kwargs" for override in settings.overrides):
            raise ValueError("--hp policy_kwargs=... would be ignored: --policy seed brings its own network "
                             f"({_describe(SEED_POLICY['policy_kwargs'])})")
        obs_mode = SEED_POLICY["obs_mode"]
        params["policy_kwargs"] = SEED_POLICY["policy_kwargs"]
    dqn_kwargs = {k: v for k, v in params.items() if k not in _ZOO_ONLY_KEYS}
    config = {"env_id": ENV_ID, "obs_mode": obs_mode, "policy": settings.policy, "n_envs": settings.n_envs,
              "seed": settings.seed, "total_timesteps": total_steps,
              "hyperparams": {**params, "policy_kwargs": _describe(params.get("policy_kwargs", {}))}}
    config = yaml.safe_load(yaml.safe_dump(config, sort_keys=False))  # as config.yml holds it, to compare
    # A resumed run keeps its model's settings (DQN.load takes them from the checkpoint, not from the options):
    # only a new total step count and the intervals may differ, and config.yml is rewritten only for those.
    # Intervals not given are the run's own (runs from before config.yml held them: what their evaluations
    # show, else the defaults). config.yml records a new run's, and otherwise only those given or known.
    own_intervals = (saved or {}).get("intervals") or (_logged_intervals(out / "evaluations.npz") if saved else {})
    known = {name: getattr(settings, name) or own_intervals.get(name) for name in RUN_INTERVAL_DEFAULTS}
    intervals = {name: known[name] or default for name, default in RUN_INTERVAL_DEFAULTS.items()}
    given = any(getattr(settings, name) for name in intervals)
    recorded = intervals if saved is None else {name: value for name, value in known.items() if value}
    record_intervals = saved is None or "intervals" in saved or given
    settings = replace(settings, **intervals)
    if saved is not None:
        wanted, config = config, {**saved, "total_timesteps": total_steps}
        config.pop("intervals", None)
        if changes := settings_changes(config, wanted):
            raise ValueError(f"{out} holds a run with other settings ({'; '.join(changes)}); resume with its own "
                             f"options or choose another --out")
    if record_intervals:
        config["intervals"] = recorded

    with contextlib.ExitStack() as closing:  # the envs are closed however training ends
        # 2. The model: the last checkpoint (loaded first, for its step count) or, once the envs exist, a fresh one.
        # It logs into this folder's tensorboard/, not the one the checkpoint was written in (a copied or moved run).
        model = DQN.load(checkpoints / "last.zip", device=settings.device,
                         tensorboard_log=str(out / "tensorboard")) if settings.resume else None
        steps_done = 0 if model is None else model.num_timesteps
        if model is not None:
            # SB3 collects train_freq steps per env at a time, so a run may end a few steps past its total: only
            # a --timesteps below both that total and the steps done asks for what cannot be.
            planned = (saved or {}).get("total_timesteps", steps_done)
            if settings.timesteps is not None and total_steps < min(steps_done, planned):
                raise ValueError(f"{out} is at step {steps_done} already: --timesteps {total_steps} would undo nothing"
                                 f" and learn nothing; give at least {min(steps_done, planned)}")
            print(f"resuming {out} at step {steps_done} of {total_steps}")
            keep_exploration_steps(model, total_steps)

        # 3. Environments: N training envs, one evaluation env on seeds of its own. A resumed run's seeds move on
        # by the steps done, so that it does not replay the episodes it began with.
        vec_cls = SubprocVecEnv if settings.n_envs > 1 else DummyVecEnv
        envs = make_vec_env(make_env, n_envs=settings.n_envs, seed=settings.seed + steps_done, vec_env_cls=vec_cls,
                            env_kwargs={"obs_mode": obs_mode})
        closing.callback(_close_env, envs)
        eval_env = make_vec_env(make_env, n_envs=1, seed=settings.seed + 10_000 + steps_done,
                                env_kwargs={"obs_mode": obs_mode})
        closing.callback(_close_env, eval_env)
        if model is not None:
            model.set_env(envs)
            model.load_replay_buffer(checkpoints / "last_replay_buffer.pkl")
        else:
            try:
                model = DQN(params.get("policy", "MlpPolicy"), envs, seed=settings.seed, device=settings.device,
                            tensorboard_log=str(out / "tensorboard"), verbose=0, **dqn_kwargs)
            except TypeError as error:  # a value of the wrong kind, e.g. an unknown policy_kwargs key
                raise ValueError(f"the hyperparameters of {settings.hyperparams_file}"
                                 f"{' with --hp ' + ' '.join(settings.overrides) if settings.overrides else ''}"
                                 f" do not build a DQN: {error}") from error

        # 4. Learn, with periodic evaluation (best model kept) and atomic checkpoints; Ctrl-C keeps both.
        checkpoint = AtomicCheckpoint(checkpoints,
                                      max(settings.checkpoint_every_steps // settings.n_envs, 1) * settings.n_envs)
        evaluation = AtomicEvalCallback(eval_env, out, n_eval_episodes=settings.eval_episodes, deterministic=True,
                                        eval_freq=max(settings.eval_every_steps // settings.n_envs, 1), verbose=0)
        if settings.resume:
            restore_evaluations(evaluation, out / "evaluations.npz", settings.eval_episodes, steps_done)
        # Written once the model is built: settings it cannot be built with leave no run to refuse a rerun.
        # A new run's step-0 checkpoint comes first: killed before its first periodic one, it then resumes.
        if not settings.resume:
            save_run_state(model, checkpoints)
        if config != saved:
            write_bytes_atomic(out / "config.yml", yaml.safe_dump(config, sort_keys=False).encode())
        remaining = total_steps - model.num_timesteps
        interrupted_at = None
        try:
            if remaining > 0:
                model.learn(remaining, callback=CallbackList([evaluation, checkpoint]), progress_bar=settings.progress,
                            reset_num_timesteps=not settings.resume, tb_log_name="dqn")
        except KeyboardInterrupt:
            interrupted_at = model.num_timesteps
            print(f"interrupted at step {interrupted_at}: saving the model and a checkpoint")
        finally:
            save_run_state(model, checkpoints)
            final = out / "model.zip"
            save_atomic(model.save, final)
    plot_learning_curve(out / "evaluations.npz", out / "learning_curve.png")
    if interrupted_at is not None:  # saved, but cut short: a caller (a script, the CLI's exit code) must know
        raise TrainingInterrupted(final, interrupted_at)
    return final


def _close_env(env: VecEnv) -> None:
    """Close ``env``. Ctrl-C and SIGTERM also end a SubprocVecEnv's workers, whose pipes then fail on close
    (EOFError and the like): that says only that they are gone already."""
    with contextlib.suppress(EOFError, BrokenPipeError, ConnectionResetError):
        env.close()


def keep_exploration_steps(model: DQN, total_steps: int) -> None:
    """Keep a resumed model's epsilon decay over the same number of steps when the run's total changes.
    SB3 schedules it over a fraction of the total; ``learn`` on a longer total would raise epsilon back
    up (from 0.02 to 0.65 resuming 10 600 steps of 10 600 towards 100 000), a shorter one cut it."""
    planned = model._total_timesteps  # the total the checkpoint's schedule ran against
    if planned and planned != total_steps:
        model.exploration_fraction *= planned / total_steps
        # saved with the fraction, also when nothing is left to learn: the next resume scales from this pair
        model._total_timesteps = total_steps
        model.exploration_schedule = LinearSchedule(model.exploration_initial_eps, model.exploration_final_eps,
                                                   model.exploration_fraction)


def _logged_intervals(evaluations: Path) -> dict[str, int]:
    """The evaluation interval and episodes an older run's ``evaluations.npz`` shows (its rows' spacing and
    width), for runs from before ``config.yml`` recorded them; {} without the file or with an unreadable one."""
    try:
        with np.load(evaluations) as data:
            timesteps, results = data["timesteps"], data["results"]
    except (OSError, ValueError, KeyError, zipfile.BadZipFile):
        return {}
    if len(timesteps) == 0:
        return {}
    every = int(timesteps[1] - timesteps[0]) if len(timesteps) > 1 else int(timesteps[0])
    return {"eval_every_steps": every, "eval_episodes": int(results.shape[1])}


def restore_evaluations(evaluation: EvalCallback, evaluations: Path, episodes: int, steps_done: int) -> None:
    """Give a resumed run's ``EvalCallback`` the evaluations logged before it stopped, up to the checkpoint's
    ``steps_done`` (a run killed between a checkpoint and its end logged evaluations of steps it then lost).
    SB3 starts the callback afresh: its first evaluation would replace a better ``best_model.zip`` and
    rewrite ``evaluations.npz`` without the earlier rows. Rows of another number of ``episodes`` are
    refused: SB3 could not save them beside the new ones, and would leave the file broken."""
    if not Path(evaluations).is_file():
        return
    try:
        with np.load(evaluations) as data:
            timesteps, results, lengths = data["timesteps"], data["results"], data["ep_lengths"]
            successes = data["successes"] if "successes" in data else None
    except (zipfile.BadZipFile, zlib.error, EOFError, KeyError, ValueError) as error:  # truncated, junk, a field gone
        raise ValueError(f"{evaluations} is not a readable evaluations file "
                         f"({type(error).__name__}: {error})") from None
    if len(results) and results.shape[1] != episodes:
        raise ValueError(f"{evaluations} holds evaluations of {results.shape[1]} episodes each: resume with "
                         f"--eval-episodes {results.shape[1]}, not {episodes}")
    kept = timesteps <= steps_done
    if not kept.all():
        print(f"note: {evaluations}: {int((~kept).sum())} evaluation(s) after the checkpoint's step {steps_done} "
              "left out (the run was stopped after them, before its next checkpoint)")
    evaluation.evaluations_timesteps = timesteps[kept].tolist()
    evaluation.evaluations_results = results[kept].tolist()
    evaluation.evaluations_length = lengths[kept].tolist()
    if successes is not None:
        evaluation.evaluations_successes = successes[kept].tolist()
    if evaluation.evaluations_results:
        evaluation.best_mean_reward = float(max(np.mean(results) for results in evaluation.evaluations_results))


def _describe(policy_kwargs: dict[str, Any]) -> dict[str, Any]:
    """``policy_kwargs`` with classes written by name, for config.yml."""
    return {k: (v.__name__ if isinstance(v, type) else v) for k, v in policy_kwargs.items()}


def plot_learning_curve(evaluations: Path, png: Path) -> None:
    """Success rate and mean return of the periodic evaluations against training steps."""
    if not Path(evaluations).is_file():
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = np.load(evaluations)
    steps = data["timesteps"]
    figure, (success_axis, return_axis) = plt.subplots(1, 2, figsize=(10, 3.6))
    if "successes" in data and data["successes"].size:
        success_axis.plot(steps, data["successes"].mean(axis=1), "o-")
    success_axis.set(xlabel="training steps", ylabel="success rate", ylim=(-0.02, 1.02), title="evaluation success")
    return_axis.plot(steps, data["results"].mean(axis=1), "o-")
    return_axis.set(xlabel="training steps", ylabel="mean episode return", title="evaluation return")
    for axis in (success_axis, return_axis):
        axis.grid(alpha=0.3)
    figure.tight_layout()
    save_figure_atomic(figure, png)

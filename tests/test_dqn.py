import json
import math
import os
import re
import shutil

import gymnasium as gym
import numpy as np
import pytest
import torch
import yaml
from stable_baselines3 import DQN
from stable_baselines3.common.callbacks import EvalCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv

from kukapick.agents import train_dqn
from kukapick.agents.evaluate import evaluate, load_policy, wilson_interval
from kukapick.agents.perception import OraclePerception, PerceivedTargetWrapper
from kukapick.agents.train_dqn import (DEFAULT_HYPERPARAMS, TrainSettings, load_hyperparams, restore_evaluations,
                                       train)
from kukapick.cli import main

TINY = ("learning_starts=50", "buffer_size=500", "batch_size=16")


def track_envs(monkeypatch):
    """The envs ``train`` makes from now on, as (seed, env); each env's ``was_closed`` is set by its close(),
    and ``reset_seeds`` holds the seeds each of its resets used (SB3 keeps them in ``_seeds`` until then)."""
    made = []

    def tracked(*args, **kwargs):
        env = make_vec_env(*args, **kwargs)
        close, reset = env.close, env.reset

        def flag_and_close():
            env.was_closed = True
            close()

        def recording_reset():
            env.reset_seeds.append(list(env._seeds))
            return reset()

        env.close, env.was_closed, env.reset, env.reset_seeds = flag_and_close, False, recording_reset, []
        made.append((kwargs["seed"], env))
        return env

    monkeypatch.setattr(train_dqn, "make_vec_env", tracked)
    return made


def resume(run, timesteps, **options):
    """Resume ``run`` with the tiny runs' options up to ``timesteps`` steps, without evaluations unless asked."""
    return train(TrainSettings(out_dir=run, timesteps=timesteps, resume=True, **{
        "overrides": TINY, "eval_every_steps": 1000, "eval_episodes": 1, "progress": False, "device": "cpu",
        **options}))


def last_checkpoint_steps(run):
    return DQN.load(run / "checkpoints" / "last.zip").num_timesteps


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "tiny"
    train(TrainSettings(out_dir=out, timesteps=200, overrides=TINY, eval_every_steps=100, eval_episodes=1,
                        checkpoint_every_steps=100, progress=False, device="cpu"))
    return out


def test_tiny_training_writes_model_checkpoint_config_that_load_and_act(tiny_run):
    for name in ("model.zip", "best_model.zip", "config.yml", "learning_curve.png",
                 "checkpoints/last.zip", "checkpoints/last_replay_buffer.pkl"):
        assert (tiny_run / name).is_file(), name
    model, obs_mode = load_policy(tiny_run / "model.zip")
    assert obs_mode == "state" and model.num_timesteps == 200
    env = gym.make("KukaPick-v0")
    obs, _ = env.reset(seed=0)
    action, _ = model.predict(obs, deterministic=True)
    assert 0 <= int(action) < 7
    env.close()


def test_resume_continues_the_step_count(tiny_run, tmp_path, monkeypatch):
    run = tmp_path / "run"  # a copy: the module's run stays as the other tests expect it
    shutil.copytree(tiny_run, run)
    learnt = []  # (the model's step count, steps asked) at each learn(): a fresh model would start at 0
    real_learn = DQN.learn

    def learn(model, total_timesteps, **options):
        learnt.append((model.num_timesteps, total_timesteps))
        return real_learn(model, total_timesteps, **options)
    monkeypatch.setattr(DQN, "learn", learn)
    train(TrainSettings(out_dir=run, timesteps=300, overrides=TINY, resume=True, eval_every_steps=1000,
                        eval_episodes=1, progress=False, device="cpu"))
    assert learnt == [(200, 100)]
    assert DQN.load(run / "model.zip").num_timesteps == 300


def test_a_resumed_run_keeps_its_evaluations_and_its_better_best_model(tiny_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    with np.load(run / "evaluations.npz") as data:
        earlier = {name: data[name] for name in data.files}
    unbeatable = earlier | {"results": np.full_like(earlier["results"], 1e9)}  # no later evaluation beats it
    np.savez(run / "evaluations.npz", **unbeatable)
    best = (run / "best_model.zip").read_bytes()
    steps = DQN.load(run / "checkpoints" / "last.zip").num_timesteps
    train(TrainSettings(out_dir=run, timesteps=steps + 100, overrides=TINY, resume=True, eval_every_steps=50,
                        eval_episodes=1, progress=False, device="cpu"))
    with np.load(run / "evaluations.npz") as data:
        assert len(data["timesteps"]) == len(earlier["timesteps"]) + 2       # the earlier rows, then two new ones
        assert np.array_equal(data["timesteps"][:len(earlier["timesteps"])], earlier["timesteps"])
        assert list(data["timesteps"][-2:]) == [steps + 50, steps + 100]
    assert (run / "best_model.zip").read_bytes() == best


def test_a_run_stopped_while_writing_its_evaluations_keeps_the_earlier_ones(tiny_run, tmp_path, monkeypatch):
    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    earlier = (run / "evaluations.npz").read_bytes()

    def stopped_midway(path, **arrays):  # a Ctrl-C after the file's first bytes
        with open(f"{path}.npz", "wb") as partial:
            partial.write(b"PK\x03\x04")
        raise KeyboardInterrupt
    monkeypatch.setattr(np, "savez", stopped_midway)
    steps = last_checkpoint_steps(run)
    with pytest.raises(train_dqn.TrainingInterrupted):
        resume(run, steps + 50, eval_every_steps=50)
    assert (run / "evaluations.npz").read_bytes() == earlier
    monkeypatch.undo()  # the next resume, from the interrupt's checkpoint, must not take up the unfinished write
    with np.load(run / "evaluations.npz") as data:
        evaluated = list(data["timesteps"])
    resume(run, steps + 100)  # no evaluation due: the unfinished file must not stand in for the evaluations
    with np.load(run / "evaluations.npz") as data:
        assert list(data["timesteps"]) == evaluated
    assert not list(run.glob(".evaluations*"))


def test_a_new_run_has_a_checkpoint_before_its_first_step(tmp_path, monkeypatch):
    at_start = []

    def stopped_at_once(model, total_timesteps, **options):  # as a kill -9 would: nothing saved after this
        at_start.append(sorted(path.name for path in (tmp_path / "run" / "checkpoints").iterdir()))
        raise KeyboardInterrupt
    monkeypatch.setattr(DQN, "learn", stopped_at_once)
    with pytest.raises(train_dqn.TrainingInterrupted):
        train(TrainSettings(out_dir=tmp_path / "run", timesteps=100, overrides=TINY, progress=False, device="cpu"))
    assert at_start == [["last.zip", "last_replay_buffer.pkl"]]


def test_resume_without_the_replay_buffer_names_it(tiny_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    (run / "checkpoints" / "last_replay_buffer.pkl").unlink()
    with pytest.raises(FileNotFoundError, match=r"nothing to resume: .*checkpoints/last_replay_buffer.pkl does not"):
        resume(run, 300)


def test_a_hyperparameter_file_without_n_timesteps_asks_for_timesteps(tmp_path):
    conf = tmp_path / "minimal.yml"
    conf.write_text("KukaPick-v0:\n  learning_rate: 0.001\n")
    with pytest.raises(ValueError, match=re.escape(f"{conf} gives no n_timesteps for KukaPick-v0: pass --timesteps")):
        train(TrainSettings(out_dir=tmp_path / "run", hyperparams_file=conf, progress=False))


def test_a_second_run_into_the_same_folder_is_refused(tiny_run):
    with pytest.raises(FileExistsError, match="--resume"):
        train(TrainSettings(out_dir=tiny_run, timesteps=10, progress=False))


def test_resume_refuses_other_settings_before_writing_anything(tiny_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    config, checkpoint = (run / "config.yml").read_bytes(), (run / "checkpoints" / "last.zip").read_bytes()
    steps = last_checkpoint_steps(run)
    for options, change in ((dict(overrides=TINY + ("gamma=0.9",)), "hyperparams.gamma: 0.97 -> 0.9"),
                            (dict(policy="seed"), "policy: 'default' -> 'seed'"),
                            (dict(n_envs=2), "n_envs: 1 -> 2"), (dict(seed=1), "seed: 0 -> 1")):
        with pytest.raises(ValueError, match=re.escape(change) + ".*choose another --out"):
            resume(run, steps + 50, **options)
    assert (run / "config.yml").read_bytes() == config
    assert (run / "checkpoints" / "last.zip").read_bytes() == checkpoint


def test_resume_rewrites_config_yml_only_for_a_new_step_count(tiny_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    saved = yaml.safe_load((run / "config.yml").read_text())
    inode = os.stat(run / "config.yml").st_ino
    own = {"eval_every_steps": None, "checkpoint_every_steps": None, "eval_episodes": None}  # the run's own
    resume(run, saved["total_timesteps"], **own)
    assert os.stat(run / "config.yml").st_ino == inode  # not rewritten
    resume(run, saved["total_timesteps"] + 20, **own)
    rewritten = yaml.safe_load((run / "config.yml").read_text())
    assert list(rewritten.items()) == list({**saved, "total_timesteps": saved["total_timesteps"] + 20}.items())


def test_a_resumed_run_keeps_its_own_intervals_unless_given(tiny_run, tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    assert yaml.safe_load((run / "config.yml").read_text())["intervals"] == {
        "eval_every_steps": 100, "eval_episodes": 1, "checkpoint_every_steps": 100}
    steps = last_checkpoint_steps(run)
    train(TrainSettings(out_dir=run, timesteps=steps + 100, overrides=TINY, resume=True, progress=False, device="cpu"))
    assert f"resuming {run} at step {steps} of {steps + 100}" in capsys.readouterr().out
    with np.load(run / "evaluations.npz") as data:
        assert data["timesteps"][-1] == steps + 100 and data["results"].shape[1] == 1  # every 100 steps, 1 episode
    assert last_checkpoint_steps(run) == steps + 100


def test_a_run_that_ended_past_its_total_resumes_with_its_own_total(tmp_path):
    run = tmp_path / "run"  # SB3 collects train_freq (4) steps at a time: 202 ends at 204
    train(TrainSettings(out_dir=run, timesteps=202, overrides=TINY, eval_every_steps=1000, eval_episodes=1,
                        progress=False, device="cpu"))
    assert last_checkpoint_steps(run) == 204
    resume(run, None)
    resume(run, 202)
    assert last_checkpoint_steps(run) == 204


def test_a_run_from_before_config_yml_held_its_intervals_keeps_config_yml_as_it_is(tiny_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    config = yaml.safe_load((run / "config.yml").read_text())
    del config["intervals"]
    (run / "config.yml").write_text(yaml.safe_dump(config, sort_keys=False))
    written = (run / "config.yml").read_bytes()
    train(TrainSettings(out_dir=run, resume=True, overrides=TINY, progress=False, device="cpu"))
    assert (run / "config.yml").read_bytes() == written  # no defaults recorded as the run's own


def test_an_older_runs_evaluation_interval_and_episodes_are_read_from_its_evaluations(tmp_path):
    from kukapick.agents.train_dqn import _logged_intervals

    np.savez(tmp_path / "rows.npz", timesteps=np.array([300, 600, 900]), results=np.zeros((3, 4)), ep_lengths=np.zeros((3, 4)))
    assert _logged_intervals(tmp_path / "rows.npz") == {"eval_every_steps": 300, "eval_episodes": 4}
    np.savez(tmp_path / "row.npz", timesteps=np.array([500]), results=np.zeros((1, 2)), ep_lengths=np.zeros((1, 2)))
    assert _logged_intervals(tmp_path / "row.npz") == {"eval_every_steps": 500, "eval_episodes": 2}
    assert _logged_intervals(tmp_path / "missing.npz") == {}


def test_resuming_to_fewer_steps_than_done_is_refused(tiny_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    config = (run / "config.yml").read_bytes()
    with pytest.raises(ValueError, match=r"is at step 200 already: --timesteps 100 .* give at least 200"):
        resume(run, 100)
    assert (run / "config.yml").read_bytes() == config


def test_a_copied_run_resumes_logging_into_its_own_folder(tiny_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    original_logs = sorted((tiny_run / "tensorboard").rglob("*"))
    copied_events = len(list((run / "tensorboard").rglob("events.*")))
    resume(run, last_checkpoint_steps(run) + 20)
    assert sorted((tiny_run / "tensorboard").rglob("*")) == original_logs
    assert len(list((run / "tensorboard").rglob("events.*"))) == copied_events + 1


def test_a_resumed_run_goes_on_with_new_env_seeds(tmp_path, monkeypatch):
    made = track_envs(monkeypatch)
    train(TrainSettings(out_dir=tmp_path / "run", timesteps=60, overrides=TINY, eval_every_steps=1000,
                        progress=False, device="cpu"))
    resume(tmp_path / "run", 100)
    assert [seed for seed, _ in made] == [0, 10_000, 60, 10_060]  # training, evaluation; then both moved on by 60
    assert made[0][1].reset_seeds[0] == [0] and made[2][1].reset_seeds[0] == [60]  # what the first episodes used


def test_a_resume_without_timesteps_goes_on_to_the_run_s_own_total(tiny_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    total = yaml.safe_load((run / "config.yml").read_text())["total_timesteps"]
    resume(run, None)
    assert yaml.safe_load((run / "config.yml").read_text())["total_timesteps"] == total  # not the file's n_timesteps
    assert DQN.load(run / "model.zip").num_timesteps == total


def test_a_resumed_run_checkpoints_every_steps_after_its_start(tiny_run, tmp_path, monkeypatch):
    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    steps, saved_at = last_checkpoint_steps(run), []
    save = train_dqn.AtomicCheckpoint.save

    def recording_save(self):
        saved_at.append(self.num_timesteps)
        save(self)

    monkeypatch.setattr(train_dqn.AtomicCheckpoint, "save", recording_save)
    resume(run, steps + 150, checkpoint_every_steps=100)
    assert saved_at == [steps + 100]


def test_a_corrupt_evaluations_file_is_named(tiny_run, tmp_path):
    evaluation = EvalCallback(DummyVecEnv([lambda: gym.make("CartPole-v1")]))
    written = (tiny_run / "evaluations.npz").read_bytes()
    broken = tmp_path / "evaluations.npz"
    for content, problem in ((written[:len(written) // 2], "BadZipFile"), (b"", "EOFError")):
        broken.write_bytes(content)
        with pytest.raises(ValueError, match=re.escape(str(broken)) + f".*{problem}"):
            restore_evaluations(evaluation, broken, 1, 200)
    np.savez(broken, timesteps=np.arange(2))  # no results
    with pytest.raises(ValueError, match=re.escape(str(broken)) + ".*results"):
        restore_evaluations(evaluation, broken, 1, 200)


def test_resume_keeps_only_evaluations_up_to_its_checkpoint_and_of_its_episode_count(tiny_run, tmp_path, capsys):
    evaluation = EvalCallback(DummyVecEnv([lambda: gym.make("CartPole-v1")]))
    evaluations = tmp_path / "evaluations.npz"
    np.savez(evaluations, timesteps=np.array([100, 200, 300]), results=np.array([[1.0], [2.0], [9.0]]),
             ep_lengths=np.array([[5], [5], [5]]))
    restore_evaluations(evaluation, evaluations, 1, 200)  # killed after the evaluation at 300, checkpointed at 200
    assert evaluation.evaluations_timesteps == [100, 200] and evaluation.best_mean_reward == 2.0
    assert "1 evaluation(s) after the checkpoint's step 200 left out" in capsys.readouterr().out
    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    written = (run / "evaluations.npz").read_bytes()
    with pytest.raises(ValueError, match=r"evaluations of 1 episodes each: resume with --eval-episodes 1, not 3"):
        resume(run, last_checkpoint_steps(run) + 100, eval_every_steps=50, eval_episodes=3)
    assert (run / "evaluations.npz").read_bytes() == written  # SB3 used to leave it holding timesteps only


def test_a_resume_to_another_total_keeps_epsilon_s_decay_in_steps(tiny_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    model = DQN.load(run / "checkpoints" / "last.zip")
    planned, decay_steps = model._total_timesteps, model.exploration_fraction * model._total_timesteps
    train_dqn.keep_exploration_steps(model, 10 * planned)
    assert model.exploration_fraction * 10 * planned == pytest.approx(decay_steps)
    progress_remaining = 1 - planned / (10 * planned)  # at the step the checkpoint was written, of the new total
    assert model.exploration_schedule(progress_remaining) == pytest.approx(model.exploration_final_eps)
    # a resume to a shorter total learns nothing but saves the model: the next resume must not scale twice
    train_dqn.keep_exploration_steps(model, planned // 2)
    train_dqn.keep_exploration_steps(model, 4 * planned)
    assert model.exploration_fraction * 4 * planned == pytest.approx(decay_steps)


def test_a_model_that_cannot_be_built_leaves_no_run_and_no_open_envs(tmp_path, monkeypatch):
    made = track_envs(monkeypatch)
    settings = dict(out_dir=tmp_path / "run", timesteps=60, eval_every_steps=1000, progress=False, device="cpu")
    with pytest.raises(ValueError, match=r"with --hp .*policy_kwargs=dict\(foo=1\) do not build a DQN: .*foo"):
        train(TrainSettings(overrides=TINY + ("policy_kwargs=dict(foo=1)",), **settings))
    assert not (tmp_path / "run" / "config.yml").exists()
    assert made and all(env.was_closed for _, env in made)
    train(TrainSettings(overrides=TINY, **settings))  # the same folder takes the corrected run
    assert (tmp_path / "run" / "model.zip").is_file()


def test_seed_policy_refuses_a_policy_kwargs_override_it_would_ignore(tmp_path):
    with pytest.raises(ValueError, match=r"--hp policy_kwargs=\.\.\. would be ignored: --policy seed brings its own"):
        train(TrainSettings(out_dir=tmp_path / "seed", policy="seed", timesteps=60,
                            overrides=TINY + ("policy_kwargs=dict(net_arch=[32, 32])",), progress=False))
    assert not (tmp_path / "seed").exists()


def test_seed_policy_uses_the_original_net(tmp_path):
    train(TrainSettings(out_dir=tmp_path / "seed", policy="seed", timesteps=60, overrides=TINY,
                        eval_every_steps=1000, progress=False, device="cpu"))
    model, obs_mode = load_policy(tmp_path / "seed" / "model.zip")
    assert obs_mode == "seed"
    layers = [m for m in model.q_net.q_net if isinstance(m, torch.nn.Linear)]
    assert [layer.out_features for layer in layers] == [10, 10, 10, 7]
    assert any(isinstance(m, torch.nn.Tanh) for m in model.q_net.q_net)


def test_evaluation_is_deterministic_and_parallel_equals_serial(tiny_run, capsys):
    serial, serial_rows = evaluate(tiny_run / "model.zip", episodes=4)
    assert "evaluating" not in capsys.readouterr().err
    again, again_rows = evaluate(tiny_run / "model.zip", episodes=4, progress=True)
    bar = capsys.readouterr().err
    assert "evaluating: 100%" in bar and "4/4" in bar
    parallel, parallel_rows = evaluate(tiny_run / "model.zip", episodes=4, workers=2)
    strip = lambda rows: [{k: v for k, v in r.items() if not k.endswith("_ms")} for r in rows]  # noqa: E731
    assert strip(serial_rows) == strip(again_rows) == strip(parallel_rows)
    assert serial["episodes"] == 4 == sum(c["episodes"] for c in serial["per_class"].values())
    assert serial["successes"] == sum(c["successes"] for c in serial["per_class"].values())
    assert sum(b["episodes"] for b in serial["per_size"].values()) == 4


def test_evaluate_cli_writes_json_and_csv(tiny_run, tmp_path, capsys):
    report, table = tmp_path / "report.json", tmp_path / "episodes.csv"
    command = ["evaluate", "--model", str(tiny_run / "model.zip"), "--episodes", "2", "--json", str(report),
               "--csv", str(table)]
    assert main(command) == 0
    data = json.loads(report.read_text())
    assert {"episodes", "successes", "success_rate", "ci95", "mean_step_ms", "per_class"} <= set(data)
    assert len(table.read_text().strip().splitlines()) == 3
    printed = capsys.readouterr().out
    failed = {cause: count for cause, count in data["failures"].items() if count}
    assert all(f"{cause} {count}" in printed for cause, count in failed.items()) and "replacing" not in printed
    assert main(command) == 0
    assert f"replacing {report}" in (printed := capsys.readouterr().out) and f"replacing {table}" in printed


def test_wilson_interval_matches_hand_computation():
    # 85 of 100, z = 1.96: centre (0.85 + 1.9208/100) / 1.038415, half-width 1.96 sqrt(0.1275/100 + 0.00009604) / 1.038415
    low, high = wilson_interval(85, 100)
    centre = (0.85 + 1.959964**2 / 200) / (1 + 1.959964**2 / 100)
    half = 1.959964 * math.sqrt(0.85 * 0.15 / 100 + 1.959964**2 / 40000) / (1 + 1.959964**2 / 100)
    assert (low, high) == pytest.approx((centre - half, centre + half))
    assert (low, high) == pytest.approx((0.7672, 0.9069), abs=1e-4)
    assert wilson_interval(0, 10)[0] == 0.0 and wilson_interval(10, 10)[1] == pytest.approx(1.0)


def test_bad_inputs_get_clear_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="model not found"):
        load_policy(tmp_path / "missing.zip")
    with pytest.raises(IsADirectoryError, match="is a folder, not a DQN zip"):
        load_policy(tmp_path)
    (tmp_path / "junk.zip").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="junk.zip"):
        load_policy(tmp_path / "junk.zip")
    other = DQN("MlpPolicy", gym.make("CartPole-v1"))
    other.save(tmp_path / "cartpole.zip")
    with pytest.raises(ValueError, match=r"shape \(4,\)"):
        load_policy(tmp_path / "cartpole.zip")
    with pytest.raises(ValueError, match="episodes"):
        evaluate(tmp_path / "cartpole.zip", episodes=-1)


def test_hyperparams_file_and_overrides():
    params = load_hyperparams(DEFAULT_HYPERPARAMS, ("batch_size=32", "gamma=0.9"))
    assert params["batch_size"] == 32 and params["gamma"] == 0.9
    assert params["policy_kwargs"] == {"net_arch": [64, 64]}
    with pytest.raises(ValueError, match="key=value"):
        load_hyperparams(DEFAULT_HYPERPARAMS, ("batch_size",))


def test_policy_kwargs_are_parsed_not_executed(tmp_path):
    conf, ran = tmp_path / "bad.yml", tmp_path / "ran"  # the payload's side effect shows whether it ran
    conf.write_text(f"KukaPick-v0:\n  policy_kwargs: \"dict(net_arch=[__import__('pathlib').Path(r'{ran}').touch()])\"\n")
    with pytest.raises(ValueError, match="policy_kwargs"):
        load_hyperparams(conf)
    assert not ran.exists()


def test_overrides_read_exponents_without_a_dot_as_numbers():
    params = load_hyperparams(DEFAULT_HYPERPARAMS, ("learning_rate=1e-4", "exploration_final_eps=5E-2",
                                                    "batch_size=32", "policy=MlpPolicy", "buffer_size=1e4"))
    assert type(params["buffer_size"]) is int and params["buffer_size"] == 10_000
    assert type(params["learning_rate"]) is float and params["learning_rate"] == 1e-4
    assert type(params["exploration_final_eps"]) is float and params["exploration_final_eps"] == 0.05
    assert type(params["batch_size"]) is int and params["policy"] == "MlpPolicy"


def test_unknown_hyperparameters_are_named_with_their_source(tmp_path):
    with pytest.raises(ValueError, match=r"override 'lerning_rate=1e-3': 'lerning_rate' is not a DQN hyperparameter"):
        load_hyperparams(DEFAULT_HYPERPARAMS, ("lerning_rate=1e-3",))
    with pytest.raises(ValueError, match="'seed' is not"):  # kukapick train's --seed sets it
        load_hyperparams(DEFAULT_HYPERPARAMS, ("seed=3",))
    conf = tmp_path / "typo.yml"
    conf.write_text("KukaPick-v0:\n  n_timesteps: 100\n  bufer_size: 500\n")
    with pytest.raises(ValueError, match=re.escape(str(conf)) + ": 'bufer_size' is not"):
        load_hyperparams(conf)


@pytest.mark.parametrize(("key", "hint"), [("n_envs", "pass --n-envs"), ("normalize", "VecNormalize"),
                                           ("frame_stack", "stacks no frames")])
def test_zoo_settings_train_does_not_apply_are_refused(key, hint):
    with pytest.raises(ValueError, match=f"override '{key}=2': the zoo's '{key}' is not applied here .*{hint}"):
        load_hyperparams(DEFAULT_HYPERPARAMS, (f"{key}=2",))


def test_a_hyperparameter_file_that_is_not_yaml_is_named(tmp_path):
    for name, content in (("broken.yml", b"KukaPick-v0: [1\n"), ("image.png", b"\x89PNG\r\n")):
        conf = tmp_path / name
        conf.write_bytes(content)
        with pytest.raises(ValueError, match=re.escape(f"{conf} is not a YAML file")):
            load_hyperparams(conf)


@pytest.mark.parametrize(("override", "message"), [
    ("learning_rate=abc", "learning_rate must be a number, got 'abc'"),
    ("gamma=2x", "gamma must be a number, got '2x'"),
    ("gamma=true", "gamma must be a number, got True"),
    ("exploration_fraction=nan", "exploration_fraction must be a number, got 'nan'"),
    ("learning_starts=10.5", "learning_starts must be a whole number, got 10.5"),
    ("train_freq=0", "train_freq must be at least 1, got 0"),
    ("batch_size=0", "batch_size must be at least 1, got 0"),
    ("learning_starts=-1", "learning_starts must be at least 0, got -1"),
    ("gradient_steps=0", "gradient_steps must be -1 (as many as steps collected) or at least 1, got 0"),
    ("train_freq=[0, step]", "train_freq's frequency must be a whole number of at least 1, got [0, 'step']"),
])
def test_a_hyperparameter_of_the_wrong_kind_is_named_before_any_step(tmp_path, override, message):
    with pytest.raises(ValueError, match=re.escape(f"override {override!r}: {message}")):
        train(TrainSettings(out_dir=tmp_path / "run", timesteps=100, overrides=(override,), progress=False))
    assert not (tmp_path / "run").exists()
    conf = tmp_path / "typed.yml"
    conf.write_text("KukaPick-v0:\n  n_timesteps: 100\n  batch_size: many\n")
    with pytest.raises(ValueError, match=re.escape(str(conf)) + ": batch_size must be a number, got 'many'"):
        load_hyperparams(conf)
    assert load_hyperparams(DEFAULT_HYPERPARAMS, ("train_freq=[4, step]",))["train_freq"] == [4, "step"]
    whole = load_hyperparams(DEFAULT_HYPERPARAMS, ("batch_size=128.0",))  # SB3 samples with it: an int
    assert type(whole["batch_size"]) is int and type(whole["n_timesteps"]) is int  # the YAML's !!float 2.5e5


def test_policy_kwargs_name_only_the_known_activations():
    for activation in ("nn.GELU", "foo.bar", "print()"):
        named = rf"policy_kwargs\.activation_fn .*nn\.Tanh, nn\.ReLU.*{re.escape(activation)}"
        with pytest.raises(ValueError, match=named):
            load_hyperparams(DEFAULT_HYPERPARAMS, (f"policy_kwargs=dict(activation_fn={activation})",))
    with pytest.raises(ValueError, match="policy_kwargs must be dict"):
        load_hyperparams(DEFAULT_HYPERPARAMS, ("policy_kwargs=dict(net_arch=[64,",))


def test_oracle_perception_leaves_the_observation_unchanged():
    env = PerceivedTargetWrapper(gym.make("KukaPick-v0"), OraclePerception())
    raw = gym.make("KukaPick-v0")
    wrapped_obs, info = env.reset(seed=5)
    raw_obs, _ = raw.reset(seed=5)
    np.testing.assert_allclose(wrapped_obs, raw_obs, atol=1e-6)
    assert np.array_equal(info["perceived_target_position"], info["target_position"])


def test_evaluation_video_is_a_gif_per_recorded_episode(tiny_run, tmp_path):
    import imageio.v3 as iio

    evaluate(tiny_run / "model.zip", episodes=3, video_dir=tmp_path, video_episodes=2)
    gifs = sorted(tmp_path.glob("seed_*.gif"))
    assert [g.name for g in gifs] == ["seed_1000000.gif", "seed_1000001.gif"]
    frames = iio.imread(gifs[0], index=None)
    assert frames.ndim == 4 and frames.shape[0] >= 2
    parallel = tmp_path / "parallel"  # with several workers, still the first seeds' episodes
    evaluate(tiny_run / "model.zip", episodes=3, workers=2, video_dir=parallel, video_episodes=3)
    assert [g.name for g in sorted(parallel.glob("seed_*.gif"))] == [f"seed_100000{i}.gif" for i in range(3)]


def test_rl_zoo3_trains_our_env_with_our_yaml(tmp_path):
    import os
    import subprocess
    import sys

    command = [sys.executable, "-m", "rl_zoo3.train", "--algo", "dqn", "--env", "KukaPick-v0",
               "--gym-packages", "kukapick", "--conf-file", str(DEFAULT_HYPERPARAMS), "-n", "300",
               "-f", str(tmp_path), "--seed", "0", "--eval-freq", "-1",
               "--hyperparams", "learning_starts:100", "buffer_size:1000"]
    # SB3's logger writes into a new /tmp/SB3-<time> folder unless SB3_LOGDIR names one.
    environment = {**os.environ, "SB3_LOGDIR": str(tmp_path / "sb3_log")}
    result = subprocess.run(command, capture_output=True, text=True, timeout=300, env=environment)
    assert result.returncode == 0, result.stderr[-2000:]
    assert list(tmp_path.glob("dqn/KukaPick-v0_1/KukaPick-v0.zip"))
    assert (tmp_path / "sb3_log").is_dir()


def test_ctrl_c_keeps_a_usable_model_and_checkpoint(tmp_path, monkeypatch):
    from kukapick.agents import train_dqn

    def interrupt(self):
        if self.num_timesteps >= 80:
            raise KeyboardInterrupt
        return True

    monkeypatch.setattr(train_dqn.AtomicCheckpoint, "_on_step", interrupt)
    with pytest.raises(train_dqn.TrainingInterrupted, match="interrupted at step 80") as stopped:
        train(TrainSettings(out_dir=tmp_path / "run", timesteps=10_000, overrides=TINY, eval_every_steps=1000,
                            progress=False, device="cpu"))
    model, _ = load_policy(stopped.value.model_path)
    assert model.num_timesteps == 80
    assert DQN.load(tmp_path / "run" / "checkpoints" / "last.zip").num_timesteps == 80



def test_an_interrupted_cli_training_saves_and_exits_130(tmp_path, monkeypatch, capsys):
    from kukapick.cli import main

    def interrupt(self):
        if self.num_timesteps >= 30:
            raise KeyboardInterrupt
        return True

    monkeypatch.setattr(train_dqn.AtomicCheckpoint, "_on_step", interrupt)
    assert main(["train", "--out", str(tmp_path / "run"), "--timesteps", "1000", "--no-progress", "--device", "cpu",
                 "--hp", *TINY]) == 130
    printed = capsys.readouterr()
    assert f"model written to {tmp_path / 'run' / 'model.zip'} at step 30; --resume goes on" in printed.out
    assert "kukapick: interrupted" in printed.err


def test_ctrl_c_with_worker_processes_closes_every_env_and_draws_the_curve(tmp_path, monkeypatch):
    class EndedWorkers(DummyVecEnv):
        """A SubprocVecEnv after Ctrl-C: its workers got the interrupt too, so closing fails on their pipes."""

        def close(self):
            super().close()
            raise EOFError

    def interrupt(self):
        if self.num_timesteps >= 40:
            raise KeyboardInterrupt
        return True

    monkeypatch.setattr(train_dqn, "SubprocVecEnv", EndedWorkers)
    monkeypatch.setattr(train_dqn.AtomicCheckpoint, "_on_step", interrupt)
    made = track_envs(monkeypatch)
    with pytest.raises(train_dqn.TrainingInterrupted) as stopped:
        train(TrainSettings(out_dir=tmp_path / "run", n_envs=2, timesteps=10_000, overrides=TINY,
                            eval_every_steps=20, eval_episodes=1, progress=False, device="cpu"))
    assert load_policy(stopped.value.model_path)[0].num_timesteps == 40
    assert [type(env) for _, env in made] == [EndedWorkers, DummyVecEnv]
    assert all(env.was_closed for _, env in made)
    assert (tmp_path / "run" / "learning_curve.png").is_file()


def test_an_evaluation_that_fails_midway_still_closes_its_pybullet_client(monkeypatch):
    import pybullet as p

    import kukapick.agents.evaluate as evaluate_module

    class FailingPolicy:
        def predict(self, obs, deterministic=True):
            raise RuntimeError("policy failed")

    made, make = [], train_dqn.make_env
    monkeypatch.setattr(train_dqn, "make_env", lambda *args, **kwargs: made.append(make(*args, **kwargs)) or made[-1])
    monkeypatch.setattr(evaluate_module, "load_policy", lambda path: (FailingPolicy(), "state"))
    with pytest.raises(RuntimeError, match="policy failed"):
        evaluate_module.run_episodes("unused.zip", [0], "oracle")
    assert not p.isConnected(physicsClientId=made[0].unwrapped.sim.client_id)

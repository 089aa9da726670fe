import json
import subprocess
import sys

import pytest

from kukapick.cli import main


def test_building_the_parser_imports_neither_torch_nor_pybullet():
    # every kukapick command builds the whole parser first: `kukapick report` must not wait for torch
    code = ("import sys; from kukapick.cli import build_parser; build_parser(); "
            "print(sorted(name for name in ('torch', 'pybullet', 'sklearn') if name in sys.modules))")
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip() == "[]"


def test_env_demo_prints_success_count_and_writes_json(tmp_path, capsys):
    report = tmp_path / "demo.json"
    assert main(["env", "demo", "--episodes", "2", "--json", str(report)]) == 0
    printed = capsys.readouterr().out
    summary = json.loads(report.read_text())
    classes = summary["per_class"]
    assert (f"scripted oracle picked {summary['successes']}/2 (duck {classes['duck']['successes']}/"
            f"{classes['duck']['episodes']}, ball {classes['ball']['successes']}/{classes['ball']['episodes']})") in printed
    assert summary["episodes"] == 2 and summary["successes"] == sum(c["successes"] for c in summary["per_class"].values())
    assert sum(c["episodes"] for c in summary["per_class"].values()) == 2


def test_env_render_writes_pngs(tmp_path):
    assert main(["env", "render", "--out", str(tmp_path)]) == 0
    assert {p.name for p in tmp_path.iterdir()} >= {"detector_rgb.png", "observer_depth.png"}


def test_bad_episode_count_is_rejected(capsys):
    import pytest

    with pytest.raises(SystemExit) as exit_info:
        main(["env", "demo", "--episodes", "0"])
    assert exit_info.value.code == 2
    assert "positive" in capsys.readouterr().err


def _sleep_long(started) -> None:
    import time

    started.set()
    time.sleep(30)


def test_sigterm_interrupts_a_command_as_ctrl_c_does(monkeypatch, capsys):
    import os
    import signal

    from kukapick import cli

    def terminated(args):
        os.kill(os.getpid(), signal.SIGTERM)
        raise AssertionError("SIGTERM did not interrupt the command")

    before = signal.getsignal(signal.SIGTERM)
    monkeypatch.setattr(cli, "_env_demo", terminated)
    assert main(["env", "demo"]) == 130
    assert "interrupted" in capsys.readouterr().err
    assert signal.getsignal(signal.SIGTERM) is before  # main leaves the caller's handler as it was


def test_a_forked_worker_still_ends_on_sigterm():
    import multiprocessing
    import signal

    from kukapick.cli import sigterm_interrupts

    fork = multiprocessing.get_context("fork")
    started = fork.Event()
    with sigterm_interrupts():
        worker = fork.Process(target=_sleep_long, args=(started,))
        worker.start()
        # a signal in the microseconds between fork and Python's reset of the child's signal state is lost
        # (CPython clears pending signals there); pool workers are stopped long after
        assert started.wait(10)
        worker.terminate()
        worker.join(10)
    assert worker.exitcode == -signal.SIGTERM  # ended by the signal, not by a KeyboardInterrupt traceback


def test_detector_train_passes_every_option_on(monkeypatch, tmp_path):
    from kukapick.detection import train

    passed = []
    monkeypatch.setattr(train, "train_detector", lambda settings: passed.append(settings) or {"best_val_map": 0.5})
    assert main(["detector", "train", "--data", str(tmp_path), "--out", str(tmp_path / "run"), "--preset", "quick",
                 "--max-train-images", "10", "--epochs", "2"]) == 0
    assert passed[0].max_train_images == 10 and passed[0].epochs == 2 and passed[0].backbone == "tiny"
    assert passed[0].learning_rate == 0.02  # the quick preset's
    assert main(["detector", "train", "--data", str(tmp_path), "--out", str(tmp_path / "run"), "--resume"]) == 0
    assert passed[1].learning_rate is None  # the resumed run's own rate, not the preset's


def test_pipeline_evaluates_the_dqn_it_is_given_and_names_a_missing_one(tmp_path, capsys, monkeypatch):
    import kukapick.mapping.run_pipeline as run_pipeline_module

    given = {}
    monkeypatch.setattr(run_pipeline_module, "run_pipeline",
                        lambda preset, workdir, json_path=None, dqn=None: given.update(dqn=dqn) or
                        {"successes": 1, "episodes": 1, "failures": {}})
    main(["pipeline", "--workdir", str(tmp_path / "work"), "--dqn", str(tmp_path / "mine.zip")])
    assert given["dqn"] == tmp_path / "mine.zip"
    main(["pipeline", "--workdir", str(tmp_path / "work")])
    assert given["dqn"] == run_pipeline_module.SHIPPED_DQN
    monkeypatch.undo()
    assert main(["pipeline", "--workdir", str(tmp_path / "work"), "--dqn", str(tmp_path / "none.zip")]) == 2
    assert "model not found" in capsys.readouterr().err and not (tmp_path / "work").exists()


@pytest.mark.parametrize("command, shown", [(["evaluate"], "(default: 100)"), (["sanet", "train"], "--seed SEED           default: 0"),
                                            (["train"], "(default: 10000;")])
def test_every_option_s_help_shows_its_default(capsys, command, shown):
    with pytest.raises(SystemExit):
        main([*command, "--help"])
    assert shown in capsys.readouterr().out


@pytest.mark.parametrize("arguments, message", [
    (["env", "demo", "--seed", "-1"], "argument --seed: must be a non-negative integer below 2**31, got -1"),
    (["env", "demo", "--seed", "abc"], "argument --seed: must be a non-negative integer below 2**31, got abc"),
    (["train", "--out", "r", "--seed", "4294967296"], "argument --seed: must be a non-negative integer below 2**31"),
    (["detector", "train", "--data", "d", "--out", "r", "--learning-rate", "nan"],
     "argument --learning-rate: must be a positive, finite number, got nan"),
    (["detector", "train", "--data", "d", "--out", "r", "--learning-rate", "-1"],
     "argument --learning-rate: must be a positive, finite number, got -1"),
    (["detector", "dataset", "--out", "d", "--split", "nan", "0.5", "0.5"],
     "argument --split: must be a fraction from 0 to 1, got nan"),
    (["sanet", "train", "--data", "d", "--out", "r", "--lr", "inf"], "argument --lr: must be a positive, finite number, got inf"),
    (["sanet", "dataset", "--out", "d", "--episodes", "2", "--dqn-fraction", "1.5"],
     "argument --dqn-fraction: must be a fraction from 0 to 1, got 1.5"),
    (["env", "demo", "--episodes", "2.5"], "argument --episodes: must be a positive integer, got 2.5"),
    (["sanet", "observe", "--model", "m.pt", "--out", "o.csv", "--seed", "-2"], "argument --seed: must be a non-negative"),
    (["evaluate", "--model", "m.zip", "--json", "{file}/sub/report.json"], "argument --json: {file} is a file, not a folder"),
    (["detector", "dataset", "--out", "{file}"], "argument --out: {file} is a file, not a folder"),
    (["sanet", "observe", "--model", "m.pt", "--out", "{folder}"], "argument --out: {folder} is a folder, not a file"),
])
def test_a_bad_seed_or_output_path_is_named_before_any_work(tmp_path, capsys, arguments, message):
    (tmp_path / "a_file").write_text("")
    paths = {"file": str(tmp_path / "a_file"), "folder": str(tmp_path)}
    with pytest.raises(SystemExit) as exit_info:
        main([argument.format(**paths) for argument in arguments])
    assert exit_info.value.code == 2 and message.format(**paths) in capsys.readouterr().err


def test_an_os_error_naming_its_path_is_a_clean_error(monkeypatch, tmp_path, capsys):
    import kukapick.cli as cli

    def fails(args):
        raise NotADirectoryError(20, "Not a directory", str(tmp_path / "x"))
    monkeypatch.setattr(cli, "_env_demo", fails)
    assert main(["env", "demo"]) == 2
    assert f"kukapick: error: [Errno 20] Not a directory: '{tmp_path / 'x'}'" in capsys.readouterr().err


def test_a_detector_given_to_an_oracle_evaluation_is_refused_not_ignored(capsys):
    assert main(["evaluate", "--model", "models/dqn_default.zip", "--episodes", "1", "--detector", "runs/det"]) == 2
    assert "--detector takes effect only with --perception detector: the oracle reads" in capsys.readouterr().err
    assert main(["evaluate", "--model", "models/dqn_default.zip", "--episodes", "1", "--redetect-every", "5",
                 "--mapping", "runs/map", "--detector", "runs/det"]) == 2
    assert ("--detector, --mapping and --redetect-every take effect only with --perception detector"
            in capsys.readouterr().err)


def test_video_episodes_without_video_are_refused_and_video_alone_saves_the_default_count(monkeypatch, capsys, tmp_path):
    import kukapick.agents.evaluate as evaluate_module

    assert main(["evaluate", "--model", "models/dqn_default.zip", "--episodes", "1", "--video-episodes", "2"]) == 2
    assert "--video-episodes takes effect only with --video DIR" in capsys.readouterr().err
    asked = {}

    def evaluate(model_path, **options):
        asked.update(options)
        raise RuntimeError("stop here")
    monkeypatch.setattr(evaluate_module, "evaluate", evaluate)
    gifs = str(tmp_path / "gifs")
    for flags, count in ((["--video", gifs], evaluate_module.VIDEO_EPISODES), (["--video", gifs, "--video-episodes", "5"], 5)):
        with pytest.raises(RuntimeError, match="stop here"):
            main(["evaluate", "--model", "models/dqn_default.zip", "--episodes", "1", *flags])
        assert asked["video_episodes"] == count


def test_a_missing_detector_or_mapping_run_is_named_with_its_flag(tmp_path, capsys):
    for flag in ("--detector", "--mapping"):
        assert main(["evaluate", "--model", "models/dqn_default.zip", "--episodes", "1", "--perception", "detector",
                     flag, str(tmp_path / "nowhere")]) == 2
        assert f"{flag} {tmp_path / 'nowhere'}: no such run folder or file" in capsys.readouterr().err


def test_detector_perception_passes_only_the_options_given(tmp_path):
    import kukapick.cli as cli

    parser = cli.build_parser()
    detector, mapping = str(tmp_path / "d"), str(tmp_path / "m")
    (tmp_path / "d").mkdir(), (tmp_path / "m").mkdir()
    args = parser.parse_args(["evaluate", "--model", "m.zip", "--perception", "detector", "--detector", detector,
                              "--mapping", mapping])
    assert cli._perception_options(args) == {"detector": detector, "mapping": mapping}  # VisionPerception's own default
    args = parser.parse_args(["evaluate", "--model", "m.zip", "--perception", "detector", "--redetect-every", "3"])
    assert cli._perception_options(args) == {"redetect_every": 3}


@pytest.mark.parametrize("gpus, device, message", [
    (0, "cuda", "argument --device: cuda: torch finds no GPU on this machine (give --device cpu)"),
    (1, "cuda:1", "argument --device: cuda:1: torch finds 1 GPU(s) here, cuda:0 to cuda:0"),
])
def test_a_gpu_that_is_not_there_is_named_before_any_work(monkeypatch, capsys, gpus, device, message):
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: gpus > 0)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: gpus)
    with pytest.raises(SystemExit) as exit_info:
        main(["sanet", "train", "--data", "d", "--out", "r", "--device", device])
    assert exit_info.value.code == 2 and message in capsys.readouterr().err


def test_observe_names_a_shard_that_is_a_folder_or_missing(tmp_path, capsys):
    for shard in (tmp_path, tmp_path / "episode_00000.npz"):
        assert main(["sanet", "observe", "--model", "m.pt", "--out", str(tmp_path / "o.csv"), "--shard", str(shard)]) == 2
        assert f"--shard {shard}: no such episode file (give DIR/episode_*.npz)" in capsys.readouterr().err


@pytest.mark.parametrize("arguments, message", [
    (["detector", "eval", "--model", "m", "--data", "d", "--device", "tpu"], "argument --device: must be cpu, cuda or cuda:N"),
    (["train", "--out", "r", "--device", "gpu"], "argument --device: must be cpu, cuda or cuda:N, got 'gpu'"),
    (["detector", "predict", "a.png", "--model", "m", "--score", "1.5"], "argument --score: must be a detection score"),
])
def test_a_bad_device_or_score_is_named_before_any_work(capsys, arguments, message):
    with pytest.raises(SystemExit) as exit_info:
        main(arguments)
    assert exit_info.value.code == 2 and message in capsys.readouterr().err


def test_more_mistakes_are_named_before_any_work(tmp_path, capsys):
    (tmp_path / "junk.zip").write_bytes(b"not a zip")
    assert main(["pipeline", "--workdir", str(tmp_path / "work"), "--dqn", str(tmp_path / "junk.zip")]) == 2
    assert "junk.zip is not a stable-baselines3 DQN model" in capsys.readouterr().err
    assert not (tmp_path / "work").exists()  # refused before the first stage
    (tmp_path / "conf.csv").write_text("a,b\n1,2\n")
    assert main(["train", "--out", str(tmp_path / "run"), "--conf", str(tmp_path / "conf.csv")]) == 2
    assert "conf.csv is not a zoo hyperparameter file: its YAML is a str" in capsys.readouterr().err
    assert main(["sanet", "eval", "--run", str(tmp_path / "run"), "--merge"]) == 2
    assert "--merge adds to the --json file of an earlier sanet eval: give --json PATH" in capsys.readouterr().err
    assert main(["sanet", "baseline", "--data", str(tmp_path / "junk.zip"), "--test-data", str(tmp_path)]) == 2
    assert f"{tmp_path / 'junk.zip'}: no such dataset folder (a file)" in capsys.readouterr().err


def test_observe_given_a_run_folder_names_the_model_file_to_give(tmp_path, capsys):
    assert main(["sanet", "observe", "--model", str(tmp_path), "--out", str(tmp_path / "o.csv")]) == 2
    assert f"{tmp_path} is a folder, not an SA-Net checkpoint: give a fold's model, e.g. {tmp_path / 'fold_0' / 'model.pt'}" \
        in capsys.readouterr().err

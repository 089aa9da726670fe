"""`kukapick report`: docs/RESULTS.md and the README table come from docs/results/*.json alone."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from kukapick import report
from kukapick.cli import main

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture
def root(tmp_path: Path) -> Path:
    """A scratch repository root holding copies of docs/results and README.md."""
    shutil.copytree(REPO / "docs" / "results", tmp_path / "docs" / "results")
    shutil.copy(REPO / "README.md", tmp_path / "README.md")
    return tmp_path


def _edit(root: Path, name: str, change) -> None:
    path = root / "docs" / "results" / name
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))


def test_committed_pages_are_current():
    assert main(["report", "--check", "--root", str(REPO)]) == 0, "run `kukapick report` and commit the result"


def test_a_changed_json_makes_the_pages_stale_and_write_carries_the_new_figure(root: Path, capsys):
    assert main(["report", "--root", str(root)]) == 0
    assert main(["report", "--check", "--root", str(root)]) == 0

    def fewer_picks(data):
        data["successes"] = 91

    _edit(root, "dqn_oracle_100.json", fewer_picks)
    capsys.readouterr()
    assert main(["report", "--check", "--root", str(root)]) == 1
    assert "RESULTS.md is out of date" in capsys.readouterr().out
    assert main(["report", "--root", str(root)]) == 0
    results = (root / "docs" / "RESULTS.md").read_text()
    assert "**91/100**" in results and "with oracle perception: **not met** (91/100)" in results
    assert "| DQN pick success, oracle perception | 91/100" in (root / "README.md").read_text()


def test_mapping_and_pipeline_figures_are_read_at_report_time(root: Path):
    def new_median(data):
        data["mlp"]["median_m"] = 0.0031

    _edit(root, "mapping_quick.json", new_median)
    page = report.results_markdown(root)
    assert "| 3.10 mm |" in page and "3.1 / " in report.readme_table(root)
    (root / "docs" / "results" / "pipeline_quick.json").unlink()
    (root / "docs" / "results" / "mapping_quick.json").unlink()
    page = report.results_markdown(root)
    assert "## Vision pipeline" not in page and "## Box-to-XY" not in page and "## Detector" in page


def test_sanet_section_only_when_its_reports_exist(root: Path):
    for path in (root / "docs" / "results").glob("sanet_*.json"):
        path.unlink()
    assert "## SA-Net" not in report.results_markdown(root)
    heads = ("x", "y", "z", "theta", "action")
    run = {"settings": {"data": "/data/sanet10", "folds": 2, "preset": "quick", "ablation": "none", "seed": 0,
                        "train": {"patience": 5, "max_epochs": 10, "lr": 0.008, "frame_hw": [60, 80], "crop_hw": [75, 50]}},
           "samples": 100, "episodes": 10, "folds_run": 2, "train_seconds": 600.0, "wall_seconds": 660.0, "torch_threads": 2,
           "per_fold_accuracy_percent": {name: [87.5, 92.5] for name in heads},
           "mean_accuracy_percent": {name: 90.0 for name in heads}, "sd_accuracy_percent": {name: 3.54 for name in heads},
           "recording": {"frames_per_episode": 12, "image_size": [480, 360]}}
    thesis = {"arm_percent": {name: 95.0 for name in heads} | {"x": 80.0}, "memory_mb": 742, "prediction_s_yolo": 1.1}
    state_errors = {name: {"error_percent": 10.0, "neighbour_percent_of_errors": 97.0, "near_face_percent_of_samples": 20.0,
                           "tcp_error_mm_mean": 18.4, "tcp_error_mm_median": 13.0, "voted_cell_accuracy_percent": 88.25}
                    for name in ("x", "y", "z")}
    (root / "docs" / "results" / "sanet_quick.json").write_text(json.dumps({"runs": {"runs/s": run}, "thesis": thesis,
                                                                            "state_errors": state_errors}))
    page = report.results_markdown(root)
    assert "## SA-Net" in page and "| 1 | 87.50 |" in page and "**90.00** ± 3.54" in page
    assert "met for x; **not met** for y, z, theta, action" in page
    assert "Training time 11 min 0 s for the 2 folds, the whole `sanet train` command (10 min 0 s of it" in page
    assert "with 2 torch threads; goal under 45 minutes for the quick preset: **met**" in page
    assert "torch.compile" not in page  # a run trained before the step was compiled (or with --no-compile)
    assert "for at most 10 epochs on this CPU, with Adam at a learning rate of 0.008." in page
    assert "inputs are 80 x 60 (frame) and 50 x 75 (crops) in the quick preset" in page
    assert "kukapick sanet dataset --out runs/sanet10 --episodes 10 --frames 12 --image-size 480x360 --seed 0" in page
    assert ("100 samples (frame triples t-2g, t-g, t, the gap g drawn from 2-6 among those inside the episode and one"
            " action: in episodes of 12 frames at most 5) from 10 episodes of 12 frames at 480 x 360;") in page
    assert "grouped by episode, early stopping with patience 5 (at most 10 epochs)." in page
    run["settings"]["train"]["max_epochs"] = 6  # the quick preset's: patience 5 cannot stop it early
    (root / "docs" / "results" / "sanet_quick.json").write_text(json.dumps({"runs": {"runs/s": run}, "thesis": thesis}))
    assert ("each fold's best validation epoch of 6 kept (early stopping's patience of 5 cannot end a run of 6 epochs"
            " early)") in report.results_markdown(root)
    assert "y 10.0% wrong, 97% of those the neighbouring cell" in page and "20%, 20%, 20% of the held-out samples" in page
    assert "TCP is off by 18.4, 18.4, 18.4 mm on average (median 13.0, 13.0, 13.0)" in page and "88.2 / 88.2 / 88.2%" in page
    run["compiled_step"] = True
    (root / "docs" / "results" / "sanet_quick.json").write_text(json.dumps({"runs": {"runs/s": run}, "thesis": thesis}))
    assert ("with 2 torch threads, each training step's forward pass and loss compiled with `torch.compile` "
            "(`--no-compile` turns it off); goal under 45 minutes") in report.results_markdown(root)
    run["cpu"] = "Intel(R) Xeon(R) Processor @ 2.00GHz"  # runs trained since sanet train recorded its CPU
    (root / "docs" / "results" / "sanet_quick.json").write_text(json.dumps({"runs": {"runs/s": run}, "thesis": thesis}))
    assert "(10 min 0 s of it in the epochs) on Intel(R) Xeon(R) Processor @ 2.00GHz, with 2 torch threads" in report.results_markdown(root)
    assert "before each fold's initial weights had a seed of their own" in report.results_markdown(root)
    run["fold_seeds"] = [0, 1]
    (root / "docs" / "results" / "sanet_quick.json").write_text(json.dumps({"runs": {"runs/s": run}, "thesis": thesis}))
    assert "initial weights had a seed" not in report.results_markdown(root)
    assert "input cache" not in report.results_markdown(root)  # a run trained before sanet train reported its cache
    run["input_cache"] = {"folders": ["60x80_75x50_box"], "samples": 100, "bytes": 37e6, "build_seconds": 95.0,
                          "cpu": "AMD EPYC"}
    run["commands"] = [{"folds_trained": 2, "wall_seconds": 660.0, "cache_build_seconds": 95.0}]
    (root / "docs" / "results" / "sanet_quick.json").write_text(json.dumps({"runs": {"runs/s": run}, "thesis": thesis}))
    assert ("**met**. Phase I's input cache (`DATA/.sanet_cache/60x80_75x50_box/`): 0.0 GB for 100 samples (0.37 MB a"
            " sample), built in 1 min 35 s on AMD EPYC; 1 min 35 s of the training time went to building it.") in report.results_markdown(root)
    run["commands"][0]["cache_build_seconds"] = 0.0
    (root / "docs" / "results" / "sanet_quick.json").write_text(json.dumps({"runs": {"runs/s": run}, "thesis": thesis}))
    assert "built in 1 min 35 s on AMD EPYC; found built, so not in the training time." in report.results_markdown(root)
    del run["commands"], run["input_cache"]["build_seconds"]  # a cache built before its meta.json held the time
    (root / "docs" / "results" / "sanet_quick.json").write_text(json.dumps({"runs": {"runs/s": run}, "thesis": thesis}))
    assert "0.0 GB for 100 samples (0.37 MB a sample).\n" in report.results_markdown(root)
    del run["input_cache"]
    run["commands"] = [{"folds_trained": 1, "wall_seconds": 400.0}, {"folds_trained": 1, "wall_seconds": 260.0}]  # resumed
    (root / "docs" / "results" / "sanet_quick.json").write_text(json.dumps({"runs": {"runs/s": run}, "thesis": thesis}))
    assert ("Training time 11 min 0 s for the 2 folds in 2 `sanet train` commands (fold 1 in 6 min 40 s, fold 2 in 4 min 20 s),"
            " each whole (10 min 0 s of it in the epochs)") in report.results_markdown(root)
    run |= {"commands": run["commands"][1:], "untimed_folds": 1, "wall_seconds": 260.0}  # fold 1's command was killed
    (root / "docs" / "results" / "sanet_quick.json").write_text(json.dumps({"runs": {"runs/s": run}, "thesis": thesis}))
    page = report.results_markdown(root)
    assert "(fold 1 by a command that left no time, fold 2 in 4 min 20 s)" in page
    assert "goal under 45 minutes for the quick preset: not known (some folds' time is not recorded)" in page
    run |= {"commands": [{"folds_trained": 2, "wall_seconds": 260.0}], "untimed_commands": 1}  # killed mid-fold
    del run["untimed_folds"]
    (root / "docs" / "results" / "sanet_quick.json").write_text(json.dumps({"runs": {"runs/s": run}, "thesis": thesis}))
    page = report.results_markdown(root)
    assert ("Training time 4 min 20 s for the 2 folds not counting 1 `sanet train` command stopped before its report,"
            " each whole") in page
    assert "goal under 45 minutes for the quick preset: not known (some folds' time is not recorded)" in page


def test_a_later_run_of_the_main_json_is_the_main_command_with_its_overrides(root: Path):
    main_json = json.loads((root / "docs" / "results" / "sanet_quick.json").read_text())
    main_name = main_json["main_run"]
    main_run = main_json["runs"][main_name]
    longer = json.loads(json.dumps(main_run))
    longer["settings"]["train"]["max_epochs"] = main_run["settings"]["train"]["max_epochs"] + 4
    longer["mean_accuracy_percent"] = {name: 99.9 for name in longer["mean_accuracy_percent"]}
    epochs = longer["settings"]["train"]["max_epochs"]

    def add(data):  # listed first, as a name sorted before the main run's would be
        data["runs"] = {"runs/longer": longer, main_name: main_run}
    _edit(root, "sanet_quick.json", add)
    page = report.results_markdown(root)
    assert f"### The main run's command with `--max-epochs {epochs}`" in page
    assert f"--out runs/longer --folds 5 --preset quick --max-epochs {epochs}\n" in page
    assert "kukapick sanet eval --run runs/longer --json docs/results/sanet_quick.json --merge --keep-main" in page
    assert "**99.90**" in page and "met for x, y, z, theta, action." in page
    assert page.count("The vote branch's TCP is off by") == 2  # the main run's and the longer run's
    assert f"| SA-Net held-out accuracy x / y / z / theta / action (%), `--max-epochs {epochs}` | 99.9 / 99.9" in report.readme_table(root)
    assert page.index("![x](sanet_confusion_x.png)") < page.index("### The main run's command")  # the main run's

    def ablated(data):
        data["runs"]["runs/longer"]["settings"]["ablation"] = "rgb_only"
    _edit(root, "sanet_quick.json", ablated)
    with pytest.raises(ValueError, match="run 'runs/longer' differs from the first run by more than its data"):
        report.results_markdown(root)


def test_the_state_heads_by_heading_and_where_the_gripper_is_hidden():
    def row(heading, z, z_mm):
        return {"heading": heading, "percent_of_samples": 50.0, "x": 97.0, "y": 95.0, "z": z,
                "tcp_error_mm_mean": [4.0, 4.0, z_mm]}
    run = {"errors_by_heading": [row("north", 96.0, 4.5), row("south", 90.0, 9.9)]}
    text = report._sanet_pose_errors(run)
    assert text.startswith("\n- By the gripper's true heading (held-out X / Y / Z, and the heading's share of the"
                           " samples): north 97.0 / 95.0 / 96.0 (50.0%), south 97.0 / 95.0 / 90.0 (50.0%).")
    assert "z is off by 9.9 mm on average pointing south, against 4.5-4.5 mm otherwise." in text and "hide" not in text
    run["hidden_gripper"] = {"max_visible_px": 20, "hidden_headings_percent": {"north": 3.0, "south": 97.0},
                             "hidden": {"percent_of_samples": 2.7, "x": 96.6, "y": 89.0, "z": 80.5},
                             "visible": {"percent_of_samples": 97.3, "x": 97.2, "y": 95.1, "z": 95.2}}
    assert ("In 2.7% of the samples the gripper shows fewer than 20 px in frame t (97% of them pointing south): the arm's"
            " own links hide it from the observer, and phase I's fallback projects its links all the same. There X / Y / Z"
            " score 96.6 / 89.0 / 80.5%, against 97.2 / 95.1 / 95.2% where it shows.") in report._sanet_pose_errors(run)
    assert report._sanet_pose_errors({}) == ""  # a run evaluated before sanet eval wrote them


def test_a_later_run_at_another_frame_size_and_cpu_shows_its_flag_and_where_each_ran(root: Path):
    main_json = json.loads((root / "docs" / "results" / "sanet_quick.json").read_text())
    main_name = main_json["main_run"]
    main_run = main_json["runs"][main_name]
    assert main_run["settings"]["precision"] == "bf16" and "cpu" not in main_run  # what the expected text assumes
    smaller = json.loads(json.dumps(main_run))
    smaller["settings"]["train"]["frame_hw"] = smaller["model"]["frame_hw"] = [60, 80]
    smaller["settings"]["precision"], smaller["cpu"] = "fp32", "Intel(R) Xeon(R) Processor @ 2.00GHz"
    assert "vote_channels" not in main_run["settings"]["train"]  # the main run predates the setting: it trained with 32
    smaller["settings"]["train"]["vote_channels"] = 32

    def add(data):
        data["runs"]["runs/smaller"] = smaller
    _edit(root, "sanet_quick.json", add)
    page = report.results_markdown(root)
    # the committed results hold a run with that flag too: each heading says where its run ran
    assert "### The main run's command with `--frame-size 80x60`, on Intel(R) Xeon(R) Processor @ 2.00GHz, in float32\n" in page
    assert "--out runs/smaller --folds 5 --preset quick --frame-size 80x60\n" in page
    assert ("for the 5 folds on Intel(R) Xeon(R) Processor @ 2.00GHz, in float32, against "
            in page)
    assert "(up to 6 epochs) on a CPU with bfloat16 instructions, in bfloat16." in page
    assert ("| SA-Net held-out accuracy x / y / z / theta / action (%), `--frame-size 80x60` on Intel(R) Xeon(R)"
            " Processor @ 2.00GHz, in float32 |") in report.readme_table(root)

    def rerun(data):  # the main command again on another CPU: its README row says so
        again = json.loads(json.dumps(smaller))
        again["settings"]["train"]["frame_hw"] = again["model"]["frame_hw"] = main_run["model"]["frame_hw"]
        again["model"]["depth_free_box"] = True  # recorded since; without depth only, so the same network
        data["runs"]["runs/again"] = again
    _edit(root, "sanet_quick.json", rerun)
    # where it ran in the heading: the same command on two CPUs would head two sections alike
    assert "### The main run's command again, on Intel(R) Xeon(R) Processor @ 2.00GHz, in float32\n" in report.results_markdown(root)
    assert ("| SA-Net held-out accuracy x / y / z / theta / action (%), the same command again on Intel(R) Xeon(R)"
            " Processor @ 2.00GHz, in float32 |") in report.readme_table(root)

    def narrower_votes(data):
        data["runs"]["runs/smaller"]["model"]["vote_channels"] = 16
    _edit(root, "sanet_quick.json", narrower_votes)
    with pytest.raises(ValueError, match="run 'runs/smaller' differs from the first run by more than its data"):
        report.results_markdown(root)


def test_a_one_fold_run_is_counted_in_the_singular(root: Path):
    main_json = json.loads((root / "docs" / "results" / "sanet_quick.json").read_text())
    main_run = main_json["runs"][main_json["main_run"]]
    one_fold = json.loads(json.dumps(main_run))
    one_fold["settings"]["precision"], one_fold["cpu"] = "fp32", "Intel(R) Xeon(R) Processor @ 2.00GHz"
    one_fold["folds_run"] = 1
    for per_fold in ("per_fold_accuracy_percent", "per_fold_accuracy_as_trained_percent"):
        one_fold[per_fold] = {head: scores[:1] for head, scores in main_run[per_fold].items()}

    def add(data):
        data["runs"]["runs/one_fold"] = one_fold
    _edit(root, "sanet_quick.json", add)
    page = report.results_markdown(root)
    assert "for the 1 fold on Intel(R) Xeon(R)" in page
    assert "--out runs/one_fold --folds 5 --preset quick --only-folds 1\n" in page  # the command that trained it
    one_fold_rows = page.split("--out runs/one_fold")[1]
    assert "| mean (one fold: no SD) | **" in one_fold_rows and "± 0.00" not in one_fold_rows.split("###")[0]
    table = report.readme_table(root)
    assert table.count("(1 fold, 6000 episodes") == 1 and "1 folds" not in table


def test_the_main_tables_goals_name_a_later_run_of_all_its_folds_that_reaches_the_thesis_on_every_head(root: Path):
    main_json = json.loads((root / "docs" / "results" / "sanet_quick.json").read_text())
    main_run = main_json["runs"][main_json["main_run"]]
    main_run["mean_accuracy_percent"] = {head: 90.0 for head in report.SANET_HEADS}  # short of the thesis
    better = json.loads(json.dumps(main_run)) | {"mean_accuracy_percent": {head: 99.99 for head in report.SANET_HEADS}}
    better["settings"]["train"]["max_epochs"] = 10
    one_fold = json.loads(json.dumps(better)) | {"folds_run": 1}

    def only(*runs):
        def edit(data):
            data["runs"] = {data["main_run"]: main_run, **dict(runs)}
        return edit
    _edit(root, "sanet_quick.json", only(("runs/better", better), ("runs/one_fold", one_fold)))
    goals = next(line for line in report.results_markdown(root).splitlines() if line.startswith("- Goals, at least"))
    assert goals.endswith("**not met** for x, y, z, theta, action. `runs/better` (below) reaches them on every head.")
    _edit(root, "sanet_quick.json", only(("runs/one_fold", one_fold)))  # one fold of five is no cross-validation
    goals = next(line for line in report.results_markdown(root).splitlines() if line.startswith("- Goals, at least"))
    assert goals.endswith("theta, action.")


def test_a_flagged_run_trained_elsewhere_sits_beside_the_main_command_on_its_cpu(root: Path):
    main_json = json.loads((root / "docs" / "results" / "sanet_quick.json").read_text())
    main_run = main_json["runs"][main_json["main_run"]]
    elsewhere = json.loads(json.dumps(main_run))
    elsewhere["settings"]["precision"], elsewhere["cpu"] = "fp32", "Intel(R) Xeon(R) Processor @ 2.00GHz"
    flagged = json.loads(json.dumps(elsewhere))
    flagged["settings"]["train"]["max_epochs"] = 10
    flagged["train_seconds"], elsewhere["train_seconds"] = 1000.0, 1500.0
    flagged["mean_accuracy_percent"] = {head: 90.0 for head in report.SANET_HEADS}

    def only(*runs):
        def edit(data):
            data["runs"] = {data["main_run"]: main_run, **dict(runs)}
        return edit
    _edit(root, "sanet_quick.json", only(("runs/longer", flagged)))
    assert "Beside the main command" not in report.results_markdown(root)  # no run of the main command there
    _edit(root, "sanet_quick.json", only(("runs/longer", flagged), ("runs/there", elsewhere)))
    means = " / ".join(f"{main_run['mean_accuracy_percent'][head]:.2f}" for head in report.SANET_HEADS)
    assert ("- Beside the main command on the same data, CPU and precision (`runs/there`): X / Y / Z / theta /"
            f" action 90.00 / 90.00 / 90.00 / 90.00 / 90.00 against {means}; a fold's epochs took 3 min 20 s against"
            " 5 min 0 s (1.50x as fast).") in report.results_markdown(root)
    # a one-fold run beside a whole one compares a fold's time; caches of other sizes are named
    flagged["folds_run"], flagged["train_seconds"] = 1, 200.0
    flagged["input_cache"], elsewhere["input_cache"] = ({"bytes": size, "folders": ["120x160_75x50_box"], "samples": 100}
                                                        for size in (13.4e9, 25.5e9))
    _edit(root, "sanet_quick.json", only(("runs/longer", flagged), ("runs/there", elsewhere)))
    assert ("a fold's epochs took 3 min 20 s against 5 min 0 s (1.50x as fast) (its input cache 13.4 GB against 25.5)."
            in report.results_markdown(root))


def test_a_run_on_more_episodes_for_fewer_epochs_sits_beside_the_same_steps_and_its_own_folds_for_longer(root: Path):
    main_json = json.loads((root / "docs" / "results" / "sanet_quick.json").read_text())
    main_run = main_json["runs"][main_json["main_run"]]
    cpu = {"cpu": "AMD EPYC"}
    peer = json.loads(json.dumps(main_run)) | cpu | {"train_seconds": 5000.0}     # 6000 episodes, 6 epochs, 5 folds
    peer["settings"]["precision"] = "fp32"
    wider = json.loads(json.dumps(peer)) | {"episodes": 2 * peer["episodes"], "folds_run": 2, "train_seconds": 4000.0}
    wider["settings"]["train"]["max_epochs"], wider["settings"]["data"] = 3, "/data/big"
    for head in report.SANET_HEADS:
        wider["per_fold_accuracy_percent"][head] = [90.0, 92.0]
        wider["mean_accuracy_percent"][head] = 91.0
    longer = json.loads(json.dumps(wider)) | {"folds_run": 5}   # the same data and split, 6 epochs, on another CPU
    longer["settings"]["train"]["max_epochs"], longer["cpu"] = 6, "Intel(R) Xeon(R) Processor @ 2.00GHz"
    for head in report.SANET_HEADS:
        longer["per_fold_accuracy_percent"][head] = [94.0, 96.0, 0.0, 0.0, 0.0]

    def only(*runs):
        def edit(data):
            data["runs"] = {data["main_run"]: main_run, **dict(runs)}
        return edit
    _edit(root, "sanet_quick.json", only(("runs/wider", wider), ("runs/peer", peer), ("runs/longer", longer)))
    page = report.results_markdown(root)
    peer_first_two = " / ".join(f"{np.mean(peer['per_fold_accuracy_percent'][head][:2]):.2f}" for head in report.SANET_HEADS)
    assert ("- The same training steps on fewer episodes (`runs/peer`: 6000 episodes for 6 epochs against 12000 for 3),"
            " on the same CPU in the same precision, each on its data's own split: X / Y / Z / theta / action 91.00 / 91.00"
            f" / 91.00 / 91.00 / 91.00 over 2 folds against {report._mean_accuracy_text(peer)} over 5 ({peer_first_two}"
            " over its first 2); this run's epochs took 33 min 20 s a fold against 16 min 40 s.") in page
    assert ("- The same folds (the same data and split) trained for 6 epochs (`runs/longer`, on Intel(R) Xeon(R) Processor"
            " @ 2.00GHz, in float32): over folds 1-2, X / Y / Z / theta / action 91.00 / 91.00 / 91.00 / 91.00 / 91.00"
            " against 95.00 / 95.00 / 95.00 / 95.00 / 95.00.") in page
    assert page.count("- The same training steps on fewer episodes") == 1  # only for the run with fewer epochs
    for key, value in (("folds", 10), ("data", "/data/other_big")):  # another split: no fold-by-fold bullet
        split_apart = json.loads(json.dumps(longer))
        split_apart["settings"][key] = value
        _edit(root, "sanet_quick.json", only(("runs/wider", wider), ("runs/peer", peer), ("runs/longer", split_apart)))
        assert "The same folds (the same data and split)" not in report.results_markdown(root), key
    peer["folds_run"] = 2  # as many folds as this run: no mean over the peer's first folds
    _edit(root, "sanet_quick.json", only(("runs/wider", wider), ("runs/peer", peer)))
    assert f"over 2 folds against {report._mean_accuracy_text(peer)} over 2; this run's epochs" in report.results_markdown(root)
    peer["folds_run"] = 5
    longer["cpu"] = "AMD EPYC"  # on the same CPU as well: where it ran goes unsaid
    peer["cpu"] = "Intel(R) Xeon(R) Processor @ 2.00GHz"  # and the peer elsewhere: its steps' time says nothing here
    _edit(root, "sanet_quick.json", only(("runs/wider", wider), ("runs/peer", peer), ("runs/longer", longer)))
    page = report.results_markdown(root)
    assert "The same training steps on fewer episodes" not in page
    assert "trained for 6 epochs (`runs/longer`): over folds 1-2" in page


def test_a_later_run_on_more_episodes_shows_how_its_data_was_recorded(root: Path):
    main_json = json.loads((root / "docs" / "results" / "sanet_quick.json").read_text())
    main_name = main_json["main_run"]
    main_run = main_json["runs"][main_name]
    bigger = json.loads(json.dumps(main_run))
    episodes = 2 * max(run["episodes"] for run in main_json["runs"].values())  # more than any run's: one README row
    bigger["episodes"], bigger["settings"]["data"] = episodes, "/data/big"

    def add(data):
        data["runs"]["runs/big"] = bigger
    _edit(root, "sanet_quick.json", add)
    page = report.results_markdown(root)
    frames = main_run["recording"]["frames_per_episode"]
    assert f"### The main run's command on {episodes} episodes of {frames} frames\n" in page
    assert f"    kukapick sanet dataset --out runs/big --episodes {episodes} --frames {frames} --seed 0\n" in page
    assert "    kukapick sanet train --data runs/big --out runs/big --folds 5 --preset quick\n" in page
    assert f"(`runs/big`): its folds are another split." in page
    assert f"for the main table's ({main_run['episodes']} episodes of {frames} frames, up to 6 epochs)" in page
    row = [line for line in report.readme_table(root).splitlines() if f"{episodes} episodes" in line]
    assert len(row) == 1 and row[0].startswith("| SA-Net held-out accuracy x / y / z / theta / action (%) |")


def test_readme_without_markers_is_an_error(root: Path):
    (root / "README.md").write_text("# no table here\n")
    with pytest.raises(ValueError, match="results block"):
        report.generated(root)


def test_summarise_dqn_run_reads_times_and_evaluations(tmp_path: Path, capsys):
    run = tmp_path / "dqn"
    run.mkdir()
    (run / "config.yml").write_text("seed: 0\n")
    (run / "model.zip").write_bytes(b"zip")
    np.savez(run / "evaluations.npz", timesteps=np.array([100, 200]), results=np.array([[1.0, 0.0], [0.5, 0.5]]),
             ep_lengths=np.array([[10, 20], [15, 15]]), successes=np.array([[1, 0], [1, 1]]))
    started = 1_700_000_000
    os.utime(run / "config.yml", (started, started))
    os.utime(run / "model.zip", (started + 125, started + 125))
    out = tmp_path / "summary.json"
    assert main(["report", "--summarise-run", str(run), "--json", str(out)]) == 0
    summary = json.loads(out.read_text())
    assert summary["kind"] == "dqn" and summary["span_s"] == pytest.approx(125)
    assert summary["evaluations"]["success_rate"] == [0.5, 1.0] and summary["evaluations"]["every_steps"] == 100
    assert report.minutes(summary["span_s"]) == "2 min 5 s"
    assert main(["report", "--summarise-run", str(tmp_path / "nowhere"), "--json", str(out)]) == 2
    assert f"{tmp_path / 'nowhere'}: no such run folder" in capsys.readouterr().err
    for flags in (["--check"], ["--record-machine"], []):  # outside the repository: its results folder is missing
        assert main(["report", "--root", str(run), *flags]) == 2
        assert f"{run / 'docs' / 'results'}: no such folder; run from the repository root or give --root DIR" in capsys.readouterr().err
    assert not (run / "docs").exists()
    for flags, refusal in ((["--check", "--json", str(out)], "--json PATH goes with --summarise-run"),
                           (["--check", "--summarise-run", str(run), "--json", str(out)], "does not go with --summarise-run")):
        assert main(["report", *flags]) == 2 and refusal in capsys.readouterr().err


def test_from_scratch_time_comes_from_the_pipelines_own_stage_timer(root: Path):
    def timed(data):
        data["stage_seconds"] = {"render_dataset": 200.0, "train_detector": 1000.0, "evaluate_detector": 40.0,
                                 "record_mapping_dataset": 60.0, "train_mapping": 20.0, "evaluate_oracle": 30.0}

    _edit(root, "pipeline_quick_from_scratch.json", timed)
    page = report.results_markdown(root)
    assert "ran all six stages in **22 min 30 s** (render dataset 3 min 20 s, train detector 16 min 40 s" in page
    assert "Goal under 30 minutes: **met**" in page
    assert "`./run demo` from an empty folder (quick preset, 2 CPU cores) | 22 min 30 s" in report.readme_table(root)
    assert ("The same training in the from-scratch pipeline run took 16 min 40 s "
            "(`docs/results/pipeline_quick_from_scratch.json`).") in page  # the detector section: the same run

    def partly_reused(data):  # the render reused: the detector's time may be a resumed run's last epochs
        del data["stage_seconds"]["render_dataset"]
    _edit(root, "pipeline_quick_from_scratch.json", partly_reused)
    page = report.results_markdown(root)
    assert ("- From nothing: `kukapick pipeline --preset quick` ran 5 of the six stages in 19 min 10 s (train detector"
            " 16 min 40 s, record mapping dataset 1 min 0 s" in page
            and "the others were reused from the folder, so this is no from-scratch time" in page)
    assert "took 16 min 40 s (`docs/results/pipeline_quick_from_scratch.json`)" not in page
    assert "Goal under 30 minutes" not in page.split("From nothing")[1].split("\n")[0]
    assert "from an empty folder (quick preset, 2 CPU cores) |" not in report.readme_table(root)


def test_a_from_scratch_run_on_another_cpu_gets_a_bullet_naming_it(root: Path):
    main = json.loads((root / "docs" / "results" / "pipeline_quick.json").read_text())
    other = {**main, "successes": main["successes"] - 2, "cpu": "AMD EPYC",
             "stage_seconds": {"render_dataset": 300.0, "train_detector": 2400.0, "evaluate_detector": 100.0,
                               "record_mapping_dataset": 0.0, "train_mapping": 0.0, "evaluate_oracle": 0.0}}
    (root / "docs" / "results" / "pipeline_quick_from_scratch_amd_epyc.json").write_text(json.dumps(other))
    page = report.results_markdown(root)
    assert ("- From nothing on AMD EPYC: `kukapick pipeline --preset quick` in an empty work"
            " folder ran all six stages in **46 min 40 s** (render dataset 5 min 0 s, train detector 40 min 0 s") in page
    assert (f"and picked {main['successes'] - 2}/100 against {main['successes']}/100 above: training is seeded, but"
            " torch's floating-point kernels round differently on another CPU") in page
    assert ("`docs/results/pipeline_quick_from_scratch_amd_epyc.json`. Goal under 30 minutes: **not met** on AMD EPYC."
            in page)
    assert page.index("From nothing:") < page.index("From nothing on AMD EPYC")
    assert (f"| `./run demo` from an empty folder (quick preset, 2 CPU cores, AMD EPYC) | 46 min 40 s,"
            f" {main['successes'] - 2}/100 |") in report.readme_table(root)


def test_a_distractor_set_recorded_before_the_fingers_were_reset_says_so(root: Path):
    main_json = json.loads((root / "docs" / "results" / "sanet_quick.json").read_text())
    distractor = next(name for name in main_json["robustness"] if "distractor" in name)
    note = f"`{distractor}` was recorded before each episode put the look-alike's fingers back at rest"
    assert note in report.results_markdown(root)  # the committed scores: the set's recording unknown

    def recorded_now(data):
        data["robustness"][distractor]["recording"] = {"seed": 2, "config": {}, "camera": {}, "dqn_sha256": None}
    _edit(root, "sanet_quick.json", recorded_now)
    assert note not in report.results_markdown(root)


def test_a_distractor_set_with_the_look_alike_in_the_air_says_so_and_names_the_set_recorded_at_rest(root: Path):
    main_json = json.loads((root / "docs" / "results" / "sanet_quick.json").read_text())
    main_name = main_json["main_run"]
    distractor = next(name for name in main_json["robustness"] if "distractor" in name)
    heads = main_json["robustness"][distractor]["sanet"]
    floating = f"`{distractor}` was also recorded with the look-alike placed 7-33 cm above the tray floor"
    assert floating in report.results_markdown(root)

    baseline = json.loads((root / "docs" / "results" / "sanet_centroid.json").read_text())["robustness"]

    def add(data):
        again = json.loads(json.dumps(data["runs"][main_name]))
        again["robustness"] = {"test_distractor_resting": {
            "samples": 12, "sanet": {head: [70.0, 80.0] for head in heads}, "centroid": {head: [11.1] for head in heads},
            "recording": baseline["test_distractor_resting"]["recording"]}}  # the frames the baseline scored
        data["runs"]["runs/again"] = again
    _edit(root, "sanet_quick.json", add)
    page = report.results_markdown(root)
    assert floating in page and (" Its command now lays it, static, on the table or tray (`test_distractor_resting`: the"
                                 " same command with `--out runs/NAME`, recorded so, is scored in the sections of the"
                                 " runs that name it).") in page
    section = page[page.index("--out runs/again"):]
    section = section[:section.index("###")]
    assert ("the main run's fold models were not scored on `test_distractor_resting` (`test_distractor_resting`: the"
            " distractor condition's command as it now records, the look-alike at rest):") in section
    assert "| SA-Net, this run, test_distractor_resting (12 samples) | 75.0 ± 7.1 |" in section
    assert "SA-Net, the main run, test_distractor_resting" not in section
    # the baseline's row (the committed sanet_centroid.json scored the set): calibrated on this run's data
    assert f"| centroid tracking, test_distractor_resting ({baseline['test_distractor_resting']['samples']} samples)" in section

    def other_data(data):  # trained on data the baseline was not calibrated on: the run's own centroid row
        data["runs"]["runs/again"]["recording"] = {"other": True}
    _edit(root, "sanet_quick.json", other_data)
    page = report.results_markdown(root)
    section = page[page.index("--out runs/again"):]
    assert "| centroid tracking, test_distractor_resting (12 samples) | 11.1 |" in section[:section.index("###")]


def test_a_later_runs_robustness_scores_sit_beside_the_main_runs_on_each_set(root: Path):
    main_json = json.loads((root / "docs" / "results" / "sanet_quick.json").read_text())
    main_name, test_set = main_json["main_run"], next(name for name in main_json["robustness"] if "occlusion" in name)
    heads = main_json["robustness"][test_set]["sanet"]

    def add(data):
        again = json.loads(json.dumps(data["runs"][main_name]))
        again["robustness"] = {test_set: {"samples": 12, "sanet": {head: [70.0, 80.0] for head in heads},
                                          "centroid": {head: [11.1] for head in heads}}}
        data["runs"]["runs/again"] = again
    _edit(root, "sanet_quick.json", add)
    page = report.results_markdown(root)
    section = page[page.index("--out runs/again"):]
    section = section[:section.index("###")]  # the run's own section
    assert f"--merge --keep-main \\\n        --test-data runs/{test_set}\n" in section
    main_scores = main_json["robustness"][test_set]
    assert f"| SA-Net, this run, {test_set} (12 samples) | 75.0 ± 7.1 |" in section
    assert f"| SA-Net, the main run, {test_set} ({main_scores['samples']} samples) | {np.mean(main_scores['sanet']['x']):.1f} ±" in section
    assert f"| centroid tracking, {test_set} (12 samples) | 11.1 |" in section
    assert "as far as the baseline tells" not in section  # another sample count, another baseline score

    def same_set(data, data_folder=None, frames_per_episode=None):
        again = data["runs"]["runs/again"]
        again["robustness"] = {test_set: main_json["robustness"][test_set]}
        again["settings"]["data"] = data_folder or again["settings"]["data"]
        again["recording"]["frames_per_episode"] = frames_per_episode or again["recording"]["frames_per_episode"]
    # the same data, or more episodes recorded with the same settings (whose first episodes are the same)
    for data_folder in (None, "runs/quick12000f12"):
        _edit(root, "sanet_quick.json", lambda data: same_set(data, data_folder))
        page = report.results_markdown(root)
        section = page[page.index("--out runs/again"):]
        section = section[:section.index("###")]
        assert "the same frames, as far as the baseline tells" in section, data_folder
    _edit(root, "sanet_quick.json", lambda data: same_set(data, "runs/other", frames_per_episode=7))
    page = report.results_markdown(root)
    section = page[page.index("--out runs/again"):]
    assert "as far as the baseline tells" not in section[:section.index("###")]  # other recording settings


def test_a_run_on_more_episodes_sits_beside_the_main_jsons_run_of_its_settings(root: Path):
    main_json = json.loads((root / "docs" / "results" / "sanet_quick.json").read_text())
    peer_name, peer = next((name, run) for name, run in main_json["runs"].items()
                           if "errors_by_heading" in run and "vote_sharpness_per_fold" in run)
    more = json.loads(json.dumps(peer))
    more |= {"episodes": 2 * peer["episodes"], "folds_run": 1,
             "per_fold_accuracy_percent": {head: [91.25] for head in peer["per_fold_accuracy_percent"]},
             "mean_accuracy_percent": {head: 91.25 for head in peer["mean_accuracy_percent"]}}
    more["errors_by_heading"] = [row | {"z": 12.5} if row["heading"] == "south" else row for row in more["errors_by_heading"]]
    more["settings"]["data"] = "elsewhere/larger"

    more["model"] = {**peer["model"], "detection": True}  # evaluated since the network's config records it

    def add(data):
        data["runs"] = {"runs/more": more}
    _edit(root, "sanet_ablations.json", add)
    page = report.results_markdown(root)
    assert (f"More episodes: `runs/more` on {2 * peer['episodes']} episodes of 12 frames at 320 x 240 against `{peer_name}`"
            in page)
    assert f"Fold 1: X / Y / Z / theta / action 91.25 / 91.25 / 91.25 / 91.25 / 91.25 against" in page
    assert f"Z 91.25 against {peer['mean_accuracy_percent']['z']:.2f}" in page and "Z pointing south 12.5 against" in page
    assert "folds each scored: X / Y / Z / theta / action 91.25 / 91.25 / 91.25 / 91.25 / 91.25 against" in page

    def other_lr(data):
        data["runs"]["runs/more"]["settings"]["train"]["lr"] /= 2  # another command: no comparison
    _edit(root, "sanet_ablations.json", other_lr)
    assert "More episodes: `runs/more`" not in report.results_markdown(root)

    def later_run(data):  # a later run of the main JSON (sanet eval --keep-main) is compared the same way
        data["runs"]["runs/more"] = more
    _edit(root, "sanet_quick.json", later_run)
    assert f"More episodes: `runs/more` on {2 * peer['episodes']} episodes" in report.results_markdown(root)


def test_an_ablation_runs_robustness_scores_sit_beside_the_main_runs_fold_1(root: Path):
    main_json = json.loads((root / "docs" / "results" / "sanet_quick.json").read_text())
    main_name = main_json["main_run"]
    occlusion_set = next(name for name in main_json["robustness"] if "occlusion" in name)
    heads = ("x", "y", "z", "theta", "action")

    def scored(data, data_folder=None):
        other = {**main_json["runs"][main_name], "folds_run": 1}
        other["settings"] = {**other["settings"], "train": {**other["settings"]["train"], "occlusion_fraction": 0.25},
                             "data": data_folder or other["settings"]["data"]}
        data["runs"]["runs/occluded"] = other
        data["robustness"] = {occlusion_set: {"samples": 10, "sanet": {head: [77.7] for head in heads},
                                              "centroid": {head: [1.0] for head in heads}}}
        data["robustness_run"] = "runs/occluded"

    _edit(root, "sanet_ablations.json", scored)
    page = report.results_markdown(root)
    fold_1 = main_json["robustness"][occlusion_set]["sanet"]["x"][0]
    assert f"| SA-Net, fold 1, {occlusion_set} | {fold_1:.1f} |" in page and "fold 1 model (the same split)" in page
    assert ("| SA-Net, 25% of the training samples half-occluded (`--occlusion-fraction 0.25`) (1 fold), " + occlusion_set
            + " | 77.7 | 77.7 |") in page
    # trained on other data: not beside the main run's fold 1 (another split), on the main table's sets or its own
    _edit(root, "sanet_ablations.json", lambda data: scored(data, "/elsewhere/other"))
    page = report.results_markdown(root)
    assert f"| SA-Net, fold 1, {occlusion_set} |" not in page and "not the main run's data (so beside none" in page

    def own_sets(data):
        scored(data, "/elsewhere/other")
        data["robustness"] = {"other_" + occlusion_set: data["robustness"][occlusion_set]}
    _edit(root, "sanet_ablations.json", own_sets)
    assert "on the robustness sets of its own data" in report.results_markdown(root)


def test_sanet_rows_name_the_ablation_and_a_longer_run():
    heads = ("x", "y", "z", "theta", "action")

    def run(ablation: str, epochs: int, episodes: int = 300) -> dict:
        return {"settings": {"ablation": ablation, "train": {"max_epochs": epochs}}, "folds_run": 1, "episodes": episodes,
                "mean_accuracy_percent": {name: 50.0 for name in heads}, "sd_accuracy_percent": {name: 0.0 for name in heads}}

    corrected = {**run("rgb_only", 10), "model": {"depth_free_box": True}}
    rows = report._sanet_rows({"a": run("rgb_only", 10), "b": run("none", 20), "c": run("none", 10, 600), "d": corrected},
                              reference=run("none", 10))
    assert [row[0] for row in rows] == ["without depth (RGB only), box branch fed from the depth (see above) (1 fold)",
                                        "SA-Net, up to 20 epochs (1 fold)", "SA-Net, 600 episodes (1 fold)",
                                        "without depth (RGB only) (1 fold)"]
    assert rows[0][1:] == ["50.0"] * 5


def _sanet_run(data: str, ablation: str = "none", folds: int = 1, episodes: int = 600, frames: int = 40) -> dict:
    heads = ("x", "y", "z", "theta", "action")
    return {"settings": {"data": data, "ablation": ablation, "train": {"max_epochs": 8}}, "folds_run": folds,
            "episodes": episodes, "recording": {"frames_per_episode": frames},
            "per_fold_accuracy_percent": {name: [50.0 + fold for fold in range(folds)] for name in heads},
            "mean_accuracy_percent": {name: 50.0 for name in heads}, "sd_accuracy_percent": {name: 1.0 for name in heads}}


def test_sanet_ablations_are_tabled_per_dataset_against_the_full_model_on_it():
    design = {"model": {"point_votes": True, "vote_heading": True, "dense_votes": True}}
    main_run = {**_sanet_run("/d/short", folds=5, episodes=2400, frames=12), **design}  # the main table's run
    runs = {"a": _sanet_run("/d/long", "rgb_only"), "b": _sanet_run("/d/long", folds=5), "c": _sanet_run("/d/long"),
            "d": {**_sanet_run("/d/short", "no_vote_heading", episodes=2400, frames=12), **design},
            "e": _sanet_run("/d/big", episodes=1200), "f": {**_sanet_run("/d/bigger", episodes=3600, frames=12), **design}}
    (first, first_reference), (second, second_reference) = report._ablation_groups(runs, main_run)
    # another size of the main run's design joins its table; one of an earlier design, the last table
    assert set(first) == {"d", "f"} and first_reference is main_run
    assert set(second) == {"a", "b", "c", "e"} and second_reference is runs["b"]  # the ablations' data, most folds
    rows = report._sanet_rows(second, second_reference)
    assert [row[0] for row in rows] == ["without depth (RGB only), box branch fed from the depth (see above) (1 fold)",
                                        "SA-Net (5 folds)", "SA-Net (1 fold)",
                                        "SA-Net, 1200 episodes of 40 frames (1 fold)"]
    assert report._ablation_groups({"e": runs["e"]}, main_run) == [({"e": runs["e"]}, None)]
    # after the main run's data, the larger datasets first; earlier designs' other sizes join the last table
    middle = {**runs, "g": _sanet_run("/d/mid", "rgb_only", episodes=1200)}
    assert [set(members) for members, _ in report._ablation_groups(middle, main_run)] == [
        {"d", "f"}, {"g"}, {"a", "b", "c", "e"}]
    # a main run on its data recorded again in another folder of the same name shares the ablations' table
    moved = {**main_run, "settings": {**main_run["settings"], "data": "/elsewhere/short"}}
    (members, reference), *_ = report._ablation_groups(runs, moved)
    assert set(members) == {"d", "f"} and reference is moved


def test_sanet_ablation_reference_on_other_epochs_is_of_the_main_runs_design_with_most_folds():
    design = {"model": {"point_votes": True, "vote_heading": True, "dense_votes": True}}

    def trained(epochs: int, folds: int = 1, ablation: str = "none", current: bool = True) -> dict:
        run = _sanet_run("/d/old", ablation, folds=folds)
        return run | (design if current else {}) | {"settings": {**run["settings"], "train": {"max_epochs": epochs}}}
    main_run = {**_sanet_run("/d/new", folds=5, episodes=6000, frames=12), **design}
    main_run["settings"] = {**main_run["settings"], "train": {"max_epochs": 6}}
    ablation, longest, older, fewer = trained(12, ablation="rgb_only"), trained(12, 5), trained(12, 5, current=False), trained(12)
    # none trained as long as the main run: of the main run's design, most folds
    assert report._ablation_reference({"a": ablation, "o": older, "f": fewer, "l": longest}, main_run) is longest
    assert report._ablation_reference({"a": ablation, "o": older, "f": fewer}, main_run) is fewer
    assert report._ablation_reference({"a": ablation, "o": older}, main_run) is None
    # one trained as long as the main run comes first, whatever its folds
    short = trained(6)
    assert report._ablation_reference({"a": ablation, "l": longest, "s": short}, main_run) is short
    # a main run trained after the dense vote loss was dropped still finds the older data's full model
    mean_votes = {**main_run, "model": {"point_votes": True, "vote_heading": True}}
    assert report._ablation_reference({"a": ablation, "o": older, "l": longest}, mean_votes) is longest


def test_sanet_row_order_puts_the_reference_learning_rate_first_and_sweeps_slowest_first():
    def at(lr: float, ablation: str = "none") -> dict:
        run = _sanet_run("/d/short", ablation)
        return run | {"settings": {**run["settings"], "train": {"max_epochs": 8, "lr": lr}}}
    reference = at(0.008) | {"folds_run": 5}
    runs = {"rgb slow": at(0.001, "rgb_only"), "votes": at(0.008, "no_point_votes"), "rgb": at(0.008, "rgb_only"),
            "fast": at(0.015), "slow": at(0.001), "main": reference, "longer": at(0.008) | {"folds_run": 1}}
    order = sorted(runs, key=lambda name: report._sanet_row_order(runs[name], reference))
    assert order == ["rgb", "votes", "rgb slow", "main", "longer", "slow", "fast"]


def test_sanet_rows_say_which_runs_predate_the_vote_branch():
    heads = ("x", "y", "z", "theta", "action")

    def run(ablation: str, votes: bool | None) -> dict:
        model = {} if votes is None else {"model": {"point_votes": votes}}
        return {"settings": {"ablation": ablation, "train": {"max_epochs": 10}}, "folds_run": 1, "episodes": 300,
                "mean_accuracy_percent": {name: 50.0 for name in heads},
                "sd_accuracy_percent": {name: 0.0 for name in heads}, **model}

    rows = report._sanet_rows({"a": run("no_box_geometry", False), "b": run("no_point_votes", False),
                               "c": run("rgb_only", False), "d": run("no_relative_xy", True), "e": run("none", None)},
                              reference=run("none", True))
    assert [row[0] for row in rows] == [
        "without the box branch (phase I's box geometry), trained before the vote branch existed (1 fold)",
        "without the vote branch (the TCP voted from frame t's world points) (1 fold)",
        "without depth (RGB only), box branch fed from the depth (see above) (1 fold)", "without the relative-XY branch (1 fold)",
        "SA-Net, trained before the vote branch existed (1 fold)"]
    with_heading = {**run("none", True), "model": {"point_votes": True, "vote_heading": True}}
    rows = report._sanet_rows({"f": run("none", True), "g": {**run("no_vote_heading", True)}, "h": run("none", False)},
                              reference=with_heading)
    assert [row[0] for row in rows] == ["SA-Net, trained before the vote branch saw the heading (1 fold)",
                                        "without the vote branch's heading context (frame t's heading features) (1 fold)",
                                        "SA-Net, trained before the vote branch existed (1 fold)"]
    # the dense vote loss: an older heading ablation lacks it too, and says so; the first difference is named
    dense = {"point_votes": True, "vote_heading": True, "dense_votes": True}
    rows = report._sanet_rows({"i": {**run("no_vote_heading", True), "model": {"point_votes": True}},
                               "j": {**run("no_dense_votes", True), "model": {**dense, "dense_votes": False}},
                               "k": with_heading, "l": run("none", True)},
                              reference={**run("none", True), "model": dense})
    assert [row[0] for row in rows] == [
        "without the vote branch's heading context (frame t's heading features), trained before the dense vote loss"
        " existed (1 fold)",
        "without the dense vote loss (every vote trained, not only their mean) (1 fold)",
        "SA-Net, trained before the dense vote loss existed (1 fold)",
        "SA-Net, trained before the vote branch saw the heading (1 fold)"]
    # the vote logits' starting sharpness (runs whose JSON lacks it started at 4): a run of the other start says so
    sharper = {**dense, "vote_sharpness": 20.0}
    rows = report._sanet_rows({"n": {**run("none", True), "model": dense}, "o": {**run("none", True), "model": sharper}},
                              reference={**run("none", True), "model": dense})
    assert [row[0] for row in rows] == ["SA-Net (1 fold)", "SA-Net, with the vote logits starting at sharpness 20, not 4 (1 fold)"]
    rows = report._sanet_rows({"n": {**run("none", True), "model": dense}}, reference={**run("none", True), "model": sharper})
    assert [row[0] for row in rows] == ["SA-Net, trained before the vote logits started at sharpness 20 (they started at 4) (1 fold)"]
    # since the dense vote loss was dropped: a run that had it says so, and names what else it has
    mean_votes = {"point_votes": True, "vote_heading": True, "vote_channels": 32, "vote_dilations": [2, 4, 8]}
    rows = report._sanet_rows({"p": {**run("none", True), "model": {**sharper, "vote_dilations": [2, 4]}},
                               "q": {**run("no_vote_heading", True), "model": {**dense, "vote_dilations": [2, 4, 8]}}},
                              reference={**run("none", True), "model": mean_votes})
    assert [row[0] for row in rows] == [
        "SA-Net, with the dense vote loss, with the vote logits starting at sharpness 20, not 4, its vote branch"
        " dilated 2 and 4 (not 2, 4 and 8) (1 fold)",
        "without the vote branch's heading context (frame t's heading features), with the dense vote loss (1 fold)"]
    # the vote branch's width and dilations (runs whose JSON lacks them had 32 channels, dilated 2 and 4)
    wide = {**dense, "vote_channels": 64, "vote_dilations": [2, 4, 8]}
    rows = report._sanet_rows({"n": {**run("none", True), "model": dense},
                               "d": {**run("none", True), "model": {**wide, "vote_dilations": [2]}},
                               "c": {**run("none", True), "model": {**wide, "vote_channels": 32}},
                               "s": {**run("none", True), "model": wide}},
                              reference={**run("none", True), "model": wide})
    assert [row[0] for row in rows] == [
        "SA-Net, its vote branch 32 channels wide, dilated 2 and 4 (not 64 channels wide, dilated 2, 4 and 8) (1 fold)",
        "SA-Net, its vote branch dilated 2 (not 2, 4 and 8) (1 fold)",
        "SA-Net, its vote branch 32 channels wide (not 64) (1 fold)",
        "SA-Net (1 fold)"]
    # a run trained in another precision than the reference says so
    bf16 = {**run("none", True), "model": dense}
    bf16["settings"] = {**bf16["settings"], "precision": "bf16"}
    rows = report._sanet_rows({"m": bf16}, reference={**run("none", True), "model": dense})
    assert [row[0] for row in rows] == ["SA-Net, trained in bfloat16 (1 fold)"]
    occluded = {**run("none", True), "model": dense}
    occluded["settings"] = {**occluded["settings"], "train": {"max_epochs": 10, "occlusion_fraction": 0.25}}
    rows = report._sanet_rows({"n": occluded}, reference={**run("none", True), "model": dense})
    assert [row[0] for row in rows] == [
        "SA-Net, 25% of the training samples half-occluded (`--occlusion-fraction 0.25`) (1 fold)"]
    # and one trained at another learning rate
    slower = {**run("none", True), "model": dense}
    slower["settings"] = {**slower["settings"], "train": {"max_epochs": 10, "lr": 0.001}}
    faster = {**run("none", True), "model": dense}
    faster["settings"] = {**faster["settings"], "train": {"max_epochs": 10, "lr": 0.003}}
    rows = report._sanet_rows({"s": slower, "f": faster}, reference=faster)
    assert [row[0] for row in rows] == ["SA-Net, learning rate 0.001 (`--lr`; not 0.003) (1 fold)", "SA-Net (1 fold)"]
    # and one of another preset: its name, and the input size and vote width it changes
    lean = {**run("none", True), "model": {**dense, "vote_channels": 16}}
    lean["settings"] = {**lean["settings"], "preset": "fast", "train": {"max_epochs": 10, "frame_hw": [60, 80]}}
    rows = report._sanet_rows({"l": lean}, reference={**run("none", True), "model": dense})
    assert [row[0] for row in rows] == ["SA-Net, its vote branch 16 channels wide (not 32), `--preset fast`, its masked"
                                        " frame 80 x 60 (not 160 x 120) (1 fold)"]


def test_a_run_of_another_preset_is_compared_with_the_quick_run_on_its_data_folds_and_cpu():
    def trained(preset: str, seconds: float, x: float, cpu: str = "CPU A", data: str = "/d/q3000") -> dict:
        run = _sanet_run(data, folds=2, episodes=3000, frames=12)
        return run | {"settings": {**run["settings"], "preset": preset}, "train_seconds": seconds, "cpu": cpu,
                      "mean_accuracy_percent": {**run["mean_accuracy_percent"], "x": x}}
    fast, quick = trained("fast", 1000.0, 95.0), trained("quick", 2000.0, 96.0)
    lines = report._sanet_preset_comparisons({"runs/f": fast, "runs/q": quick})
    assert lines == ["", "`--preset fast` against `--preset quick`, the same 2 folds of 3000 episodes of 12 frames at 320 x 240"
                         " (`runs/f`, `runs/q`): X / Y / Z / theta / action 95.00 / 50.00 / 50.00 / 50.00 / 50.00 against"
                         " 96.00 / 50.00 / 50.00 / 50.00 / 50.00 (mean over the folds, each fold's vote sharpness chosen on"
                         " validation); its epochs took 16 min 40 s against 33 min 20 s (2.00x as fast) on CPU A."]
    # the quick preset at another masked-frame size is compared with it too, its flag named
    smaller = trained("quick", 1400.0, 95.5)
    smaller["settings"] = {**smaller["settings"], "train": {**smaller["settings"]["train"], "frame_hw": [60, 80]}}
    lines = report._sanet_preset_comparisons({"runs/s": smaller, "runs/q": quick})
    assert lines[1].startswith("`--preset quick --frame-size 80x60` against `--preset quick`, the same 2 folds")
    assert "its epochs took 23 min 20 s against 33 min 20 s (1.43x as fast) on CPU A." in lines[1]
    # a run with freed memory kept against one from before sanet train kept it: the ratio says it mixes both
    lines = report._sanet_preset_comparisons({"runs/s": smaller | {"kept_freed_memory": True}, "runs/q": quick})
    assert lines[1].endswith("(1.43x as fast) on CPU A, the first with freed memory kept for reuse and the other with"
                             " malloc's defaults (`kukapick.machine.keep_freed_memory`), which accounts for part of the ratio.")
    # no quick run on the same CPU, or on the same data: nothing to compare against
    assert report._sanet_preset_comparisons({"runs/f": fast, "runs/q": trained("quick", 2000.0, 96.0, cpu="CPU B")}) == []
    assert report._sanet_preset_comparisons({"runs/f": fast, "runs/q": trained("quick", 2000.0, 96.0, data="/d/o")}) == []


def test_the_allocator_pair_compares_epochs_time_and_accuracy_and_refuses_other_differences():
    def trained(kept: bool, seconds: float, x: float = 96.0) -> dict:
        run = _sanet_run("/d/q3000", episodes=3000, frames=12)
        return run | {"settings": {**run["settings"], "preset": "fast"}, "train_seconds": seconds, "cpu": "CPU A",
                      "kept_freed_memory": kept, "mean_accuracy_percent": {**run["mean_accuracy_percent"], "x": x}}
    line = report._sanet_allocator_comparison({"runs": {"runs/k": trained(True, 400.0), "runs/d": trained(False, 540.0)}})
    assert ("1 fold of 3000 episodes of 12 frames at 320 x 240 with `--preset fast` (`runs/k`, `runs/d`; `kukapick sanet"
            " eval --run runs/k runs/d --json docs/results/sanet_allocator.json`): its epochs took 6 min 40 s against 9 min 0 s"
            " with malloc's defaults (`train_sanet(..., keep_freed_memory=False)`), 1.35x as fast, on CPU A; held-out"
            " X / Y / Z / theta / action 96.00 / 50.00 / 50.00 / 50.00 / 50.00 in both.") in line
    line = report._sanet_allocator_comparison({"runs": {"runs/k": trained(True, 400.0), "runs/d": trained(False, 540.0, 95.0)}})
    assert "96.00 / 50.00 / 50.00 / 50.00 / 50.00 against 95.00 / 50.00 / 50.00 / 50.00 / 50.00." in line
    assert report._sanet_allocator_comparison({"runs": {"runs/k": trained(True, 400.0)}}) == ""  # no pair
    other = trained(False, 540.0)
    other["settings"] = {**other["settings"], "preset": "quick"}
    with pytest.raises(ValueError, match="differ by more than how malloc treated freed memory"):
        report._sanet_allocator_comparison({"runs": {"runs/k": trained(True, 400.0), "runs/d": other}})


def test_sanet_rows_compare_runs_as_trained_and_name_later_training_settings():
    heads = ("x", "y", "z", "theta", "action")

    def run(train: dict, folds: dict[str, list[float]], as_trained: dict[str, list[float]] | None = None) -> dict:
        summary = {"settings": {"ablation": "none", "train": {"max_epochs": 8, **train}}, "folds_run": 2,
                   "episodes": 300, "per_fold_accuracy_percent": folds,
                   "mean_accuracy_percent": {name: float(np.mean(values)) for name, values in folds.items()},
                   "sd_accuracy_percent": {name: float(np.std(values, ddof=1)) for name, values in folds.items()}}
        return summary | ({"per_fold_accuracy_as_trained_percent": as_trained} if as_trained else {})

    calibrated = run({"approach_axis_weight": 100.0, "tcp_huber_beta_cm": 0.1}, {name: [92.0, 94.0] for name in heads},
                     as_trained={name: [90.0, 92.0] for name in heads})
    older = run({}, {name: [80.0, 84.0] for name in heads})  # from before the weight was a setting: weight 1
    rows = report._sanet_rows({"new": calibrated, "old": older}, reference=calibrated)
    assert rows[0] == ["SA-Net (2 folds)", *["91.0 ± 1.4"] * 5]  # as trained, not as calibrated
    assert rows[1] == ["SA-Net, approach-axis loss weight 1 (not 100), TCP losses linear beyond 1 cm (not 0.1) (2 folds)",
                       *["82.0 ± 2.8"] * 5]


def test_sanet_observer_gap_table_reads_each_gaps_report(root: Path):
    for path in (root / "docs" / "results").glob("sanet_observe_gap*.json"):
        path.unlink()
    assert "at each frame gap g" not in report.results_markdown(root)
    for gap, action, ms in ((4, 0.7, 120.0), (2, 0.9, 9.5)):
        summary = {"gap": gap, "episodes": 40, "steps": 1600 - 80 * gap, "steady_steps": 1000, "data": "test_normal",
                   "model": "runs/r/fold_0/model.pt", "action_agreement_steady": 0.99, "mean_ms_per_observation": ms,
                   "agreement": {"x": 0.95, "y": 0.9, "z": 0.92, "theta": 1.0, "action": action}}
        (root / "docs" / "results" / f"sanet_observe_gap{gap}.json").write_text(json.dumps(summary))
    page = report.results_markdown(root)
    assert "The observer over the 40 episodes of `test_normal` at each frame gap g" in page
    assert "for g in 2 4; do kukapick sanet observe --model runs/r/fold_0/model.pt --shard test_normal/episode_*.npz" in page
    assert page.index("| 2 (t-4, t-2, t) | 95.0 | 90.0 | 92.0 | 100.0 | 90.0 | 99.0 (1000 of 1440 steps) |") \
        < page.index("| 4 (t-8, t-4, t) | 95.0 | 90.0 | 92.0 | 100.0 | 70.0 | 99.0 (1000 of 1280 steps) |")
    assert "own times per observation (`mean_ms_per_observation`) range from 9.5 to 120.0 ms, not a spread of the gap" in page


def test_the_training_step_benchmark_projects_the_main_runs_steps_onto_its_cpu(root: Path):
    bench = {"cpu": "Intel(R) Xeon(R) Processor @ 2.00GHz", "bf16_instructions": False, "threads": 2, "peer": "float32 eager",
             "ms_per_step": {"bfloat16 compiled": 550.0, "float32 compiled": 250.0, "float32 eager": 340.0},
             "auto": "float32 compiled", "projected_train_seconds": 6000.0,
             "main_run": {"run": "runs/s", "steps": 24000, "train_seconds": 3240.0, "precision": "bf16", "cpu": None}}
    for other_cpu in (root / "docs" / "results").glob("sanet_train_step_*.json"):
        other_cpu.unlink()  # the one benchmark this test writes is the only one
    (root / "docs" / "results" / "sanet_train_step.json").write_text(json.dumps(bench))
    page = report.results_markdown(root)
    assert ("on Intel(R) Xeon(R) Processor @ 2.00GHz, without bfloat16 instructions, 2 torch threads: bfloat16 compiled "
            "550 ms, float32 compiled 250 ms (what `--precision auto` runs there), float32 eager 340 ms.") in page
    assert ("about 24000 training steps would take 100 min 0 s there, validation aside, against its epochs' 54 min 0 s "
            "(135 ms a step, validation included) on a CPU with bfloat16 instructions") in page
    bench["main_run"]["cpu"] = "Intel(R) Xeon(R) Platinum 8481C CPU @ 2.70GHz"  # a run that recorded its CPU
    (root / "docs" / "results" / "sanet_train_step.json").write_text(json.dumps(bench))
    assert "validation included) on Intel(R) Xeon(R) Platinum 8481C CPU @ 2.70GHz." in report.results_markdown(root)
    bench["projected_fast_train_seconds"] = 3000.0  # a benchmark that timed the fast preset too
    (root / "docs" / "results" / "sanet_train_step.json").write_text(json.dumps(bench))
    assert "2.70GHz. With `--preset fast` the same steps would take 50 min 0 s there." in report.results_markdown(root)
    assert "FlopCounterMode" not in report.results_markdown(root)  # a benchmark that did not count FLOPs
    bench |= {"gflop_per_step": {"quick": 15.0, "fast": 6.0}, "matmul_gflops": 180.0, "matmul_dtype": "float32",
              "floor_train_seconds": 24000 * 15.0 / 180.0}
    (root / "docs" / "results" / "sanet_train_step.json").write_text(json.dumps(bench))
    assert ("A quick-preset step is 15.0 GFLOP (its convolutions and matrix products forward and backward, as torch's"
            " `FlopCounterMode` counts them), a fast-preset one 6.0; float32 compiled runs at 60 GFLOP/s, 33% of the"
            " 180 GFLOP/s of a 2048 x 2048 float32 matrix product timed in the same turns, and even at that rate the"
            " main run's steps would take 33 min 20 s there.") in report.results_markdown(root)
    for kept, text in ((True, "2 torch threads, freed memory kept for reuse as `sanet train` keeps it: bfloat16"),
                       (False, "2 torch threads, malloc's defaults (`--malloc-defaults`; `sanet train` keeps freed memory): bfloat16")):
        (root / "docs" / "results" / "sanet_train_step.json").write_text(json.dumps(bench | {"kept_freed_memory": kept}))
        assert text in report.results_markdown(root)


def test_each_cpus_training_step_benchmark_gets_a_bullet_of_its_own(root: Path):
    bench = {"bf16_instructions": False, "threads": 2, "peer": "float32 eager", "auto": "float32 compiled",
             "ms_per_step": {"float32 compiled": 250.0, "float32 eager": 340.0}, "projected_train_seconds": 6000.0,
             "main_run": {"run": "runs/s", "steps": 24000, "train_seconds": 3240.0, "precision": "bf16", "cpu": None}}
    for name, cpu in (("sanet_train_step.json", "Intel Xeon"), ("sanet_train_step_amd_epyc.json", "AMD EPYC")):
        (root / "docs" / "results" / name).write_text(json.dumps(bench | {"cpu": cpu}))
    page = report.results_markdown(root)
    assert ("- The training time depends on the CPU: `python benchmarks/sanet_train_step.py --json"
            " docs/results/sanet_train_step.json` timed the quick preset's training step") in page
    assert ("- On another CPU: `python benchmarks/sanet_train_step.py --json docs/results/sanet_train_step_amd_epyc.json`"
            " timed the quick preset's training step (the batch's read included, the variants in turns) on AMD EPYC,") in page
    assert page.index("on Intel Xeon,") < page.index("on AMD EPYC,")


def test_a_results_file_that_is_not_json_is_named(root: Path):
    (root / "docs" / "results" / "oracle_100.json").write_text('{"episodes": 100,')  # a hand edit cut short
    with pytest.raises(ValueError, match=r"docs/results/oracle_100.json is not valid JSON: Expecting"):
        report.results_markdown(root)


def test_the_observer_section_names_the_model_it_measured(root: Path):
    main_name = json.loads((root / "docs" / "results" / "sanet_quick.json").read_text())["main_run"]

    def observe_with(model):
        def edit(data):
            data["model"] = model
        return edit
    for model, named in ((f"{main_name}/fold_0/model.pt", None),
                         ("runs/elsewhere/fold_1/model.pt", "The model is `runs/elsewhere`'s fold 2: not a fold of the main run.")):
        _edit(root, "sanet_observe.json", observe_with(model))
        page = report.results_markdown(root)
        assert f"kukapick sanet observe --model {model} --seed" in page
        assert (named in page) if named else "The model is `" not in page


def test_centroid_rows_come_from_the_baseline_s_own_scoring_where_it_scored_a_set(root: Path):
    main_json = json.loads((root / "docs" / "results" / "sanet_quick.json").read_text())
    robustness = main_json["robustness"]
    normal, distractor = (next(name for name in robustness if name.endswith(kind)) for kind in ("normal", "distractor"))
    heads = report.SANET_HEADS
    baseline = {"calibration": {"data": "runs/quick30", "episodes": 30, "recording": {"seed": 0, "config": {
        "frames_per_episode": 12}}}, "seed": 0, "robustness": {
        normal: {"samples": robustness[normal]["samples"], "centroid": {head: [61.0] for head in heads}},
        distractor: {"samples": robustness[distractor]["samples"] - 1, "centroid": {head: [42.0] for head in heads}}}}
    (root / "docs" / "results" / "sanet_centroid.json").write_text(json.dumps(baseline))
    page = report.results_markdown(root)
    assert f"| centroid tracking, {normal} ({robustness[normal]['samples']} samples) | 61.0 | 61.0 |" in page
    assert f"| centroid tracking, {distractor} ({robustness[distractor]['samples'] - 1} samples) | 42.0 |" in page
    old = " / ".join(f"{robustness[normal]['centroid'][head][0]:.1f}" for head in heads)
    assert (f"Centroid tracking: `kukapick sanet baseline --data runs/quick30 --test-data runs/{normal} runs/{distractor}"
            " --json docs/results/sanet_centroid.json`, calibrated on the 30 episodes of `kukapick sanet dataset --out"
            " runs/quick30 --episodes 30 --frames 12 --seed 0`") in page
    assert f"(on `{normal}`, X / Y / Z / theta / action {old})" in page
    assert (f"Recorded again for it: `{distractor}` ({robustness[distractor]['samples'] - 1} samples against "
            f"{robustness[distractor]['samples']})") in page


def test_a_later_run_s_centroid_row_is_on_the_frames_its_sanet_row_was_scored_on(root: Path):
    from kukapick.sanet.settings import DISTRACTOR_PLACEMENT

    main_json = json.loads((root / "docs" / "results" / "sanet_quick.json").read_text())
    main_name, heads = main_json["main_run"], report.SANET_HEADS

    def recording(placement: str) -> dict:
        return {"seed": 2, "distractor": placement, "config": {"condition": "distractor", "frames_per_episode": 40}}
    baseline = {"calibration": {"data": "runs/quick30", "episodes": 30, "recording": {"seed": 0, "config": {
        "frames_per_episode": 12}}}, "seed": 0, "robustness": {"test_distractor_resting": {
            "samples": 884, "recording": recording(DISTRACTOR_PLACEMENT), "centroid": {head: [42.0] for head in heads}}}}
    (root / "docs" / "results" / "sanet_centroid.json").write_text(json.dumps(baseline))
    for placement, centroid, pushed in (("static, on the furniture", "11.1", True), (DISTRACTOR_PLACEMENT, "42.0", False)):
        def add(data):
            again = json.loads(json.dumps(data["runs"][main_name]))
            again["robustness"] = {"test_distractor_resting": {
                "samples": 883, "episodes": 40, "sanet": {head: [97.0] for head in heads},
                "centroid": {head: [11.1] for head in heads}, "recording": recording(placement)}}
            data["runs"]["runs/again"] = again
        _edit(root, "sanet_quick.json", add)
        section = report.results_markdown(root)
        section = section[section.index("--out runs/again"):]
        section = section[:section.index("###")]
        assert f"| centroid tracking, test_distractor_resting ({'883' if pushed else '884'} samples) | {centroid} |" in section
        assert ("`test_distractor_resting` was scored here as recorded before each reset took the last episode's"
                " look-alike out of the scene" in section) is pushed


def test_the_observer_s_peak_memory_is_in_mb_and_an_older_report_s_mib_converted(root: Path):
    def observed(**memory):
        def edit(data):
            data.pop("peak_memory_mb", None)
            data.update(memory)
        return edit
    _edit(root, "sanet_observe.json", observed(peak_memory_mb=700.0))  # as sanet observe wrote it before: MiB
    assert "| 734 MB (700 MiB, which its report called MB) | 742 MB |" in report.results_markdown(root)
    _edit(root, "sanet_observe.json", observed(peak_memory_bytes=750_000_000))
    page = report.results_markdown(root)
    assert "| 750 MB | 742 MB |" in page and "peak memory under 742 MB **not met**" in page


def test_the_rgb_only_note_says_whether_the_corrected_ablation_was_run():
    def run(depth_free: bool | None) -> dict:
        return {"settings": {"ablation": "rgb_only"}, **({} if depth_free is None else {"model": {"depth_free_box": depth_free}})}

    assert report._rgb_only_note({"a": run(True)}) == ""  # no row fed from the depth: nothing to explain
    assert report._rgb_only_note({"old": run(None)}).endswith("the corrected ablation has not been run again yet.")
    assert report._rgb_only_note({"old": run(None), "new": run(True)}).endswith(
        "an RGB-only row without that label is the corrected ablation (`new`).")


def test_a_fresh_normal_set_of_a_run_on_seed_0_data_says_its_episodes_are_not_those_the_design_was_chosen_on(root: Path):
    main_json = json.loads((root / "docs" / "results" / "sanet_quick.json").read_text())
    main_name = main_json["main_run"]
    heads = next(iter(main_json["robustness"].values()))["sanet"]
    note = ("`test_normal500` is 500 episodes of 12 frames recorded with `--seed 5` in the normal condition (4000"
            " samples). The held-out folds are episodes of the `--seed 0` recordings")

    def add(data, recording_seed=0, condition="normal"):
        again = json.loads(json.dumps(data["runs"][main_name])) | {"recording_seed": recording_seed}
        again["robustness"] = {"test_normal500": {
            "samples": 4000, "episodes": 500, "sanet": {head: [97.0] for head in heads},
            "centroid": {head: [11.1] for head in heads},
            "recording": {"seed": 5, "config": {"condition": condition, "frames_per_episode": 12}}}}
        data["runs"]["runs/again"] = again
    _edit(root, "sanet_quick.json", add)
    section = report.results_markdown(root)
    section = section[section.index("--out runs/again"):]
    assert note in section[:section.index("###")] and "This set's episodes are none of those (its seed is another;" in section
    for other in ({"recording_seed": 7}, {"condition": "dim"}):  # other training data; not the normal condition
        _edit(root, "sanet_quick.json", lambda data: add(data, **other))
        assert note not in report.results_markdown(root)

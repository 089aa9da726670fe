"""SA-Net: labels, phase I, the ConvLSTM cell, the network, data shards, training, observer."""

from __future__ import annotations

import hashlib
import io
import json
import math
import re
import shutil
import sys
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from kukapick.machine import cpu_has_bf16, cpu_model
from kukapick.sanet.inputs import (BOX_GEOMETRY_SIZE, CachedStream, InputCache, ShardStream, brighten, buffered_box,
                                   Sample, index_samples, make_inputs, occluded_frames, samples_of_shard)
from kukapick.sanet.labels import GRID, HEAD_NAMES, HEADING_NAMES, heading_label
from kukapick.sanet.model import ConvLSTM, ConvLSTMCell, PointVotes, SANet, SANetConfig
from kukapick.sanet.recording import (
    LABEL_FIELDS, SANET_CAMERA, SHARD_FIELDS, EpisodeRecorder, RecordingConfig, SANetDataError, dataset_camera,
    dataset_settings, dqn_action, episode_seed, list_shards, load_shard, occlude_gripper, orientation_for, record_dataset, visible_action,
    write_shard,
)
from kukapick.io import settings_changes
from kukapick.sanet.settings import PRESETS

TINY = {"frame_hw": (48, 64), "crop_hw": (30, 20)}


def test_conv_lstm_cell_matches_a_hand_computed_step():
    cell = ConvLSTMCell(in_channels=1, hidden_channels=1, kernel_size=1)
    with torch.no_grad():
        # 1x1 conv over [x, h]: gate = w_x * x + w_h * h + b, channels ordered i, f, o, g
        cell.gates.weight.copy_(torch.tensor([[0.5, -1.0], [1.0, 0.5], [-0.5, 2.0], [2.0, 1.0]]).view(4, 2, 1, 1))
        cell.gates.bias.copy_(torch.tensor([0.1, 0.2, 0.3, -0.4]))
    x, h, c = 0.8, -0.3, 0.6
    i = 1 / (1 + math.exp(-(0.5 * x - 1.0 * h + 0.1)))
    f = 1 / (1 + math.exp(-(1.0 * x + 0.5 * h + 0.2)))
    o = 1 / (1 + math.exp(-(-0.5 * x + 2.0 * h + 0.3)))
    g = math.tanh(2.0 * x + 1.0 * h - 0.4)
    c_expected = f * c + i * g
    h_expected = o * math.tanh(c_expected)
    state = (torch.full((1, 1, 2, 2), h), torch.full((1, 1, 2, 2), c))
    h_next, c_next = cell(torch.full((1, 1, 2, 2), x), state)
    assert torch.allclose(c_next, torch.full_like(c_next, c_expected), atol=1e-6)
    assert torch.allclose(h_next, torch.full_like(h_next, h_expected), atol=1e-6)


def test_conv_lstm_layer_carries_its_state_across_steps_with_the_gates_in_order():
    """Two hidden channels over three steps against the equations written per pixel: a layer that
    dropped the state between steps, or read the gates in another order, would differ."""
    torch.manual_seed(0)
    layer = ConvLSTM(in_channels=2, hidden_channels=2, kernel_size=1)
    sequence = torch.randn(1, 3, 2, 1, 1)
    weight = layer.cell.gates.weight.detach()[:, :, 0, 0]  # (4 gates x 2 hidden, 2 inputs + 2 hidden)
    bias = layer.cell.gates.bias.detach()
    h, c = torch.zeros(2), torch.zeros(2)
    expected = []
    for step in range(3):
        gates = weight @ torch.cat([sequence[0, step, :, 0, 0], h]) + bias
        i, f, o, g = gates[0:2], gates[2:4], gates[4:6], gates[6:8]
        c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
        h = torch.sigmoid(o) * torch.tanh(c)
        expected.append(h)
    with torch.no_grad():
        outputs = layer(sequence)[0, :, :, 0, 0]
    assert torch.allclose(outputs, torch.stack(expected), atol=1e-6)
    assert not torch.allclose(outputs[2], layer.cell(sequence[:, 2])[0][0, :, 0, 0].detach(), atol=1e-3)


@pytest.mark.parametrize("ablation", ["none", "no_relative_xy", "theta_frame_t_only", "rgb_only", "no_box_geometry",
                                      "no_point_votes", "no_vote_heading"])
def test_shapes_through_the_network(ablation):
    config = SANetConfig.for_ablation(ablation, **TINY)
    model = SANet(config)
    out = model(torch.zeros(2, config.in_channels + 2, *TINY["frame_hw"]),
                torch.zeros(2, 3, config.in_channels, *TINY["crop_hw"]), torch.zeros(2, BOX_GEOMETRY_SIZE),
                torch.zeros(2, 3, *TINY["crop_hw"]))
    assert {name: tuple(out[name].shape) for name in ("x", "y", "z", "theta", "action")} == {
        "x": (2, 5), "y": (2, 9), "z": (2, 7), "theta": (2, 6), "action": (2, 7)}
    assert ("relative_xyz" in out) == (ablation != "no_relative_xy")
    assert hasattr(model, "box_branch") == (ablation != "no_box_geometry")
    assert ("tcp_m" in out) == (ablation not in ("no_point_votes", "rgb_only"))
    votes = getattr(model, "point_votes", None)
    assert (votes is not None and votes.film is not None) == (ablation not in ("no_point_votes", "rgb_only", "no_vote_heading"))


def test_rgb_only_reads_no_number_that_comes_from_the_depth(tmp_path):
    from kukapick.sanet.inputs import BOX_PLACE_SIZE

    torch.manual_seed(0)
    config = SANetConfig.for_ablation("rgb_only", **TINY)
    model = SANet(config).eval()
    frame, crops = torch.rand(2, config.in_channels + 2, *TINY["frame_hw"]), torch.rand(2, 3, 3, *TINY["crop_hw"])
    geometry, points = torch.rand(2, BOX_GEOMETRY_SIZE), torch.rand(2, 3, *TINY["crop_hw"])
    other_depth = geometry.clone()
    other_depth[:, BOX_PLACE_SIZE:] += 1.0  # the depth percentiles and the surface's world extent
    other_place = geometry.clone()
    other_place[:, :BOX_PLACE_SIZE] += 1.0
    with torch.no_grad():
        outputs = [model(frame, crops, g, points) for g in (geometry, other_depth, other_place)]
    assert all(torch.equal(outputs[0][head], outputs[1][head]) for head in ("x", "y", "z"))
    assert not torch.allclose(outputs[0]["x"], outputs[2]["x"])  # the box's place still counts
    # a run saved before the switch fed the box branch all the numbers, and loads so
    from kukapick.sanet.train import load_model, save_checkpoint

    older = SANet(SANetConfig.for_ablation("rgb_only", **TINY, depth_free_box=False))
    save_checkpoint(tmp_path / "older.pt", older, {})
    saved = torch.load(tmp_path / "older.pt", weights_only=True)
    del saved["config"]["depth_free_box"]
    torch.save(saved, tmp_path / "older.pt")
    loaded = load_model(tmp_path / "older.pt")[0]
    assert loaded.box_branch[0].in_features == BOX_GEOMETRY_SIZE and not loaded.config.depth_free_box
    # and a fold of it is not resumed, nor reused, by an RGB-only run of the current design
    from kukapick.sanet.train import _check_design

    with pytest.raises(ValueError, match=r"older\.pt was trained with another network \(box_geometry_size: 15 -> 4\)"):
        _check_design(tmp_path / "older.pt", saved, config)
    _check_design(tmp_path / "older.pt", saved, SANetConfig.for_ablation("rgb_only", **TINY, depth_free_box=False))
    full = SANetConfig.for_ablation("none", **TINY)  # with depth the switch changes nothing: older runs resume
    _check_design(tmp_path / "older.pt", {"config": {**full.to_dict(), "depth_free_box": False}}, full)


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_each_preset_builds_a_net_for_its_input_sizes(preset):
    sizes = PRESETS[preset].model_sizes()
    model = SANet(SANetConfig.for_ablation("none", **sizes))
    (height, width), (crop_height, crop_width) = sizes["frame_hw"], sizes["crop_hw"]
    out = model(torch.zeros(1, 6, height, width), torch.zeros(1, 3, 4, crop_height, crop_width),
                torch.zeros(1, BOX_GEOMETRY_SIZE), torch.zeros(1, 3, crop_height, crop_width))
    assert tuple(out["x"].shape) == (1, 5) and tuple(out["tcp_m"].shape) == (1, 3)
    assert model.point_votes.features[0][0].out_channels == sizes["vote_channels"]


def test_the_default_config_is_the_quick_presets_network():
    assert SANetConfig() == SANetConfig.for_ablation("none", **PRESETS["quick"].model_sizes())


@pytest.mark.parametrize(("override", "message"), [({"lr": 0.0}, "lr must be positive and finite, got 0.0"),
                                                    ({"occlusion_fraction": 1.5}, r"occlusion_fraction must lie in \[0, 1\], got 1.5"),
                                                    ({"max_epochs": 0}, "max_epochs must be at least 1, got 0"),
                                                    ({"only_folds": 0}, r"only_folds must lie in \[1, folds=5\], got 0"),
                                                    ({"seed": -1}, r"seed must lie in \[0, 2\*\*32 - 1\], got -1"),
                                                    ({"seed": 2**32}, r"seed must lie in \[0, 2\*\*32 - 1\], got 4294967296"),
                                                    ({"frame_hw": (30, 40)}, r"--frame-size 40x30 is too small"),
                                                    ({}, "data: no dataset.json")])  # a wrong --data
def test_training_rejects_a_bad_override_before_writing_anything(tmp_path, override, message):
    from kukapick.sanet.train import train_sanet

    with pytest.raises(ValueError, match=message):
        train_sanet(tmp_path / "data", tmp_path / "run", **override)
    assert not (tmp_path / "run").exists()


def test_training_precision_and_the_votes_tally_in_float32_under_bfloat16():
    from kukapick.sanet.train import autocast_dtype

    assert autocast_dtype("bf16", "cpu") is torch.bfloat16 and autocast_dtype("fp32", "cpu") is None
    assert autocast_dtype("auto", "cpu") is (torch.bfloat16 if cpu_has_bf16() else None)
    with pytest.raises(ValueError, match="precision must be one of"):
        autocast_dtype("fp16", "cpu")
    torch.manual_seed(0)
    model = SANet(SANetConfig(**TINY)).eval()
    inputs = (torch.rand(2, 6, *TINY["frame_hw"]), torch.rand(2, 3, 4, *TINY["crop_hw"]),
              torch.rand(2, BOX_GEOMETRY_SIZE), torch.rand(2, 3, *TINY["crop_hw"]) + 0.5)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(*inputs)
    # bfloat16 holds 8 bits of mantissa, about 4 mm at 1 m: the voted TCP must not pass through it
    assert out["tcp_m"].dtype == torch.float32
    votes = PointVotes(in_channels=4)
    with torch.no_grad():
        for parameter in votes.features.parameters():  # uniform weights, zero offsets: the points' mean
            parameter.zero_()
        points = 1.0 + 0.0003 * torch.arange(3 * 6 * 4, dtype=torch.float32).reshape(1, 3, 6, 4) / 72
        with torch.autocast("cpu", dtype=torch.bfloat16):
            tallied = votes(torch.zeros(1, 4, 6, 4), points)
    voters = points[:, :, ::2, ::2].flatten(2).mean(2)  # the votes sit at half the crop's size
    assert torch.allclose(tallied, voters, atol=1e-6)  # in bfloat16 each would round to 1.0


def _tiny_training_batch(batch: int = 4) -> tuple[SANet, list[torch.Tensor], torch.Tensor, torch.Tensor]:
    """A tiny SA-Net and a random batch of its inputs, labels and targets."""
    torch.manual_seed(0)
    model = SANet(SANetConfig(**TINY))
    (h, w), (ch, cw) = TINY["frame_hw"], TINY["crop_hw"]
    inputs = [torch.rand(batch, 6, h, w), torch.rand(batch, 3, 4, ch, cw), torch.rand(batch, BOX_GEOMETRY_SIZE),
              0.5 + 0.05 * torch.randn(batch, 3, ch, cw)]
    labels = torch.stack([torch.randint(0, n, (batch,)) for n in (5, 9, 7, 6, 7)], 1)
    axis = torch.nn.functional.normalize(torch.randn(batch, 3), dim=1)
    targets = torch.cat([torch.randn(batch, 3), axis, 0.5 + 0.05 * torch.randn(batch, 3)], 1)
    return model, inputs, labels, targets


def test_a_training_step_whose_compilation_fails_warns_and_runs_eagerly(monkeypatch):
    from kukapick.sanet.train import compiled_training_loss, forward_training_loss

    attempts = []

    def no_compiler(function):
        def fails(*args):
            attempts.append(args)
            raise RuntimeError("no C++ compiler")
        return fails

    monkeypatch.setattr(torch, "compile", no_compiler)
    model, inputs, labels, targets = _tiny_training_batch()
    args = (model, inputs, labels, targets, torch.zeros(3), torch.ones(3), PRESETS["quick"], None)
    step = compiled_training_loss()
    with pytest.warns(RuntimeWarning, match="torch.compile failed .RuntimeError: no C.. compiler.; training without it"):
        first = step(*args)
    assert first.item() == pytest.approx(forward_training_loss(*args).item(), rel=1e-6)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no second warning
        assert step(*args).item() == pytest.approx(first.item(), rel=1e-6)
    assert len(attempts) == 1  # it tries once, then stays eager


@pytest.mark.slow
def test_the_compiled_training_step_computes_the_eager_loss_and_gradients():
    from kukapick.sanet.train import compiled_training_loss, forward_training_loss

    model, inputs, labels, targets = _tiny_training_batch()
    args = (model, inputs, labels, targets, torch.zeros(3), torch.ones(3), PRESETS["quick"], None)
    eager = forward_training_loss(*args)
    eager.backward()
    eager_gradient = torch.cat([parameter.grad.flatten() for parameter in model.parameters()])
    model.zero_grad()
    compiled = compiled_training_loss()(*args)
    compiled.backward()
    assert compiled.item() == pytest.approx(eager.item(), rel=1e-4)
    # as one vector: the biases before batch norm have a true gradient of 0 and both give rounding noise
    gradient = torch.cat([parameter.grad.flatten() for parameter in model.parameters()])
    assert (gradient - eager_gradient).norm() < 1e-3 * eager_gradient.norm()


def test_point_votes_average_surface_points_and_score_the_nearest_cell():
    votes = PointVotes(in_channels=4)
    with torch.no_grad():
        for parameter in votes.features.parameters():  # uniform weights, zero offsets: the plain mean
            parameter.zero_()
    points = torch.zeros(1, 3, 6, 4)
    points[0, 0], points[0, 1], points[0, 2] = 0.3, torch.tensor([-0.1, 0.5, 0.1, 0.5]), 0.2
    tcp = votes(torch.zeros(1, 4, 6, 4), points)
    # the votes sit at half the crop's size: the points of every other row and column (y -0.1 and 0.1)
    assert torch.allclose(tcp, torch.tensor([[0.3, 0.0, 0.2]]), atol=1e-6)
    logits = votes.cell_logits(torch.tensor(GRID.cell_centre_m((3, 7, 1)), dtype=torch.float32)[None])
    assert [int(logits[name].argmax()) for name in ("x", "y", "z")] == [3, 7, 1]


def test_the_heading_context_starts_neutral_and_then_steers_the_votes():
    torch.manual_seed(0)
    plain, steered = PointVotes(in_channels=4), PointVotes(in_channels=4, context_size=5)
    steered.features.load_state_dict(plain.features.state_dict())
    plain.eval(), steered.eval()
    crop, points, context = torch.randn(2, 4, 6, 4), torch.randn(2, 3, 6, 4) * 0.1, torch.randn(2, 5)
    with torch.no_grad():
        assert torch.allclose(steered(crop, points, context), plain(crop, points))  # FiLM starts at zero
        steered.film.weight.normal_()
        assert not torch.allclose(steered(crop, points, context), plain(crop, points))


def test_grid_cell_and_heading_of_a_known_gripper_pose():
    from kukapick.envs.kuka_pick_env import KukaPickEnv

    env = KukaPickEnv()
    env.reset(seed=0)
    target = GRID.cell_centre_m((2, 4, 3))
    env.arm.reset_to(target)  # the gripper-down pose
    assert GRID.cell(env.arm.tcp_position()) == (2, 4, 3)
    assert HEADING_NAMES[heading_label(env.arm.approach_axis())] == "down"
    target = GRID.cell_centre_m((4, 4, 2))  # pointing North (away from the base) needs the far cells
    env.arm.teleport_tcp_pose(target, orientation_for(np.array([1.0, 0.0, 0.0]), 0.3), ik_iterations=20)
    assert GRID.cell(env.arm.tcp_position()) == (4, 4, 2)
    assert HEADING_NAMES[heading_label(env.arm.approach_axis())] == "north"
    env.close()


def test_grid_edges_and_headings():
    assert GRID.cell(GRID.low_m) == (0, 0, 0)
    assert GRID.cell(np.array(GRID.high_m) + 1.0) == (4, 8, 6)  # outside: the nearest edge cell
    for k in range(1, 5):  # a point on a face belongs to the cell above it
        assert GRID.cell(np.array(GRID.low_m) + k * np.array(GRID.cell_size_m)) == (k, k, k)
    size = GRID.cell_size_m
    point = GRID.cell_centre_m((1, 2, 3)) + np.array([0.5 * size[0] - 0.004, 0.0, -0.5 * size[2] + 0.007])
    assert np.allclose(GRID.distance_to_face_m(point[None]), [[0.004, 0.5 * size[1], 0.007]])
    assert [HEADING_NAMES[heading_label(v)] for v in ([0.2, -1, 0.3], [0, 0.1, 2], [-3, 1, 1])] == ["east", "up", "south"]
    with pytest.raises(ValueError, match="non-zero"):
        heading_label(np.zeros(3))


def test_visible_action_labels():
    assert visible_action(4, np.array([0.019, 0.001, 0.0]), 0.02) == 4
    assert visible_action(4, np.array([0.001, 0.0, 0.0]), 0.02) == 0   # commanded but did not move: stop
    assert visible_action(4, np.array([0.0, 0.02, 0.0]), 0.02) == -1   # moved the wrong way: unusable
    assert visible_action(0, np.array([0.0, 0.0, 0.0]), 0.02) == 0


def test_buffered_crop_follows_the_thesis_formula():
    # X = 40 px wide, 20 px high: C_r = 0.1 * 40 + 10 = 14 px left/right, 0.1 * 20 + 10 = 12 px top/bottom
    assert buffered_box(np.array([100, 50, 140, 70]), 320, 240) == (86, 38, 154, 82)
    # a box in fractional pixels: the buffered one holds it whole (left and top down, right and bottom up);
    # C_r = 0.1 * 39.8 + 10 = 13.98 px and 0.1 * 19.7 + 10 = 11.97 px
    assert buffered_box(np.array([100.4, 50.6, 140.2, 70.3]), 320, 240) == (86, 38, 155, 83)
    assert buffered_box(np.array([2, 3, 30, 40]), 320, 240)[:2] == (0, 0)           # clipped to the frame
    assert buffered_box(np.array([300, 200, 319, 239]), 320, 240)[2:] == (320, 240)


def test_masking_and_crops_on_a_synthetic_frame():
    rgb = np.zeros((3, 60, 80, 3), np.uint8)
    depth = np.full((3, 60, 80), 2000, np.uint16)
    rgb[:, 20:30, 30:40] = 200           # the "gripper"
    rgb[:, 50:55, 0:5] = 255             # something else, far from it
    rgb[0, 20:30, 30:40, 0] = 10         # frame t-2 differs from t inside the box
    depth[:, 20:30, 30:35] = 1500        # the near half of the "gripper"
    frame, crops, geometry, points = make_inputs(rgb, depth, (0, 1, 2), np.array([30, 20, 40, 30]), (60, 80), (30, 20),
                                                 SANET_CAMERA)
    assert frame.shape == (6, 60, 80) and crops.shape == (3, 4, 30, 20)
    # centre (35, 25) px of an 80 x 60 frame, 10 x 10 px, depth percentiles 10 and 50 of 1.5 m / 2 m halves
    assert np.allclose(geometry[:6], [35 / 80, 25 / 60, 10 / 80, 10 / 60, 0.5, 1.75 / 3])
    # the gripper's surface: the near half (depth 1.5 m, columns 30-34), back-projected with the camera
    # at the frame's size; its extent in world metres, mean then minimum then maximum
    camera = SANET_CAMERA.resized(80, 60)
    rows, columns = np.mgrid[20:30, 30:35] + 0.5
    surface = camera.back_project(columns.ravel(), rows.ravel(), np.full(50, 1.5))
    assert np.allclose(geometry[6:], np.concatenate([surface.mean(0), surface.min(0), surface.max(0)]), atol=1e-5)
    assert np.allclose(camera.project(geometry[6:9]), [32.5, 25.0], atol=1e-3)  # the surface's centre
    # frame t's crop (the buffered box, 31 x 31 px from (19, 9)) as world points, nearest-neighbour resized
    assert points.shape == (3, 30, 20)
    left, top, right, bottom = buffered_box(np.array([30, 20, 40, 30]), 80, 60)
    row, column = (np.arange(30) * (bottom - top) / 30).astype(int)[12], (np.arange(20) * (right - left) / 20).astype(int)[10]
    expected = camera.back_project(left + column + 0.5, top + row + 0.5, depth[2, top + row, left + column] / 1000)
    assert np.allclose(points[:, 12, 10], expected, atol=1e-5)
    assert frame[4, 25, 35] > 0 and frame[4, 52, 2] == 0 and np.isclose(frame[4, 25, 79 - 1], 0)  # coordinates in the box
    assert frame[:3, 52, 2].max() == 0 and frame[3, 52, 2] == 0  # masked out, the depth too
    # the mask is the buffered box, not the bare one: its ring (columns 19-50, rows 9-40) keeps the 2 m depth
    assert (left, top, right, bottom) == (19, 9, 51, 41)
    assert np.isclose(frame[3, 12, 22], 2 / 3) and frame[3, 8, 18] == 0 and frame[3, 41, 51] == 0
    assert np.isclose(frame[1, 25, 35], 200 / 255)            # kept
    assert np.isclose(frame[3, 25, 37], 2.0 / 3.0)            # depth in units of 3 m
    assert crops[0, 0].mean() < crops[2, 0].mean()            # the crops are of their own frames
    without, _, no_box, _ = make_inputs(rgb, depth, (0, 1, 2), np.array([30, 20, 40, 30]), (60, 80), (30, 20),
                                     SANET_CAMERA, detection=False)
    assert without[:3, 52, 2].max() > 0 and not no_box.any()
    frames_batch, crops_batch = torch.from_numpy(np.stack([frame, frame])), torch.from_numpy(np.stack([crops, crops]))
    dimmed, dimmed_crops = frames_batch.clone(), crops_batch.clone()
    brighten(dimmed, dimmed_crops, torch.tensor([0.5, 3.0]))                # one factor per sample, in place
    assert torch.allclose(dimmed[0, :3], frames_batch[0, :3] * 0.5) and torch.equal(dimmed[:, 3:], frames_batch[:, 3:])
    assert torch.allclose(dimmed_crops[0, :, :3], crops_batch[0, :, :3] * 0.5)
    assert torch.equal(dimmed_crops[:, :, 3], crops_batch[:, :, 3])        # RGB only
    assert dimmed[1, :3].max() == dimmed_crops[1, :, :3].max() == 1.0      # clipped


def zero_shard(frames: int, height: int = 4, width: int = 4) -> dict[str, np.ndarray]:
    """Every shard array (:data:`SHARD_FIELDS`), zeros, for ``frames`` frames of ``height`` x ``width`` px."""
    sizes = {"H": height, "W": width}
    return {name: np.zeros((frames, *[sizes.get(dim, dim) for dim in shape]), dtype)
            for name, (dtype, shape) in SHARD_FIELDS.items()}


def samples_of_actions(actions: np.ndarray) -> list:
    """:func:`samples_of_shard` of a shard of zeros whose frames have these ``actions``."""
    return samples_of_shard(zero_shard(len(actions)) | {"action": actions}, 0, np.random.default_rng(0))


def test_triples_stay_inside_one_action():
    actions = np.array([-1] + [4] * 12 + [0] * 3 + [2] * 10, np.int8)
    samples = samples_of_actions(actions)
    assert samples
    for sample in samples:
        first, middle, t = sample.frames
        assert middle - first == t - middle and 2 <= t - middle <= 6
        assert np.all(actions[first + 1: t + 1] == sample.labels[4])
    assert {sample.labels[4] for sample in samples} == {4, 2}   # the 3-frame stop run is too short


def test_no_triple_spans_frames_without_a_usable_action():
    actions = np.array([-1] + [4] * 3 + [-1] * 8 + [2] * 8, np.int8)  # -1: frames no action label fits
    samples = samples_of_actions(actions)
    assert samples and {sample.labels[4] for sample in samples} == {2}


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("sanet") / "data"
    config = RecordingConfig(frames_per_episode=16, dqn_fraction=0.0, segment_steps=(12, 16))
    manifest = record_dataset(root, 4, seed=3, config=config)
    return root, manifest


@pytest.fixture(scope="module")
def tiny_test_set(tmp_path_factory):
    """Two episodes recorded as ``tiny_dataset``'s, with another seed: other episodes, as a robustness set's."""
    root = tmp_path_factory.mktemp("sanet_test") / "test_normal"
    record_dataset(root, 2, seed=4, config=RecordingConfig(frames_per_episode=16, dqn_fraction=0.0, segment_steps=(12, 16)))
    return root


def test_a_resumed_recording_records_a_truncated_shard_again_and_keeps_the_others(tmp_path):
    config, camera = RecordingConfig(frames_per_episode=5, dqn_fraction=0.0), SANET_CAMERA.resized(80, 60)
    record_dataset(tmp_path, 3, seed=0, config=config, camera=camera)
    shards = list_shards(tmp_path)
    whole = load_shard(shards[1])
    kept = [(shards[index].stat().st_ino, shards[index].stat().st_mtime_ns) for index in (0, 2)]
    shards[1].write_bytes(shards[1].read_bytes()[:200])  # an interrupted write's
    record_dataset(tmp_path, 3, seed=0, config=config, camera=camera)
    again = load_shard(shards[1])
    assert all(np.array_equal(whole[name], again[name]) for name in whole)
    assert [(shards[index].stat().st_ino, shards[index].stat().st_mtime_ns) for index in (0, 2)] == kept


def test_dataset_shards_and_manifest(tiny_dataset, tmp_path):
    root, manifest = tiny_dataset
    shards = list_shards(root)
    assert len(shards) == 4 and manifest["frames"] == 64 and manifest["complete"]
    assert manifest["frames_outside_grid"] == 0  # the random driver stays inside
    arrays = load_shard(shards[0])
    assert arrays["rgb"].shape == (16, 240, 320, 3) and arrays["depth_mm"].dtype == np.uint16
    assert arrays["gripper_mask"].any(axis=(1, 2)).all()            # the gripper is in view
    labels = load_shard(shards[0], LABEL_FIELDS)                    # labels only: the frames stay undecoded
    assert set(labels) == set(LABEL_FIELDS) and all(np.array_equal(labels[name], arrays[name]) for name in labels)
    box = arrays["gripper_box_xyxy"][0]
    v, u = np.nonzero(arrays["gripper_mask"][0])
    assert box[0] <= u.min() + 1 and box[2] >= u.max() - 1 and box[1] <= v.min() + 1 and box[3] >= v.max() - 1
    assert json.loads((root / "dataset.json").read_text())["episodes"] == 4
    written = {shard: (shard.stat().st_ino, shard.stat().st_mtime_ns) for shard in shards}
    again = record_dataset(root, 4, seed=3, config=RecordingConfig(frames_per_episode=16, dqn_fraction=0.0,
                                                                   segment_steps=(12, 16)))
    assert again["frames"] == manifest["frames"]                   # resumed: nothing re-recorded
    assert {shard: (shard.stat().st_ino, shard.stat().st_mtime_ns) for shard in shards} == written
    with pytest.raises(FileExistsError, match=r"other settings \(.*dataset.json: config.segment_steps: .*; seed: 3 -> 4\)"):
        record_dataset(root, 4, seed=4, config=RecordingConfig(frames_per_episode=16, dqn_fraction=0.0))
    assert dataset_camera(root) == SANET_CAMERA                    # phase I back-projects with it
    with pytest.raises(SANetDataError, match="dataset.json: no readable recording settings"):
        dataset_camera(tmp_path)


def _copy_dataset(root, out):
    """A copy of a dataset folder without its input cache."""
    shutil.copytree(root, out, ignore=shutil.ignore_patterns(".sanet_cache"))
    return out


def _copy_with_episodes(root, out, episodes: int):
    """A copy of the tiny dataset (no input cache), re-recorded with its first ``episodes`` episodes."""
    _copy_dataset(root, out)
    record_dataset(out, episodes, seed=3, config=RecordingConfig(frames_per_episode=16, dqn_fraction=0.0,
                                                                 segment_steps=(12, 16)))
    return out


def test_a_datasets_shards_are_those_its_manifest_lists(tiny_dataset, tmp_path):
    data = _copy_with_episodes(tiny_dataset[0], tmp_path / "data", 3)   # the fourth shard stays on disk
    assert [path.name for path in list_shards(data)] == [f"episode_{index:05d}.npz" for index in range(3)]
    (data / "episode_00001.npz").unlink()
    with pytest.raises(SANetDataError, match=r"1 of the 3 shards dataset.json lists are gone \(first episode_00001.npz\)"):
        list_shards(data)
    manifest = json.loads((data / "dataset.json").read_text())
    (data / "dataset.json").write_text(json.dumps(manifest | {"complete": False}))  # as an interrupted recording leaves it
    with pytest.raises(SANetDataError, match="dataset.json: the recording did not finish"):
        list_shards(data)
    with pytest.raises(SANetDataError, match="no dataset.json"):
        list_shards(tmp_path / "empty")


@pytest.mark.filterwarnings("ignore:The least populated class in y:UserWarning")  # sklearn on 3 episodes
def test_training_refuses_a_fold_that_keeps_one_training_episode(tiny_dataset, tmp_path):
    from kukapick.sanet.train import train_sanet

    data = _copy_with_episodes(tiny_dataset[0], tmp_path / "data", 3)  # 2 folds of 3 episodes: one keeps 1 to train on
    with pytest.raises(ValueError, match=r"data: fold \d of 2 keeps 1 training episode\(s\), too few"):
        train_sanet(data, tmp_path / "run", folds=2)
    assert not (tmp_path / "run").exists()


def test_two_workers_record_the_same_shards_as_one(tiny_dataset, tmp_path):
    root, manifest = tiny_dataset
    config = RecordingConfig(frames_per_episode=16, dqn_fraction=0.0, segment_steps=(12, 16))
    parallel = record_dataset(tmp_path / "parallel", 4, seed=3, config=config, workers=2)
    assert parallel == manifest
    for one, two in zip(list_shards(root), list_shards(tmp_path / "parallel")):
        a, b = load_shard(one), load_shard(two)
        assert all(np.array_equal(a[name], b[name]) for name in a), one.name
    with pytest.raises(ValueError, match="workers must be at least 1"):
        record_dataset(tmp_path / "none", 1, seed=3, config=config, workers=0)
    for episodes in (0, 100_003):  # at the stride, the last episode would be --seed 4's first
        with pytest.raises(ValueError, match=f"episodes must be in 1..100002, got {episodes}"):
            record_dataset(tmp_path / "none", episodes, seed=3, config=config)
    with pytest.raises(ValueError, match="seed must not be negative, got -1"):
        record_dataset(tmp_path / "none", 1, seed=-1, config=config)
    assert not (tmp_path / "none").exists()


def test_episodes_are_reproducible_from_their_seed():
    config = RecordingConfig(frames_per_episode=5, dqn_fraction=0.0)
    first, second = EpisodeRecorder(config), EpisodeRecorder(config)
    a, b = first.record(11), second.record(11)
    first.close(), second.close()
    assert all(np.array_equal(a[name], b[name]) for name in a)


def test_a_distractor_episode_does_not_depend_on_the_episodes_recorded_before_it():
    config = RecordingConfig(frames_per_episode=5, dqn_fraction=0.0, condition="distractor")
    camera = replace(SANET_CAMERA, width=80, height=60)
    used, fresh = EpisodeRecorder(config, camera=camera), EpisodeRecorder(config, camera=camera)
    for seed in range(100, 106):  # each leaves the loose gripper's fingers where its physics put them
        used.record(seed)
    a, b = used.record(30), fresh.record(30)  # without the fingers' reset, 18 of episode 30's RGB values differ
    used.close(), fresh.close()
    assert all(np.array_equal(a[name], b[name]) for name in a)


def test_the_last_episodes_look_alike_is_gone_while_the_next_episodes_objects_settle():
    config = RecordingConfig(frames_per_episode=5, dqn_fraction=0.0, condition="distractor")
    camera = replace(SANET_CAMERA, width=80, height=60)
    used, fresh = EpisodeRecorder(config, camera=camera), EpisodeRecorder(config, camera=camera)
    # Episodes 20 and 21 of --seed 2: the look-alike of 20 lies where the duck of 21 settles (it pushed it 4 mm).
    used.record(episode_seed(2, 20))
    a, b = used.record(episode_seed(2, 21)), fresh.record(episode_seed(2, 21))
    used.close(), fresh.close()
    assert all(np.array_equal(a[name], b[name]) for name in a)


@pytest.mark.parametrize("dqn_fraction", [0.0, 1.0])  # the DQN's episodes step the physics
def test_the_distractor_lies_on_the_furniture_clear_of_the_objects_and_stays_there(dqn_fraction):
    import pybullet as p

    from kukapick.mapping.run_pipeline import SHIPPED_DQN

    config = RecordingConfig(frames_per_episode=5, dqn_fraction=dqn_fraction, condition="distractor")
    recorder = EpisodeRecorder(config, SHIPPED_DQN, camera=replace(SANET_CAMERA, width=80, height=60))
    sim, placed = recorder.env.sim, []
    real_pose = sim.set_body_pose
    sim.set_body_pose = lambda body, position, orientation: (
        placed.append(np.array(position)) if body == recorder._distractor_id else None,
        real_pose(body, position, orientation))
    for seed in (7, 38, 40, 45):  # 38, 40 and 45 met the ball or sank into the tray when placed by its fingers
        recorder.record(seed)
        body, cid = recorder._distractor_id, sim.client_id
        assert np.allclose(sim.body_pose(body)[0], placed[-1], atol=1e-6)  # where the episode began
        proxies = recorder._distractor_shapes
        assert all(sim.body_pose(proxy)[0][2] == 50.0 for _, proxy, _, _ in proxies.shapes)  # out of the scene
        shapes = proxies.follow()  # the body and its visual shapes, which the camera sees
        assert len(shapes) > 1 + 2  # more than the two fingers, the model's own collision shapes

        def gap_m(other):  # true distances between the shapes, negative inside
            return min(point[8] for shape in shapes for point in p.getClosestPoints(shape, other, 1.0, physicsClientId=cid))
        assert 0.0 <= min(gap_m(sim.table_id), gap_m(sim.tray_id)) < 1e-3  # touching the table or tray
        assert all(gap_m(other) >= 0.0 for other in recorder.env.task.body_ids.values())
        proxies.park()
    recorder.close()


def test_the_dqn_drivers_exploration_is_drawn_from_the_episode_seed():
    class Greedy:  # a stand-in for the DQN: always action 3 when greedy
        def __init__(self, exploration_rate: float) -> None:
            self.exploration_rate = exploration_rate

        def predict(self, observation, deterministic):
            assert deterministic  # SB3's own exploration would draw from the global NumPy state
            return np.array(3), None

    def actions(seed: int, exploration_rate: float) -> list[int]:
        rng = np.random.default_rng(seed)
        return [dqn_action(Greedy(exploration_rate), np.zeros(10), rng) for _ in range(300)]

    assert actions(5, 1.0) == actions(5, 1.0)
    assert 10 < sum(action != 3 for action in actions(5, 1.0)) < 50  # a tenth explore, 6/7 of those elsewhere
    assert set(actions(5, 0.0)) == {3}


def test_bad_shards_are_named(tmp_path):
    truncated = tmp_path / "episode_00000.npz"
    truncated.write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(SANetDataError, match="episode_00000.npz: truncated"):
        load_shard(truncated)
    npy = io.BytesIO()
    np.save(npy, np.zeros(3))
    for name, content in (("episode_00010.npz", npy.getvalue()), ("episode_00011.npz", b"rgb,depth\n")):
        (tmp_path / name).write_bytes(content)
        with pytest.raises(SANetDataError, match=f"{name}: truncated or not an NPZ shard \\(no zip archive\\)"):
            load_shard(tmp_path / name)
    with pytest.raises(SANetDataError, match="episode_00012.npz: shard not found"):
        load_shard(tmp_path / "episode_00012.npz")
    missing = tmp_path / "episode_00001.npz"
    np.savez_compressed(missing, rgb=np.zeros((2, 4, 4, 3), np.uint8))
    with pytest.raises(SANetDataError, match=r"episode_00001.npz: missing array"):
        load_shard(missing)
    good = io.BytesIO()
    np.savez_compressed(good, **{name: np.zeros((2, 4, 4, 3), np.uint8) for name in LABEL_FIELDS})
    corrupt = bytearray(good.getvalue())
    corrupt[60:90] = b"\xff" * 30  # inside the first member's compressed bytes: zlib's error, not a zip's
    (tmp_path / "episode_00002.npz").write_bytes(bytes(corrupt))
    with pytest.raises(SANetDataError, match="episode_00002.npz: truncated or not an NPZ shard"):
        load_shard(tmp_path / "episode_00002.npz", LABEL_FIELDS)
    for name, arrays, message in (
            ("episode_00004.npz", zero_shard(2) | {"depth_mm": np.zeros((2, 4, 4), np.float32)},
             r"array 'depth_mm' is float32\(2, 4, 4\), expected uint16\(2, 4, 4\)"),
            # the frame count is the action's: the other arrays are a frame too long
            ("episode_00005.npz", zero_shard(2) | {"action": np.zeros(1, np.int8)},
             r"array 'rgb' is uint8\(2, 4, 4, 3\), expected uint8\(1, 4, 4, 3\)")):
        np.savez_compressed(tmp_path / name, **arrays)
        with pytest.raises(SANetDataError, match=f"{name}: {message}"):
            load_shard(tmp_path / name)
    load_shard(tmp_path / "episode_00004.npz", ["rgb", "action"])  # the fields asked for are checked, and these are fine
    scalar = tmp_path / "episode_00003.npz"
    np.savez_compressed(scalar, **{name: np.int8(0) for name in SHARD_FIELDS})
    with pytest.raises(SANetDataError, match="episode_00003.npz: array 'action' is a scalar"):
        load_shard(scalar)


def test_training_refuses_fewer_episodes_than_folds_and_one_to_validate_on(tiny_dataset, tmp_path):
    from kukapick.sanet.train import train_sanet

    with pytest.raises(ValueError, match=r"4 episode\(s\) with usable samples, too few for 4 folds \(at least 5\)"):
        train_sanet(tiny_dataset[0], tmp_path / "run", folds=4)
    assert not (tmp_path / "run").exists()


def test_training_on_episodes_without_a_sample_asks_for_longer_ones(tmp_path):
    from kukapick.sanet.train import train_sanet

    data = tmp_path / "data"  # a new action every step: no frame triple lies inside one action
    record_dataset(data, 3, seed=0, config=RecordingConfig(frames_per_episode=5, segment_steps=(1, 1), dqn_fraction=0.0),
                   camera=SANET_CAMERA.resized(80, 60))
    with pytest.raises(ValueError, match=r"0 episode\(s\) with usable samples, .*record longer episodes \(`--frames`\)"):
        train_sanet(data, tmp_path / "run", folds=2)


def test_training_lowers_the_loss_and_the_model_round_trips(tiny_dataset, tmp_path):
    from kukapick.sanet.train import (APPROACH_AXIS_WEIGHT, forward_training_loss, load_model, predict_stream,
                                      sanet_loss, save_checkpoint, training_step)

    root, _ = tiny_dataset
    shards = list_shards(root)
    samples = index_samples(shards)
    torch.manual_seed(0)
    model = SANet(SANetConfig(**TINY))
    stream = ShardStream(shards, samples[:16], 16, camera=dataset_camera(root), shuffle=False, **TINY)
    *inputs, labels, targets = next(iter(stream))
    assert torch.allclose(targets[:, 3:6].norm(dim=1), torch.ones(16))   # the approach axis is a unit vector
    assert torch.allclose(targets[:, 6:] - targets[:, :3], torch.tensor(dataset_camera(root).eye_m, dtype=torch.float32),
                          atol=1e-5)                                     # the TCP in world metres
    mean, std = targets[:, :3].mean(0), targets[:, :3].std(0) + 1e-6
    optimiser = torch.optim.Adam(model.parameters(), lr=3e-3)
    settings = PRESETS["quick"]  # training's own step: its loss (with the preset's weights), backward, Adam
    losses = [training_step(forward_training_loss, model, optimiser, (*inputs, labels, targets), mean, std, settings,
                            None).item() for _ in range(15)]
    assert losses[-1] < 0.5 * losses[0]
    outputs = model(*inputs)  # the approach axis's MSE enters the loss times its weight
    axis_mse = torch.nn.functional.mse_loss(outputs["approach_axis"], targets[:, 3:6])
    assert (sanet_loss(outputs, labels, targets, mean, std) - sanet_loss(outputs, labels, targets, mean, std, 0.0)
            ).item() == pytest.approx(APPROACH_AXIS_WEIGHT * axis_mse.item(), rel=1e-4)
    save_checkpoint(tmp_path / "model.pt", model, {"relative_mean": mean, "relative_std": std})
    loaded, checkpoint = load_model(tmp_path / "model.pt")
    model.eval()
    assert loaded.config == model.config and torch.equal(checkpoint["relative_std"], std)
    with torch.no_grad():
        assert torch.allclose(loaded(*inputs)["action"], model(*inputs)["action"])
    predicted, truth = predict_stream(loaded, stream, "cpu")
    assert predicted.shape == truth.shape == (16, 5)
    # a checkpoint from before the vote branch (no "point_votes" in its config) loads without it
    older = SANet(SANetConfig(**TINY, point_votes=False))
    save_checkpoint(tmp_path / "older.pt", older, {})
    saved = torch.load(tmp_path / "older.pt", weights_only=True)
    del saved["config"]["point_votes"]
    torch.save(saved, tmp_path / "older.pt")
    assert not load_model(tmp_path / "older.pt")[0].config.point_votes
    # nor one from before the vote branch saw the heading (no "vote_heading")
    save_checkpoint(tmp_path / "older.pt", SANet(SANetConfig(**TINY, vote_heading=False)), {})
    saved = torch.load(tmp_path / "older.pt", weights_only=True)
    del saved["config"]["vote_heading"]
    torch.save(saved, tmp_path / "older.pt")
    loaded_config = load_model(tmp_path / "older.pt")[0].config
    assert loaded_config.point_votes and not loaded_config.vote_heading
    # and one saved while the dense vote loss existed (its training-only switch in the config) loads
    save_checkpoint(tmp_path / "older.pt", SANet(SANetConfig(**TINY)), {})
    saved = torch.load(tmp_path / "older.pt", weights_only=True)
    saved["config"]["dense_votes"] = True
    torch.save(saved, tmp_path / "older.pt")
    assert load_model(tmp_path / "older.pt")[0].config == SANetConfig(**TINY)
    # and one from before the vote logits started at sharpness 20 says it started at 4
    saved = torch.load(tmp_path / "older.pt", weights_only=True)
    del saved["config"]["vote_sharpness"]
    torch.save(saved, tmp_path / "older.pt")
    assert load_model(tmp_path / "older.pt")[0].config.vote_sharpness == 4.0
    assert SANet(SANetConfig(**TINY, vote_sharpness=7.0)).point_votes.sharpness.tolist() == [7.0] * 3
    # and one from before the vote branch's width and dilations were settings loads with its 32
    # channels and two dilated convolutions
    save_checkpoint(tmp_path / "narrow.pt", SANet(SANetConfig(**TINY, vote_channels=32, vote_dilations=(2, 4))), {})
    saved = torch.load(tmp_path / "narrow.pt", weights_only=True)
    del saved["config"]["vote_channels"], saved["config"]["vote_dilations"]
    torch.save(saved, tmp_path / "narrow.pt")
    narrow = load_model(tmp_path / "narrow.pt")[0]
    assert (narrow.config.vote_channels, narrow.config.vote_dilations) == (32, (2, 4))
    assert [layer[0].dilation for layer in narrow.point_votes.features[1:-1]] == [(2, 2), (4, 4)]
    assert narrow.point_votes.features[0][0].out_channels == 32
    current = SANet(SANetConfig(**TINY)).point_votes
    assert [layer[0].dilation[0] for layer in current.features[1:-1]] == [2, 4, 8]
    assert SANet(SANetConfig(**TINY, vote_channels=64)).point_votes.features[0][0].out_channels == 64
    (tmp_path / "bad.pt").write_bytes(b"nonsense")
    with pytest.raises(ValueError, match="bad.pt is not an SA-Net checkpoint"):
        load_model(tmp_path / "bad.pt")


def test_a_fold_s_vote_sharpness_is_calibrated_on_its_validation_slice_not_its_test_fold(tiny_dataset, tmp_path,
                                                                                        monkeypatch):
    import kukapick.sanet.train as train_module

    root, _ = tiny_dataset
    shards = list_shards(root)
    samples = index_samples(shards)
    validation, test = (list(ShardStream(shards, part, 8, camera=dataset_camera(root), shuffle=False, **TINY))
                        for part in (samples[:8], samples[8:16]))
    torch.manual_seed(0)
    train_module.save_checkpoint(tmp_path / "model.pt", SANet(SANetConfig(**TINY)), {})
    calibrated_on = []
    calibrate = train_module.calibrate_vote_sharpness
    monkeypatch.setattr(train_module, "calibrate_vote_sharpness",
                        lambda model, batches, device: calibrated_on.append(batches) or calibrate(model, batches, device))
    train_module.score_fold(tmp_path, validation, test, "cpu")
    assert len(calibrated_on) == 1 and calibrated_on[0] is validation


def test_fold_splits_keep_each_episode_in_one_part_and_test_it_once():
    from kukapick.sanet.train import fold_splits

    rng = np.random.default_rng(0)
    samples = [Sample(episode, (0, 2, 4), (0, 0, 0, 0, int(rng.integers(7))), (0.0,) * 3, (0.0,) * 3, (0.0,) * 3)
               for episode in range(15) for _ in range(4)]
    episode_of = np.array([sample.shard for sample in samples])
    tested = []
    for fit, validation, test in fold_splits(samples, 3, seed=0, validation_fraction=0.2):
        assert len(fit) and len(validation) and len(test)
        assert sorted(np.concatenate([fit, validation, test])) == list(range(len(samples)))  # every row, once
        parts = [set(episode_of[rows]) for rows in (fit, validation, test)]
        assert not (parts[0] & parts[1] or parts[0] & parts[2] or parts[1] & parts[2])
        tested += sorted(parts[2])
    assert sorted(tested) == list(range(15))  # each episode held out by exactly one fold


def test_the_vote_sharpness_chosen_on_validation_scores_best_there(tiny_dataset):
    from kukapick.sanet.train import SHARPNESS_CANDIDATES, calibrate_vote_sharpness, predict_stream

    root, _ = tiny_dataset
    shards = list_shards(root)
    stream = ShardStream(shards, index_samples(shards)[:24], 8, camera=dataset_camera(root), shuffle=False, **TINY)
    torch.manual_seed(0)
    model = SANet(SANetConfig(**TINY, vote_sharpness=5.0)).eval()
    validation = []
    with torch.no_grad():
        for head in model.state_heads.values():  # residuals that favour low cells: a sharper vote overrules them
            head.weight.zero_()
            head.bias.copy_(torch.arange(len(head.bias), 0, -1) * 10.0)
        model.point_votes.sharpness.fill_(16.0)
        for *inputs, labels, targets in stream:  # the untrained net is right nowhere: label its cells at 16
            outputs = model(*inputs)
            labels = labels.clone()
            labels[:, :3] = torch.stack([outputs[name].argmax(1) for name in ("x", "y", "z")], 1)
            validation.append((*inputs, labels, targets))
    candidates = [5.0, *SHARPNESS_CANDIDATES]
    scored = []
    for sharpness in candidates:  # each candidate through the whole network
        with torch.no_grad():
            model.point_votes.sharpness.fill_(sharpness)
        predicted, truth = predict_stream(model, validation, "cpu")
        scored.append((predicted[:, :3] == truth[:, :3]).mean(0))
    assert len({tuple(row) for row in scored}) > 2  # the candidates differ here, so the choice is tested
    with torch.no_grad():
        model.point_votes.sharpness.fill_(5.0)
    choice = calibrate_vote_sharpness(model, validation, "cpu")
    assert choice["trained_sharpness"] == [5.0] * 3 and choice["candidates"] == list(SHARPNESS_CANDIDATES)
    for axis, name in enumerate(("x", "y", "z")):
        assert choice["validation_accuracy"][name] == pytest.approx([row[axis] for row in scored])
        assert choice["sharpness"][axis] == candidates[int(np.argmax([row[axis] for row in scored]))]
    assert model.point_votes.sharpness.tolist() == choice["sharpness"]


def test_the_input_cache_matches_the_shard_stream_and_is_reused(tiny_dataset):
    root, _ = tiny_dataset
    shards = list_shards(root)
    samples = index_samples(shards)
    cache = InputCache.build(root, shards, samples, TINY["frame_hw"], TINY["crop_hw"], progress=False)
    meta = cache.folder / "meta.json"
    built_ns = meta.stat().st_mtime_ns
    reused = InputCache.build(root, shards, samples, **TINY, progress=False)
    assert reused.folder == cache.folder and cache.built and not reused.built
    assert meta.stat().st_mtime_ns == built_ns                      # same samples: reused, not rebuilt
    assert reused.size_bytes() == sum(path.stat().st_size for path in cache.folder.iterdir()) > cache.frames.nbytes
    assert reused.meta["samples"] == len(samples) and reused.meta["build_seconds"] > 0 and reused.meta["cpu"]
    rows = np.arange(0, len(samples), 2)
    for use_depth in (True, False):
        direct = next(iter(ShardStream(shards, [samples[i] for i in rows], 64, camera=dataset_camera(root),
                                       shuffle=False, use_depth=use_depth, **TINY)))
        cached = next(iter(CachedStream(cache, rows, 64, use_depth, shuffle=False)))
        for expected, got in zip(direct, cached):
            assert expected.shape == got.shape
            assert torch.allclose(expected.float(), got.float(), atol=2e-3)   # float16 in the cache
    dim = next(iter(CachedStream(cache, rows, 64, shuffle=True, brightness_range=(0.5, 0.5))))
    bright = next(iter(CachedStream(cache, rows, 64, shuffle=True)))
    assert torch.allclose(dim[0][:, :3], bright[0][:, :3] * 0.5) and torch.equal(dim[0][:, 3:], bright[0][:, 3:])
    # training's stream leaves out a shorter last batch, unless it is the only one
    sizes = [len(batch[4]) for batch in CachedStream(cache, rows[:7], 3, drop_last=True)]
    assert sizes == [3, 3] and len(CachedStream(cache, rows[:7], 3, drop_last=True)) == 2
    assert [len(batch[4]) for batch in CachedStream(cache, rows[:7], 3)] == [3, 3, 1]
    assert [len(batch[4]) for batch in CachedStream(cache, rows[:2], 3, drop_last=True)] == [2]
    fewer = InputCache.build(root, shards, samples[:-1], **TINY, progress=False)
    assert len(fewer) == len(samples) - 1 and meta.stat().st_mtime_ns != built_ns    # samples changed: rebuilt


def test_the_input_cache_tells_other_frame_triples_and_whole_frames_apart(tiny_dataset, tmp_path):
    data = _copy_dataset(tiny_dataset[0], tmp_path / "data")
    shards = list_shards(data)
    samples, regapped = index_samples(shards, 0), index_samples(shards, 1)
    assert len(samples) == len(regapped) and samples != regapped  # as many triples, other gaps
    boxed = InputCache.build(data, shards, samples, **TINY, progress=False)
    key = json.loads((boxed.folder / "meta.json").read_text())["key"]
    again = InputCache.build(data, shards, regapped, **TINY, progress=False)
    assert json.loads((again.folder / "meta.json").read_text())["key"] != key  # rebuilt for the other triples
    rows = np.arange(len(regapped))
    for detection, cache in ((True, again), (False, InputCache.build(data, shards, regapped, **TINY, detection=False,
                                                                    progress=False))):
        direct = next(iter(ShardStream(shards, regapped, 64, camera=dataset_camera(data), detection=detection,
                                       shuffle=False, **TINY)))
        cached = next(iter(CachedStream(cache, rows, 64, shuffle=False)))
        assert all(torch.allclose(expected.float(), got.float(), atol=2e-3) for expected, got in zip(direct, cached))
    assert cache.folder != again.folder  # whole frames are not the masked ones


def test_the_input_cache_is_rebuilt_for_a_folder_recorded_again_in_another_condition(tiny_dataset, tmp_path):
    data = _copy_dataset(tiny_dataset[0], tmp_path / "data")
    shards = list_shards(data)
    samples = index_samples(shards)[:4]
    first = InputCache.build(data, shards, samples, **TINY, progress=False)
    key = json.loads((first.folder / "meta.json").read_text())["key"]
    manifest = json.loads((data / "dataset.json").read_text())
    manifest["settings"]["config"]["condition"] = "dim"   # the same labels and boxes, other frames
    (data / "dataset.json").write_text(json.dumps(manifest))
    again = InputCache.build(data, shards, samples, **TINY, progress=False)
    assert json.loads((again.folder / "meta.json").read_text())["key"] != key


def test_the_input_cache_is_rebuilt_for_other_labels_shards_or_phase_one(tiny_dataset, tmp_path, monkeypatch):
    from dataclasses import replace

    from kukapick.sanet import inputs

    data = _copy_dataset(tiny_dataset[0], tmp_path / "data")
    shards = list_shards(data)
    samples = index_samples(shards)[:4]
    keys = set()

    def key(samples: list) -> str:
        cache = InputCache.build(data, shards, samples, **TINY, progress=False)
        keys.add(json.loads((cache.folder / "meta.json").read_text())["key"])
        return len(keys)

    assert key(samples) == 1 and key(samples) == 1
    assert key([replace(samples[0], labels=(0, 0, 0, 0, 0)), *samples[1:]]) == 2     # the same frames, other labels
    arrays = load_shard(shards[0])
    arrays["rgb"][0] = 0  # the same names and labels, another recording's frames
    write_shard(shards[0], arrays)
    assert key(samples) == 3
    monkeypatch.setattr(inputs, "CROP_MIN_PX", 12.0)
    assert key(samples) == 4
    monkeypatch.setattr(inputs, "INPUTS_VERSION", inputs.INPUTS_VERSION + 1)
    assert key(samples) == 5


def test_a_bad_dqn_fails_before_any_worker_starts_or_anything_is_written(tmp_path):
    config = RecordingConfig(frames_per_episode=5, dqn_fraction=0.5)
    with pytest.raises(FileNotFoundError, match="model not found: .*missing.zip"):  # a pool would respawn its workers forever
        record_dataset(tmp_path / "data", 2, seed=0, config=config, dqn_model_path=tmp_path / "missing.zip", workers=2)
    assert not (tmp_path / "data").exists()


def test_a_dataset_driven_by_one_dqn_is_not_resumed_with_another(tmp_path):
    import zipfile

    ours = Path(__file__).resolve().parents[1] / "models" / "dqn_default.zip"
    other = tmp_path / "other.zip"
    shutil.copy(ours, other)
    with zipfile.ZipFile(other, "a") as archive:  # the same policy, another file: SB3 ignores the extra member
        archive.writestr("note.txt", "a retrained driver")
    config = RecordingConfig(frames_per_episode=5, dqn_fraction=1.0)
    camera = replace(SANET_CAMERA, width=80, height=60)
    manifest = record_dataset(tmp_path / "data", 1, seed=0, config=config, dqn_model_path=ours, camera=camera)
    assert manifest["settings"]["dqn_sha256"] == hashlib.sha256(ours.read_bytes()).hexdigest()
    with pytest.raises(FileExistsError, match="other settings .*dqn_sha256: "):
        record_dataset(tmp_path / "data", 2, seed=0, config=config, dqn_model_path=other, camera=camera)


@pytest.mark.parametrize(("box", "side"), [([18.6, 5.0, 20.0, 15.0], 0),   # 1 px wide: its left half is empty
                                          ([17.6, 5.0, 24.0, 15.0], 1),   # its right half lies outside the frame
                                          ([-6.0, 5.0, 1.6, 15.0], 0)])   # its left half lies outside the frame
def test_the_occluder_leaves_a_half_with_no_pixels_in_the_frame_alone(box, side):
    rgb, depth_m = np.zeros((20, 20, 3), np.uint8), np.ones((20, 20), np.float32)
    occlude_gripper(rgb, depth_m, np.zeros((20, 20), bool), np.array(box), side=side)
    assert not rgb.any() and (depth_m == 1).all()


def test_occlusion_augmentation_reproduces_the_occlusion_test_sets_frames(tiny_dataset, tmp_path):
    config = RecordingConfig(frames_per_episode=8, dqn_fraction=0.0, segment_steps=(12, 16))
    seed = 11
    recorded = {}
    for condition in ("normal", "occlusion"):
        recorder = EpisodeRecorder(replace(config, condition=condition))
        recorded[condition] = recorder.record(seed)
        recorder.close()
    side = int(np.random.default_rng(seed).integers(4))  # the episode's first draw: the occluder's side
    frames = (2, 4, 6)
    rgb, depth_mm = occluded_frames(recorded["normal"], frames, side)
    assert np.array_equal(rgb, recorded["occlusion"]["rgb"][list(frames)])
    assert np.abs(depth_mm.astype(int) - recorded["occlusion"]["depth_mm"][list(frames)]).max() <= 1  # mm rounding
    assert not np.array_equal(rgb, recorded["normal"]["rgb"][list(frames)])
    # the occluded cache holds the same samples half-hidden; the stream takes each from it at the given rate
    root, _ = tiny_dataset
    shards = list_shards(root)
    samples = index_samples(shards)
    plain = InputCache.build(root, shards, samples, **TINY, progress=False)
    hidden = InputCache.build(root, shards, samples, **TINY, progress=False, occluded=True)
    assert hidden.folder != plain.folder and len(hidden) == len(plain)
    rows = np.arange(len(samples))
    always = next(iter(CachedStream(plain, rows, 8, shuffle=False, occluded=hidden, occlusion_fraction=1.0)))
    never = next(iter(CachedStream(plain, rows, 8, shuffle=False, occluded=hidden, occlusion_fraction=0.0)))
    assert torch.equal(always[1], torch.from_numpy(hidden.crops[:8].astype(np.float32)))
    assert torch.equal(never[1], torch.from_numpy(plain.crops[:8].astype(np.float32)))
    assert torch.equal(always[4], never[4]) and torch.equal(always[5], never[5])  # the labels stay
    mixed = next(iter(CachedStream(plain, rows, len(rows), shuffle=False, occluded=hidden, occlusion_fraction=0.5)))
    source = {name: [torch.equal(mixed[1][row], torch.from_numpy(cache.crops[row].astype(np.float32))) for row in rows]
              for name, cache in (("hidden", hidden), ("plain", plain))}
    assert all(a != b for a, b in zip(source["hidden"], source["plain"])) and any(source["hidden"]) and any(source["plain"])


def test_an_input_cache_is_built_under_a_lock_and_clears_a_killed_builds_folder(tiny_dataset, tmp_path, monkeypatch):
    import threading

    from filelock import FileLock, Timeout

    data = _copy_dataset(tiny_dataset[0], tmp_path / "data")
    shards = list_shards(data)
    held = []
    write = InputCache._write.__func__

    def write_and_try_the_lock(cls, partial, *args):
        def another_command():  # its own lock object on the same file, as another process would have
            try:
                FileLock(partial.parent / f"{partial.name.split('.partial.')[0]}.lock").acquire(timeout=0)
                held.append(False)
            except Timeout:
                held.append(True)
        thread = threading.Thread(target=another_command)
        thread.start(), thread.join()
        write(cls, partial, *args)

    monkeypatch.setattr(InputCache, "_write", classmethod(write_and_try_the_lock))
    (height, width), (crop_height, crop_width) = TINY["frame_hw"], TINY["crop_hw"]
    killed = data / ".sanet_cache" / f"{height}x{width}_{crop_height}x{crop_width}_box.partial.x1"
    killed.mkdir(parents=True)  # what a build killed with SIGKILL leaves behind
    cache = InputCache.build(data, shards, index_samples(shards)[:2], **TINY, progress=False)
    assert held == [True] and not killed.exists() and cache.folder.name == killed.name.split(".partial.")[0]


def test_a_failed_cache_build_leaves_no_partial_folder(tiny_dataset, tmp_path):
    root, _ = tiny_dataset
    shards = list_shards(root)
    bad = tmp_path / shards[0].name
    bad.write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(SANetDataError, match=f"{bad.name}: truncated"):
        InputCache.build(root, [bad, *shards[1:]], index_samples(shards), **TINY, detection=False, progress=False)
    assert not list((root / ".sanet_cache").glob("*.partial.*"))


def test_only_scored_folds_models_are_scored_in_fold_order(tmp_path):
    from kukapick.sanet.evaluate import fold_model_paths

    for fold, scored in ((0, True), (2, True), (10, True), (11, False)):  # fold 11 still training
        (tmp_path / f"fold_{fold}").mkdir()
        (tmp_path / f"fold_{fold}" / "model.pt").write_bytes(b"")
        if scored:
            (tmp_path / f"fold_{fold}" / "test_predictions.npz").write_bytes(b"")
    assert fold_model_paths(tmp_path) == [tmp_path / f"fold_{fold}" / "model.pt" for fold in (0, 2, 10)]
    with pytest.raises(FileNotFoundError, match="no fold_.*test_predictions.npz; is the run trained"):
        fold_model_paths(tmp_path / "fold_11")


def test_the_threads_options_take_only_a_positive_count(capsys):
    from kukapick.cli import main

    for command in (["train", "--data", "d", "--out", "o"], ["calibrate", "--run", "r"]):
        with pytest.raises(SystemExit) as exit_info:
            main(["sanet", *command, "--threads", "0"])
        assert exit_info.value.code == 2 and "--threads: must be a positive integer, got 0" in capsys.readouterr().err


def test_a_resumed_run_adds_the_earlier_commands_time():
    from kukapick.sanet.train import _commands_timed

    assert _commands_timed(None, 0, 5, 60.0, 12.0) == {"wall_seconds": 60.0, "commands": [
        {"folds_trained": 5, "wall_seconds": 60.0, "cache_build_seconds": 12.0}]}
    two_folds = {"folds_run": 2, "wall_seconds": 100.0}  # a report from before reports listed their commands
    resumed = _commands_timed(two_folds, 2, 3, 150.0, 0.0)
    assert resumed == {"wall_seconds": 250.0, "commands": [{"folds_trained": 2, "wall_seconds": 100.0},
                                                           {"folds_trained": 3, "wall_seconds": 150.0, "cache_build_seconds": 0.0}]}
    assert _commands_timed(resumed, 5, 0, 9.0, 0.0) == resumed  # run again when finished: the same time
    killed = _commands_timed(two_folds, 3, 2, 80.0, 5.0)  # a third fold finished by a command killed before its report
    assert killed == {"wall_seconds": 80.0, "commands": [{"folds_trained": 2, "wall_seconds": 80.0, "cache_build_seconds": 5.0}],
                      "untimed_folds": 3}
    assert _commands_timed(killed, 5, 0, 9.0, 0.0) == killed   # run again when finished: its untimed folds stay untimed


def test_the_centroid_tracker_refuses_shards_that_never_show_the_gripper(tmp_path, monkeypatch):
    from kukapick.sanet import centroid

    blank = {"rgb": np.zeros((6, 24, 32, 3), np.uint8), "depth_mm": np.full((6, 24, 32), 1500, np.uint16),
             "tcp_m": np.zeros((6, 3)), "gripper_mask": np.zeros((6, 24, 32), bool)}
    monkeypatch.setattr(centroid, "load_shard", lambda path: blank)
    with pytest.raises(SANetDataError, match=f"calibration shard\\(s\\) from {tmp_path} shows 20 px of the gripper"):
        centroid.CentroidTracker.calibrate([tmp_path / "episode_000000.npz"])


def test_the_centroid_tracker_follows_the_moving_gripper_not_the_grey_scenery(tiny_dataset):
    from kukapick.sanet.centroid import CentroidTracker

    root, _ = tiny_dataset
    shards = list_shards(root)
    tracker = CentroidTracker.calibrate(shards, dataset_camera(root))
    # Colour alone, as before: every pixel counts as in front of the scene.
    colour_only = replace(tracker, background_depth_mm=np.full_like(tracker.background_depth_mm, np.inf))

    def mean_tcp_error_m(chosen):
        errors = []
        for path in shards:
            arrays = load_shard(path)
            for rgb, depth_mm, tcp_m in zip(arrays["rgb"], arrays["depth_mm"], arrays["tcp_m"]):
                centre, _ = chosen.centroid_m(rgb, depth_mm)
                if centre is not None:
                    errors.append(np.linalg.norm(centre + chosen.tcp_offset_m - tcp_m))
        return np.mean(errors)
    assert mean_tcp_error_m(tracker) < 0.5 * mean_tcp_error_m(colour_only)
    with pytest.raises(SANetDataError, match="frames of 32 x 24 px, the tracker was calibrated on 320 x 240"):
        tracker.points_m(np.zeros((24, 32, 3), np.uint8), np.zeros((24, 32), np.uint16))


def test_sanet_baseline_scores_the_centroid_alone_on_each_set(tiny_dataset, tiny_test_set, tmp_path, capsys, monkeypatch):
    from kukapick.cli import main

    root, _ = tiny_dataset
    assert main(["sanet", "baseline", "--data", str(root), "--test-data", str(tiny_test_set), "--json",
                 str(tmp_path / "baseline.json")]) == 0
    assert "calibrated on " + str(root) + "'s first 4 episodes" in (printed := capsys.readouterr().out)
    assert "centroid, test_normal (" in printed
    written = json.loads((tmp_path / "baseline.json").read_text())
    assert written["calibration"] == {"data": str(root), "episodes": 4, "recording": dataset_settings(root)}  # of 30
    assert written["seed"] == 0
    scored = written["robustness"]["test_normal"]
    assert scored["samples"] == len(index_samples(list_shards(tiny_test_set), 0)) and set(scored["centroid"]) == set(HEAD_NAMES)
    other = tmp_path / "elsewhere" / "test_normal"  # the same folder name as the first set
    other.mkdir(parents=True)
    assert main(["sanet", "baseline", "--data", str(root), "--test-data", str(tiny_test_set), str(other)]) == 2
    assert f"test sets share a folder name (test_normal: {tiny_test_set}, {other})" in capsys.readouterr().err
    assert main(["sanet", "baseline", "--data", str(root), "--test-data", str(root)]) == 2  # its own episodes
    assert (f"{root} (--seed 3) holds 4 of the episodes of {root} (--seed 3): episode seed(s) 300009-300012"
            in capsys.readouterr().err)
    # Another seed's episodes meet these once a set holds more episodes than the stride (here 3: 9-12 and 12-13)
    monkeypatch.setattr("kukapick.sanet.recording.EPISODE_SEED_STRIDE", 3)
    assert main(["sanet", "baseline", "--data", str(root), "--test-data", str(tiny_test_set)]) == 2
    assert f"{tiny_test_set} (--seed 4) holds 1 of the episodes of {root} (--seed 3): episode seed(s) 12, driven" in capsys.readouterr().err


def test_sanet_baseline_merge_adds_sets_to_the_scores_of_the_same_calibration(tiny_dataset, tiny_test_set, tmp_path, capsys):
    from kukapick.cli import main

    root, _ = tiny_dataset
    path = tmp_path / "baseline.json"
    assert main(["sanet", "baseline", "--data", str(root), "--test-data", str(tiny_test_set), "--json", str(path)]) == 0
    first = json.loads(path.read_text())
    renamed = tmp_path / "test_dim"  # the same frames under another set's name
    shutil.copytree(tiny_test_set, renamed)
    assert main(["sanet", "baseline", "--data", str(root), "--test-data", str(renamed), "--json", str(path), "--merge"]) == 0
    merged = json.loads(path.read_text())
    assert merged["robustness"]["test_normal"] == first["robustness"]["test_normal"]
    assert merged["robustness"]["test_dim"]["centroid"] == first["robustness"]["test_normal"]["centroid"]
    capsys.readouterr()
    assert main(["sanet", "baseline", "--data", str(root), "--test-data", str(renamed), "--json", str(path), "--merge",
                 "--seed", "1"]) == 2
    assert f"{path} holds a baseline calibrated otherwise (--seed 0 against 1)" in capsys.readouterr().err
    assert json.loads(path.read_text()) == merged  # refused before scoring: nothing written
    assert main(["sanet", "baseline", "--data", str(root), "--test-data", str(renamed), "--merge"]) == 2
    assert "--merge adds to the --json file of an earlier sanet baseline" in capsys.readouterr().err


def test_a_confusion_row_without_samples_is_nan_not_zeros():
    from kukapick.sanet.evaluate import row_normalised_confusion

    matrix = row_normalised_confusion(np.array([0, 0, 1]), np.array([0, 1, 1]), [0, 1, 2])
    assert np.allclose(matrix[:2], [[0.5, 0.5, 0.0], [0.0, 1.0, 0.0]]) and np.isnan(matrix[2]).all()


def test_settings_changes_name_each_differing_setting_nested_keys_dotted():
    saved = {"seed": 0, "train": {"lr": 0.008, "batch_size": 32}, "precision": "bf16"}
    wanted = {"seed": 0, "train": {"lr": 0.001, "batch_size": 32}, "precision": "fp32", "folds": 5}
    assert settings_changes(saved, wanted) == ["folds: None -> 5", "precision: 'bf16' -> 'fp32'", "train.lr: 0.008 -> 0.001"]
    assert settings_changes(saved, saved) == []


def test_the_observer_feeds_a_no_detection_model_whole_frames(tiny_dataset, tmp_path, monkeypatch):
    from kukapick.sanet import observer as observer_module
    from kukapick.sanet.train import save_checkpoint

    arrays = load_shard(list_shards(tiny_dataset[0])[0])
    for ablation, detection in (("no_detection", False), ("none", True)):
        save_checkpoint(tmp_path / f"{ablation}.pt", SANet(SANetConfig.for_ablation(ablation, **TINY)), {})
        observer = observer_module.SANetObserver(tmp_path / f"{ablation}.pt", gap=2)
        calls = []
        monkeypatch.setattr(observer_module, "make_inputs",
                            lambda *args, **kwargs: calls.append(args) or make_inputs(*args, **kwargs))
        observer.estimate(arrays["rgb"], arrays["depth_mm"], arrays["gripper_box_xyxy"], step=6)
        assert calls[0][-1] is detection  # phase I's crop and mask, as the model was trained
        assert calls[0][2] == (2, 4, 6) and np.array_equal(calls[0][3], arrays["gripper_box_xyxy"][6])  # frame t's box


def test_cross_validation_run_eval_and_observer(tiny_dataset, tiny_test_set, tmp_path, capsys):
    from kukapick.cli import main
    from kukapick.sanet.evaluate import held_out_arrays, hidden_gripper_errors, robustness as score_test_sets, state_errors
    from kukapick.sanet.observer import SANetObserver

    root, _ = tiny_dataset
    run = tmp_path / "run"
    train_args = ["--folds", "2", "--max-epochs", "1", "--precision", "bf16", "--occlusion-fraction", "0.5", "--lr", "0.002",
                  "--no-compile", "--frame-size", "80x60"]
    assert main(["sanet", "train", "--data", str(root), "--out", str(run), *train_args]) == 0
    report = json.loads((run / "report.json").read_text())
    assert report["settings"]["precision"] == "bf16" and report["settings"]["train"]["occlusion_fraction"] == 0.5
    assert report["settings"]["train"]["frame_hw"] == [60, 80]  # --frame-size is width x height
    assert tuple(torch.load(run / "fold_0" / "model.pt", weights_only=True)["config"]["frame_hw"]) == (60, 80)
    assert report["settings"]["train"]["lr"] == 0.002 and report["compiled_step"] is False
    assert report["kept_freed_memory"] is sys.platform.startswith("linux")  # glibc keeps the steps' freed memory
    assert report["cpu"] == cpu_model() and report["fold_seeds"] == [0, 1]  # the CPU of the times; the folds' seeds
    cache = report["input_cache"]  # the plain and the occluded cache (--occlusion-fraction 0.5)
    assert cache["samples"] == report["samples"] and len(cache["folders"]) == 2 and cache["folders"][1].endswith("_occluded")
    assert cache["bytes"] == sum(path.stat().st_size for name in cache["folders"]
                                 for path in (root / ".sanet_cache" / name).iterdir())
    assert cache["build_seconds"] > 0 and cache["cpu"] == cpu_model()
    # a resumed run's fold starts from the draw an uninterrupted run gave it, and trains to the same weights
    assert not (run / "command_running.json").exists() and "untimed_commands" not in report  # it ran to its end
    resumed = tmp_path / "resumed"
    shutil.copytree(run, resumed, ignore=shutil.ignore_patterns("fold_1", "report.json"))
    (resumed / "command_running.json").write_text(json.dumps({"stopped_before": 0}))  # what a kill leaves
    assert main(["sanet", "train", "--data", str(root), "--out", str(resumed), *train_args]) == 0
    resumed_report = json.loads((resumed / "report.json").read_text())  # fold 1 came with no report: untimed
    assert resumed_report["untimed_folds"] == 1 and [command["folds_trained"] for command in resumed_report["commands"]] == [1]
    assert resumed_report["untimed_commands"] == 1 and not (resumed / "command_running.json").exists()
    assert resumed_report["commands"][-1]["cache_build_seconds"] == 0  # the first command built the cache
    weights = [torch.load(folder / "fold_1" / "model.pt", weights_only=True)["state_dict"] for folder in (run, resumed)]
    assert all(torch.equal(weights[0][name], weights[1][name]) for name in weights[0])
    # a finished fold of another split (the dataset grew since) is not mixed into the report
    result_path = resumed / "fold_0" / "result.json"
    result_path.write_text(json.dumps(json.loads(result_path.read_text()) | {"train_samples": 1}))
    (resumed / "report.json").unlink()
    assert main(["sanet", "train", "--data", str(root), "--out", str(resumed), *train_args]) == 2
    assert "fold_0/result.json was trained on another split" in capsys.readouterr().err
    # a fold's checkpoint cut short (the disk filled, say) is named, not a PytorchStreamReader traceback
    truncated = tmp_path / "truncated"
    shutil.copytree(run, truncated, ignore=shutil.ignore_patterns("report.json", "result.json", "model.pt"))
    checkpoint = truncated / "fold_0" / "checkpoint.pt"
    checkpoint.write_bytes((run / "fold_0" / "model.pt").read_bytes()[:1000])
    assert main(["sanet", "train", "--data", str(root), "--out", str(truncated), *train_args]) == 2
    assert f"{checkpoint} is not an SA-Net fold checkpoint; delete it to train the fold afresh (" in capsys.readouterr().err
    assert report["folds_run"] == 2 and set(report["mean_accuracy_percent"]) == {"x", "y", "z", "theta", "action"}
    # the finished run trained again with --only-folds 1 keeps its second fold, and both folds' time
    assert main(["sanet", "train", "--data", str(root), "--out", str(run), *train_args, "--only-folds", "1"]) == 0
    again = json.loads((run / "report.json").read_text())
    assert again["folds_run"] == 2 and again["commands"] == report["commands"] and "untimed_folds" not in again
    # each fold's vote sharpness was chosen on its validation slice and saved with the weights
    calibration = json.loads((run / "fold_0" / "result.json").read_text())["vote_calibration"]
    saved = torch.load(run / "fold_0" / "model.pt", weights_only=True)
    assert saved["vote_calibration"] == calibration and report["vote_sharpness_per_fold"][0] == calibration["sharpness"]
    assert saved["state_dict"]["point_votes.sharpness"].tolist() == calibration["sharpness"]
    assert set(report["per_fold_accuracy_as_trained_percent"]) == set(report["per_fold_accuracy_percent"])
    # a run trained before training calibrated: `sanet calibrate` scores it again on the same folds
    older = tmp_path / "older"
    shutil.copytree(run, older)
    for fold_dir in older.glob("fold_*"):
        checkpoint = torch.load(fold_dir / "model.pt", weights_only=True)
        checkpoint["state_dict"]["point_votes.sharpness"] = torch.tensor(checkpoint.pop("vote_calibration")["trained_sharpness"])
        torch.save(checkpoint, fold_dir / "model.pt")
        result = json.loads((fold_dir / "result.json").read_text())
        result["accuracy"] = result.pop("accuracy_as_trained")
        del result["vote_calibration"]
        (fold_dir / "result.json").write_text(json.dumps(result))
    older_report = {key: value for key, value in report.items() if key not in ("per_fold_accuracy_as_trained_percent",
                                                                                  "vote_sharpness_per_fold")}
    (older / "report.json").write_text(json.dumps(older_report | {"per_fold_accuracy_percent":
                                                                  report["per_fold_accuracy_as_trained_percent"]}))
    assert main(["sanet", "calibrate", "--run", str(older)]) == 0
    calibrated = json.loads((older / "report.json").read_text())
    for key in ("per_fold_accuracy_percent", "per_fold_accuracy_as_trained_percent", "vote_sharpness_per_fold", "wall_seconds"):
        assert calibrated[key] == report[key], key
    assert calibrated["calibration_seconds"] > 0
    assert torch.equal(torch.load(older / "fold_0" / "model.pt", weights_only=True)["state_dict"]["point_votes.sharpness"],
                       saved["state_dict"]["point_votes.sharpness"])
    assert main(["sanet", "calibrate", "--run", str(run)]) == 0  # a calibrated run is left as it was
    assert json.loads((run / "report.json").read_text())["per_fold_accuracy_percent"] == report["per_fold_accuracy_percent"]
    assert main(["sanet", "eval", "--run", str(run), "--confusion-dir", str(tmp_path / "png"),
                 "--test-data", str(tiny_test_set), "--json", str(tmp_path / "eval.json")]) == 0
    assert len(list((tmp_path / "png").glob("sanet_confusion_*.png"))) == 5
    shrunk = tmp_path / "shrunk"  # as if its data had been recorded with more --episodes since
    shutil.copytree(run, shrunk)
    (shrunk / "report.json").write_text(json.dumps(json.loads((run / "report.json").read_text()) | {"episodes": 3}))
    assert main(["sanet", "eval", "--run", str(shrunk)]) == 2
    assert f"{shrunk} was trained on 3 episodes of {root}, which holds 4 now" in capsys.readouterr().err
    larger = tmp_path / "larger"                               # test sets must share the training data's frame size
    larger.mkdir()
    for shard in list_shards(root):
        (larger / shard.name).symlink_to(shard)
    settings = json.loads((root / "dataset.json").read_text())
    settings["settings"]["camera"]["width"] = 480
    (larger / "dataset.json").write_text(json.dumps(settings))
    assert main(["sanet", "eval", "--run", str(run), "--test-data", str(larger)]) == 2
    assert re.search("larger was recorded at 480 x 240, .* at 320 x 240", capsys.readouterr().err)
    payload = json.loads((tmp_path / "eval.json").read_text())
    assert payload["runs"][str(run)]["recording"]["frames_per_episode"] == 16  # how the run's data was recorded
    assert payload["runs"][str(run)]["recording_seed"] == json.loads((root / "dataset.json").read_text())["settings"]["seed"]
    assert payload["runs"][str(run)]["input_cache"]["samples"] == report["samples"]  # sanet train's report, carried over
    assert payload["runs"][str(run)]["commands"] == report["commands"]        # the training's time per command
    assert payload["robustness_run"] == str(run)                              # whose fold models scored the sets
    assert payload["main_run"] == str(run)  # the first --run: the keys are written sorted, so order would not say
    # --merge keeps the rows of runs evaluated earlier (their folders may be gone) and replaces re-evaluated ones
    (tmp_path / "observe.json").write_text(json.dumps({"agreement": {}}))  # not an eval's JSON: nothing to merge into
    assert main(["sanet", "eval", "--run", str(run), "--json", str(tmp_path / "observe.json"), "--merge"]) == 2
    refused = capsys.readouterr()
    assert "observe.json holds no 'runs' of an earlier sanet eval" in refused.err and not refused.out  # before scoring
    assert main(["sanet", "eval", "--run", str(run), "--test-data", str(root), str(tmp_path / "b" / root.name)]) == 2
    refused = capsys.readouterr()
    assert f"test sets share a folder name ({root.name}:" in refused.err and not refused.out
    earlier = {"runs": {"gone/run": {"folds_run": 1}, str(run): {"folds_run": 0}}}
    (tmp_path / "ablations.json").write_text(json.dumps(earlier))
    assert main(["sanet", "eval", "--run", str(run), "--json", str(tmp_path / "ablations.json"), "--merge"]) == 0
    merged = json.loads((tmp_path / "ablations.json").read_text())["runs"]
    assert set(merged) == {str(run), "gone/run"} and merged[str(run)]["folds_run"] == 2
    earlier["robustness"], earlier["robustness_run"] = {"kept": {}}, "gone/run"  # not scored again: kept
    (tmp_path / "ablations.json").write_text(json.dumps(earlier))
    assert main(["sanet", "eval", "--run", str(run), "--json", str(tmp_path / "ablations.json"), "--merge"]) == 0
    assert json.loads((tmp_path / "ablations.json").read_text())["robustness_run"] == "gone/run"
    # --keep-main: the file's main run (its state errors and robustness scores) stay; the runs given join
    # it as later runs, the first with robustness scores of its own
    earlier = {"runs": {"gone/main": {"folds_run": 5}}, "main_run": "gone/main", "state_errors": {"x": "kept"},
               "robustness": {"kept": {}}, "robustness_run": "gone/main"}
    (tmp_path / "main.json").write_text(json.dumps(earlier))
    keep_main = ["sanet", "eval", "--run", str(run), "--json", str(tmp_path / "main.json"), "--keep-main"]
    assert main(keep_main) == 2 and "give --json PATH --merge" in capsys.readouterr().err
    assert main([*keep_main, "--merge", "--confusion-dir", str(tmp_path / "png")]) == 2
    assert "confusion matrices (--confusion-dir) stay as they are" in capsys.readouterr().err
    assert main([*keep_main, "--merge", "--test-data", str(tiny_test_set)]) == 0
    kept = json.loads((tmp_path / "main.json").read_text())
    assert kept["main_run"] == "gone/main" and kept["state_errors"] == {"x": "kept"} and set(kept["runs"]) == {"gone/main", str(run)}
    assert (kept["robustness"], kept["robustness_run"]) == ({"kept": {}}, "gone/main")
    assert kept["runs"][str(run)]["robustness"] == payload["robustness"]  # the same fold models on the same set
    renamed = tmp_path / "sets" / "test_dim"  # scored alone: the set scored before keeps its scores
    shutil.copytree(tiny_test_set, renamed)
    capsys.readouterr()
    assert main([*keep_main, "--merge", "--test-data", str(renamed)]) == 0
    printed = capsys.readouterr().out
    assert f"keeping {run}'s scores on test_normal from {tmp_path / 'main.json'} (the same fold models)" in printed
    assert f"robustness: accuracy (%) of {run}'s fold models and the centroid baseline" in printed
    both = json.loads((tmp_path / "main.json").read_text())["runs"][str(run)]["robustness"]
    assert both["test_normal"] == payload["robustness"]["test_normal"] and set(both) == {"test_normal", "test_dim"}
    assert main([*keep_main, "--merge"]) == 0  # no set scored: both keep their scores
    assert json.loads((tmp_path / "main.json").read_text())["runs"][str(run)]["robustness"] == both
    retrained = json.loads((tmp_path / "main.json").read_text())
    retrained["runs"][str(run)]["per_fold_accuracy_percent"]["x"][0] += 1.0  # other fold models scored those
    (tmp_path / "main.json").write_text(json.dumps(retrained))
    assert main([*keep_main, "--merge", "--test-data", str(renamed)]) == 0
    assert set(json.loads((tmp_path / "main.json").read_text())["runs"][str(run)]["robustness"]) == {"test_dim"}
    (tmp_path / "no_main.json").write_text(json.dumps({"runs": {"gone/run": {"folds_run": 1}}}))
    assert main(["sanet", "eval", "--run", str(run), "--json", str(tmp_path / "no_main.json"), "--merge", "--keep-main"]) == 2
    assert "no_main.json names no main run among its runs" in capsys.readouterr().err
    robustness = payload["robustness"]["test_normal"]
    assert len(robustness["sanet"]["x"]) == 2 and len(robustness["centroid"]["x"]) == 1
    assert robustness["recording"] == json.loads((tiny_test_set / "dataset.json").read_text())["settings"]  # how it was made
    assert robustness["episodes"] == len(list_shards(tiny_test_set))
    errors = json.loads((tmp_path / "eval.json").read_text())["state_errors"]
    assert payload["runs"][str(run)]["state_errors"] == errors  # each run's row holds its own
    arrays = held_out_arrays(run)
    predicted, truth = arrays["predicted"], arrays["truth"]
    assert errors["y"]["error_percent"] == pytest.approx(100 * np.mean(predicted[:, 1] != truth[:, 1]))
    assert all(0 <= value <= 100 for axis in errors.values() for key, value in axis.items() if key.endswith("percent"))
    voted, true_tcp = arrays["tcp_m"], arrays["true_tcp_m"]  # the vote branch's TCP beside the truth
    assert voted.shape == true_tcp.shape == (len(truth), 3)
    assert errors["z"]["tcp_error_mm_mean"] == pytest.approx(1000 * np.abs(voted[:, 2] - true_tcp[:, 2]).mean())
    assert errors["x"]["voted_cell_accuracy_percent"] == pytest.approx(
        100 * np.mean([GRID.cell(point)[0] == cell for point, cell in zip(voted, truth[:, 0])]))
    # by heading and where the gripper is hidden: the shares add up, and the parts make up the whole
    by_heading = payload["runs"][str(run)]["errors_by_heading"]
    assert [row["heading"] for row in by_heading] == list(HEADING_NAMES)
    assert sum(row["percent_of_samples"] for row in by_heading) == pytest.approx(100)
    south = truth[:, 3] == HEADING_NAMES.index("south")
    if south.any():
        assert by_heading[1]["z"] == pytest.approx(100 * np.mean(predicted[south, 2] == truth[south, 2]))
    hidden = payload["runs"][str(run)]["hidden_gripper"]
    parts = [hidden[part]["percent_of_samples"] / 100 * hidden[part]["x"] for part in ("hidden", "visible")
             if hidden[part]["percent_of_samples"] > 0]
    assert sum(parts) == pytest.approx(100 * np.mean(predicted[:, 0] == truth[:, 0]))
    shuffled = tmp_path / "shuffled"  # predictions that are not the folds' test rows are refused, not misread
    shutil.copytree(run, shuffled)
    with np.load(shuffled / "fold_0" / "test_predictions.npz") as archive:
        fold_arrays = {name: archive[name] for name in archive.files}
    np.savez(shuffled / "fold_0" / "test_predictions.npz", **(fold_arrays | {"truth": fold_arrays["truth"][::-1]}))
    with pytest.raises(ValueError, match="do not match the folds cut from its data now"):
        hidden_gripper_errors(shuffled)
    np.savez(shuffled / "fold_0" / "test_predictions.npz", **(fold_arrays | {"truth": fold_arrays["truth"][:-1]}))
    for check in (hidden_gripper_errors, state_errors):  # a row fewer, as when the data grew since training
        with pytest.raises(ValueError, match="do not match the folds cut from its data now"):
            check(shuffled)
    short = tmp_path / "short"  # a test set with no frame triple inside one action: a new action every step
    record_dataset(short, 1, seed=0, config=RecordingConfig(frames_per_episode=5, segment_steps=(1, 1), dqn_fraction=0.0),
                   camera=SANET_CAMERA.resized(80, 60))
    with pytest.raises(ValueError, match="short: no usable samples"):
        score_test_sets(run, [short])
    observer = SANetObserver(run / "fold_0" / "model.pt", gap=3)
    assert observer.camera == SANET_CAMERA                     # the training data's, saved with the weights
    with pytest.raises(ValueError, match="trained on 320 x 240 frames; the camera renders 480 x 360"):
        SANetObserver(run / "fold_0" / "model.pt", camera=SANET_CAMERA.resized(480, 360))
    rows, summary = observer.observe(load_shard(list_shards(root)[0]))
    assert len(rows) == 16 - 6 and summary["steps"] == 10
    assert 0.0 <= summary["agreement"]["x"] <= 1.0 and summary["peak_memory_bytes"] > 0
    assert {"x_estimated", "x_true", "action_name"} <= set(rows[0])
    assert main(["sanet", "observe", "--model", str(run / "fold_0" / "model.pt"), "--shard",
                 str(list_shards(tiny_test_set)[1]), "--out", str(tmp_path / "obs.csv")]) == 0
    assert (tmp_path / "obs.csv").read_text().count("\n") == 1 + 16 - 4  # the default gap 2: steps 4-15
    # several episodes: one row per step with its episode's name, one summary over them all
    episodes = [(path.stem, load_shard(path)) for path in list_shards(root)[:2]]
    rows, summary = observer.observe_episodes(episodes)
    assert summary["episodes"] == 2 and summary["steps"] == len(rows) == 2 * (16 - 6)
    assert [row["episode"] for row in rows] == [episodes[0][0]] * 10 + [episodes[1][0]] * 10
    steady = [row for row in rows if row["action_true"] >= 0 and np.all(
        dict(episodes)[row["episode"]]["action"][row["step"] - 5:row["step"] + 1] == row["action_true"])]
    assert summary["steady_steps"] == len(steady)
    if steady:
        assert summary["action_agreement_steady"] == pytest.approx(
            np.mean([row["action_estimated"] == row["action_true"] for row in steady]))
    assert main(["sanet", "observe", "--model", str(run / "fold_0" / "model.pt"), "--shard",
                 *map(str, list_shards(tiny_test_set)), "--out", str(tmp_path / "two.csv"), "--json", str(tmp_path / "two.json")]) == 0
    assert json.loads((tmp_path / "two.json").read_text())["episodes"] == 2
    # the model's own training episodes, as shards or as the seed of a new recording (seed 3's episode 1: 300010)
    assert main(["sanet", "observe", "--model", str(run / "fold_0" / "model.pt"), "--shard", str(list_shards(root)[1]),
                 "--out", str(tmp_path / "fit.csv")]) == 2
    assert (f"--shard {list_shards(root)[1]} is an episode of {run / 'fold_0' / 'model.pt'}'s training data (episode seed"
            " 300010, of 300009-300012)") in capsys.readouterr().err
    assert main(["sanet", "observe", "--model", str(run / "fold_0" / "model.pt"), "--seed", "300012", "--frames", "5",
                 "--out", str(tmp_path / "fit.csv")]) == 2
    assert "--seed 300012 is episode 3 of " in capsys.readouterr().err and not (tmp_path / "fit.csv").exists()
    renamed = tmp_path / "renamed"  # a test set's episode under another name: which episode it is is unknown
    _copy_dataset(tiny_test_set, renamed)
    (renamed / "episode_00000.npz").rename(renamed / "first.npz")
    assert main(["sanet", "observe", "--model", str(run / "fold_0" / "model.pt"), "--shard", str(renamed / "first.npz"),
                 "--out", str(tmp_path / "fit.csv")]) == 2
    assert "first.npz: not named as `kukapick sanet dataset` names its episodes" in capsys.readouterr().err
    # a checkpoint saved before it recorded its data's episodes: its run's settings.json names the data
    checkpoint = torch.load(run / "fold_0" / "model.pt", weights_only=True)
    assert checkpoint.pop("episode_seeds") == [300009, 300013]
    torch.save(checkpoint, run / "fold_0" / "model.pt")
    assert SANetObserver(run / "fold_0" / "model.pt").training_episode_seeds == range(300009, 300013)
    (tmp_path / "moved").mkdir()
    shutil.copy(run / "fold_0" / "model.pt", tmp_path / "moved" / "model.pt")
    assert SANetObserver(tmp_path / "moved" / "model.pt").training_episode_seeds is None  # no run beside it: unknown
    (tmp_path / "elsewhere").mkdir()
    shutil.copy(list_shards(root)[0], tmp_path / "elsewhere" / "episode_00000.npz")
    assert main(["sanet", "observe", "--model", str(run / "fold_0" / "model.pt"), "--shard", str(list_shards(root)[0]),
                 str(tmp_path / "elsewhere" / "episode_00000.npz"), "--out", str(tmp_path / "mixed.csv")]) == 2
    assert "--shard takes episodes of one dataset folder, got 2" in capsys.readouterr().err



def test_observe_refuses_a_seed_or_frames_beside_recorded_shards(tmp_path, capsys):
    from kukapick.cli import main

    for flags in (["--seed", "5"], ["--frames", "30"]):
        assert main(["sanet", "observe", "--model", "model.pt", "--shard", "episode_00000.npz", *flags,
                     "--out", str(tmp_path / "obs.csv")]) == 2
        assert "--seed and --frames describe the episode recorded without --shard" in capsys.readouterr().err


def test_dataset_command_records_at_the_image_size_asked(tmp_path, capsys):
    from kukapick.cli import main

    out = tmp_path / "small"
    assert main(["sanet", "dataset", "--out", str(out), "--episodes", "1", "--frames", "5", "--dqn-fraction", "0",
                 "--image-size", "80x60"]) == 0
    assert dataset_camera(out) == SANET_CAMERA.resized(80, 60)
    assert load_shard(list_shards(out)[0])["rgb"].shape == (5, 60, 80, 3)
    assert main(["sanet", "dataset", "--out", str(tmp_path / "four"), "--episodes", "1", "--frames", "4"]) == 2
    assert "--frames) must be at least 5, the frames t-4, t-2, t of a sample with the smallest gap; got 4" in capsys.readouterr().err
    assert main(["sanet", "dataset", "--out", str(tmp_path / "bad"), "--episodes", "1", "--image-size", "480"]) == 2
    assert "--image-size must be WIDTHxHEIGHT in pixels, each at least 16, e.g. 480x360; got '480'" in capsys.readouterr().err
    assert main(["sanet", "train", "--data", str(tmp_path / "bad"), "--out", str(tmp_path / "run"), "--frame-size", "80"]) == 2
    assert "--frame-size must be WIDTHxHEIGHT in pixels, each at least 16, e.g. 80x60; got '80'" in capsys.readouterr().err


def test_the_dataset_command_finds_the_shipped_dqn_from_any_folder(tmp_path, monkeypatch):
    from kukapick.cli import main
    from kukapick.mapping.run_pipeline import SHIPPED_DQN

    monkeypatch.chdir(tmp_path)  # where no models/ folder is
    assert main(["sanet", "dataset", "--out", "driven", "--episodes", "1", "--frames", "5", "--dqn-fraction", "1",
                 "--image-size", "80x60"]) == 0
    settings = json.loads((tmp_path / "driven" / "dataset.json").read_text())["settings"]
    assert settings["dqn_sha256"] == hashlib.sha256(SHIPPED_DQN.read_bytes()).hexdigest()


def test_the_manifest_counts_frames_whose_tcp_left_the_grid(tmp_path):
    from kukapick.sanet.recording import summarise_shards

    inside, outside = GRID.cell_centre_m((2, 4, 3)), np.array(GRID.high_m) + [0.0, 0.0, 0.05]  # above the grid
    arrays = {"action": np.array([-1, 0, 0], np.int8), "cell_xyz": np.array([(2, 4, 3), (2, 4, 3), (4, 8, 6)], np.int8),
              "theta": np.zeros(3, np.int8), "relative_xyz_m": np.zeros((3, 3), np.float32),
              "approach_axis": np.zeros((3, 3), np.float32),
              "tcp_m": np.array([inside, inside, outside], np.float32), "rgb": np.zeros((3, 4, 4, 3), np.uint8),
              "depth_mm": np.zeros((3, 4, 4), np.uint16), "gripper_mask": np.zeros((3, 4, 4), bool),
              "gripper_box_xyxy": np.zeros((3, 4), np.float32)}
    np.savez_compressed(tmp_path / "episode_00000.npz", **arrays)
    summary = summarise_shards([tmp_path / "episode_00000.npz"])
    assert summary["frames"] == 3 and summary["frames_outside_grid"] == 1
    assert GRID.cell(outside) == (4, 8, 6)  # what the label of such a frame is: the nearest edge cell


def test_accuracy_by_heading_and_by_hidden_gripper_is_scored_on_each_subset_alone(monkeypatch):
    from kukapick.sanet import evaluate as evaluate_module
    from kukapick.sanet.inputs import Sample

    # eight held-out samples: which of x, y, z the model got right, the true heading, and whether the
    # gripper is hidden in frame t; every subset's accuracy differs from the whole's on every axis
    right = np.array([(1, 1, 1), (1, 0, 0), (1, 1, 0), (1, 1, 1), (1, 1, 1), (0, 1, 1), (0, 1, 0), (0, 1, 0)], bool)
    headings = np.array([0, 0, 2, 2, 2, 2, 2, 2])  # north, north, then east
    hidden = np.array([0, 1, 1, 0, 0, 0, 0, 0], bool)
    truth = np.column_stack([np.full((8, 3), 2), headings, np.zeros(8, int)])
    predicted = truth.copy()
    predicted[:, :3] += ~right
    predicted[1, 3] = 2  # a north sample taken for east: the rows go by the true heading
    true_tcp = np.zeros((8, 3))
    tcp = true_tcp + np.where(headings[:, None] == 0, [0.002, 0, 0], [0, 0.004, 0])  # north 2 mm off in x, east 4 in y
    arrays = {"predicted": predicted, "truth": truth, "tcp_m": tcp, "true_tcp_m": true_tcp}
    # two shards of four samples; frame t's mask shows 19 px (hidden) or 20 (visible: the limit is < 20),
    # and frame t-2g the opposite, so only frame t's mask decides
    samples, masks = [], {Path("a.npz"): np.zeros((8, 5, 5), bool), Path("b.npz"): np.zeros((8, 5, 5), bool)}
    for row in range(8):
        shard, first = row // 4, 2 * (row % 4)
        masks[Path("ab"[shard] + ".npz")][first].flat[:20 if hidden[row] else 19] = True
        masks[Path("ab"[shard] + ".npz")][first + 1].flat[:19 if hidden[row] else 20] = True
        samples.append(Sample(shard, (first, first, first + 1), tuple(truth[row]), (0, 0, 0), (0, 0, 1), (0, 0, 0)))
    monkeypatch.setattr(evaluate_module, "held_out_arrays", lambda run: arrays)
    monkeypatch.setattr(evaluate_module, "held_out_samples", lambda run: (samples, [Path("a.npz"), Path("b.npz")]))
    monkeypatch.setattr(evaluate_module, "load_shard", lambda path, fields: {"gripper_mask": masks[path]})

    rows = evaluate_module.errors_by_heading(Path("run"))
    assert [row["heading"] for row in rows] == list(HEADING_NAMES)
    north, east = ({key: value for key, value in rows[i].items() if key != "tcp_error_mm_mean"} for i in (0, 2))
    assert north == pytest.approx({"heading": "north", "percent_of_samples": 25, "x": 100, "y": 50, "z": 50})
    assert east == pytest.approx({"heading": "east", "percent_of_samples": 75, "x": 50, "y": 100, "z": 50})
    assert rows[0]["tcp_error_mm_mean"] == pytest.approx([2, 0, 0]) and rows[2]["tcp_error_mm_mean"] == pytest.approx([0, 4, 0])
    assert rows[1] == {"heading": "south", "percent_of_samples": 0, "x": None, "y": None, "z": None}  # no sample
    by_gripper = evaluate_module.hidden_gripper_errors(Path("run"))
    assert by_gripper["hidden"] == pytest.approx({"percent_of_samples": 25, "x": 100, "y": 50, "z": 0})
    assert by_gripper["visible"] == pytest.approx({"percent_of_samples": 75, "x": 50, "y": 100, "z": 100 * 4 / 6})
    assert by_gripper["hidden_headings_percent"] == {"north": 50, "south": 0, "east": 50, "west": 0, "up": 0, "down": 0}


@pytest.mark.parametrize(("arguments", "message"), [
    (["sanet", "dataset", "--out", "{tmp}/d", "--episodes", "1", "--dqn", "x.zip", "--dqn-fraction", "0"],
     "with --dqn-fraction 0 it drives none"),
    (["sanet", "observe", "--model", "m.pt", "--out", "{tmp}/o.csv", "--frames", "5", "--gap", "3"],
     "--frames 5 holds no frame triple t-6, t-3, t of --gap 3: give at least 7"),
])
def test_sanet_options_that_would_be_ignored_or_fail_late_are_refused_first(tmp_path, capsys, arguments, message):
    from kukapick.cli import main

    assert main([argument.format(tmp=tmp_path) for argument in arguments]) == 2
    assert message in capsys.readouterr().err and not list(tmp_path.iterdir())


def test_a_one_fold_table_shows_no_sd():
    from kukapick.sanet.evaluate import fold_table

    table = {name: [50.0] for name in HEAD_NAMES}
    printed = fold_table({"folds_run": 1, "per_fold_accuracy_percent": table,
                          "mean_accuracy_percent": {name: 50.0 for name in HEAD_NAMES},
                          "sd_accuracy_percent": {name: 0.0 for name in HEAD_NAMES}})
    assert "| mean (one fold: no SD) | 50.00 |" in printed and "±" not in printed


@pytest.mark.parametrize("command", [["observe", "--model", "missing.pt", "--out", "{tmp}/o.csv"],
                                     ["eval", "--run", "{tmp}/missing"]])
def test_sanet_threads_option_sets_torch_s_threads(tmp_path, command):
    from kukapick.cli import main

    before = torch.get_num_threads()
    try:
        main(["sanet", *[argument.format(tmp=tmp_path) for argument in command], "--threads", "1"])  # fails later
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)

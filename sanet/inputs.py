"""SA-Net's phase I and its input pipeline: samples from shards, buffered crops, masking, streaming.

Phase I finds the gripper in frame t. Here it is the documented fallback of the issue: the known
gripper links projected into the image (``gripper_box_xyxy`` in each shard, see
:func:`kukapick.sanet.recording.gripper_box_xyxy`); no detector with a ``gripper`` class is trained.
The box is widened by the thesis's buffer (equation 3.1) ``C_r = C_f * X + C_min`` on each side, with
``X`` the box's extent along that axis (width for x, height for y), ``C_min`` = 10 px and ``C_f`` =
0.1 (the thesis's Figure 3.12a). Frames t-2, t-1 and t are all cropped with frame t's buffered box
(so the motion stays visible) and resized to the crop size; the full frame t is masked to the same
box: the thesis pastes the box onto a stored frame without the object, we paste it onto zeros,
which keeps the box's place in the frame (what X, Y and Z are read from) without a second render.

A sample is a triple of frames ``(t - 2g, t - g, t)`` with a gap ``g`` from 2 to 6, as in the thesis,
drawn at random among the gaps over which one action runs through the whole triple (the thesis: a
longer gap mixes the next action in); a frame t with no such gap gives no sample. Samples stream from disk a few shards at a time (:class:`ShardStream`), so memory does not
grow with the dataset.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from kukapick.sanet.labels import HEAD_NAMES
from kukapick.sanet.recording import load_shard

CROP_MIN_PX = 10.0
CROP_FACTOR = 0.1
GAP_RANGE = (2, 6)
#: Depth is fed in units of this many metres (the observer sees the arm 1-2.5 m away).
DEPTH_SCALE_M = 3.0


@dataclass(frozen=True)
class Sample:
    """One training example: the shard, the frame indices (t-2g, t-g, t) and the labels at t."""

    shard: int
    frames: tuple[int, int, int]
    labels: tuple[int, int, int, int, int]  # x, y, z, theta, action
    relative_xyz_m: tuple[float, float, float]  # TCP minus camera eye at t: the intercept branch's target


def buffered_box(box_xyxy: np.ndarray, width: int, height: int,
                 crop_factor: float = CROP_FACTOR, crop_min_px: float = CROP_MIN_PX) -> tuple[int, int, int, int]:
    """The box widened by ``C_r = C_f * X + C_min`` on each side, as integer pixels inside the frame."""
    x1, y1, x2, y2 = (float(v) for v in box_xyxy)
    buffer_x = crop_factor * abs(x2 - x1) + crop_min_px
    buffer_y = crop_factor * abs(y2 - y1) + crop_min_px
    left = int(np.clip(np.floor(min(x1, x2) - buffer_x), 0, width - 1))
    top = int(np.clip(np.floor(min(y1, y2) - buffer_y), 0, height - 1))
    right = int(np.clip(np.ceil(max(x1, x2) + buffer_x), left + 1, width))
    bottom = int(np.clip(np.ceil(max(y1, y2) + buffer_y), top + 1, height))
    return left, top, right, bottom


def rgbd_channels(rgb: np.ndarray, depth_mm: np.ndarray, use_depth: bool) -> np.ndarray:
    """(H, W, 3|4) float32: RGB in [0, 1] and depth in units of :data:`DEPTH_SCALE_M`."""
    channels = rgb.astype(np.float32) / 255.0
    if use_depth:
        depth = np.minimum(depth_mm.astype(np.float32) / 1000.0, DEPTH_SCALE_M * 2) / DEPTH_SCALE_M
        channels = np.concatenate([channels, depth[..., None]], axis=2)
    return channels


def _resize(image: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    return cv2.resize(image, (hw[1], hw[0]), interpolation=cv2.INTER_AREA)


def make_inputs(rgb: np.ndarray, depth_mm: np.ndarray, frames: Sequence[int], box_xyxy: np.ndarray,
                frame_hw: tuple[int, int], crop_hw: tuple[int, int], use_depth: bool = True,
                detection: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Phase I for one sample: the masked full frame t ``(C + 2, *frame_hw)`` (RGB-D, then the two
    coordinate channels) and the three crops ``(3, C, *crop_hw)``. Without ``detection`` (the
    ablation) the frame is not masked, the coordinate channels cover it all, and the "crops" are the
    whole frames, resized."""
    height, width = rgb.shape[1:3]
    t = frames[-1]
    full = rgbd_channels(rgb[t], depth_mm[t], use_depth)
    if detection:
        left, top, right, bottom = buffered_box(box_xyxy, width, height)
        masked = np.zeros_like(full)
        masked[top:bottom, left:right] = full[top:bottom, left:right]
        full = masked
        window = (slice(top, bottom), slice(left, right))
    else:
        window = (slice(0, height), slice(0, width))
    crops = [_resize(rgbd_channels(rgb[k][window], depth_mm[k][window], use_depth), crop_hw) for k in frames]
    frame = _resize(full, frame_hw)
    # Two coordinate channels (column and row in [0, 1]) inside the box, zero outside: where the box is
    # becomes something the convolutions read off directly instead of inferring from pooled edges.
    rows, columns = np.mgrid[0:frame_hw[0], 0:frame_hw[1]].astype(np.float32)
    inside = np.zeros(frame_hw, np.float32)
    inside[window[0].start * frame_hw[0] // height: -(-window[0].stop * frame_hw[0] // height),
           window[1].start * frame_hw[1] // width: -(-window[1].stop * frame_hw[1] // width)] = 1.0
    coordinates = np.stack([columns / (frame_hw[1] - 1), rows / (frame_hw[0] - 1)], axis=2) * inside[..., None]
    frame = np.concatenate([frame, coordinates], axis=2)
    return (np.ascontiguousarray(frame.transpose(2, 0, 1)),
            np.ascontiguousarray(np.stack(crops).transpose(0, 3, 1, 2)))


def samples_of_shard(arrays: dict[str, np.ndarray], shard: int, rng: np.random.Generator) -> list[Sample]:
    """Every usable triple of one shard: for each frame t one gap drawn from :data:`GAP_RANGE`."""
    actions = arrays["action"].astype(int)
    samples = []
    gaps = np.arange(GAP_RANGE[0], GAP_RANGE[1] + 1)
    for t in range(len(actions)):
        for gap in rng.permutation(gaps):  # a random gap among those that fit inside one action
            first = t - 2 * int(gap)
            span = actions[max(first, 0) + 1: t + 1]
            if first >= 0 and span[0] >= 0 and np.all(span == span[0]):
                x, y, z = (int(v) for v in arrays["cell_xyz"][t])
                relative = tuple(float(v) for v in arrays["relative_xyz_m"][t])
                samples.append(Sample(shard, (first, t - int(gap), t),
                                      (x, y, z, int(arrays["theta"][t]), int(span[0])), relative))
                break
    return samples


def index_samples(shards: Sequence[Path], seed: int = 0) -> list[Sample]:
    """All samples of a dataset, reproducible from ``seed``; reads each shard once."""
    samples: list[Sample] = []
    for index, path in enumerate(shards):
        samples += samples_of_shard(load_shard(path), index, np.random.default_rng([seed, index]))
    return samples


class ShardStream(torch.utils.data.IterableDataset):
    """Batches of SA-Net inputs streamed from shards: ``shards_in_memory`` shards are decoded at a
    time, their samples shuffled together, then the next group. Yields
    ``(frame, crops, labels, relative_xyz)`` tensors of a whole batch."""

    def __init__(self, shards: Sequence[Path], samples: Sequence[Sample], batch_size: int,
                 frame_hw: tuple[int, int], crop_hw: tuple[int, int], use_depth: bool = True,
                 detection: bool = True, shuffle: bool = True, seed: int = 0, shards_in_memory: int = 8) -> None:
        self.shards = list(shards)
        self.samples = list(samples)
        self.batch_size = batch_size
        self.options = {"frame_hw": frame_hw, "crop_hw": crop_hw, "use_depth": use_depth, "detection": detection}
        self.shuffle = shuffle
        self.seed = seed
        self.shards_in_memory = shards_in_memory
        self.epoch = 0

    def __len__(self) -> int:
        return -(-len(self.samples) // self.batch_size)

    def __iter__(self) -> Iterator[tuple[torch.Tensor, ...]]:
        rng = np.random.default_rng([self.seed, self.epoch])
        self.epoch += 1
        by_shard: dict[int, list[Sample]] = {}
        for sample in self.samples:
            by_shard.setdefault(sample.shard, []).append(sample)
        order = list(by_shard)
        if self.shuffle:
            rng.shuffle(order)
        pending: list[tuple[np.ndarray, ...]] = []
        for start in range(0, len(order), self.shards_in_memory):
            group = order[start:start + self.shards_in_memory]
            group_samples = [(shard, sample) for shard in group for sample in by_shard[shard]]
            if self.shuffle:
                group_samples = [group_samples[i] for i in rng.permutation(len(group_samples))]
            arrays = {shard: load_shard(self.shards[shard]) for shard in group}
            for shard, sample in group_samples:
                shard_arrays = arrays[shard]
                frame, crops = make_inputs(shard_arrays["rgb"], shard_arrays["depth_mm"], sample.frames,
                                           shard_arrays["gripper_box_xyxy"][sample.frames[-1]], **self.options)
                pending.append((frame, crops, np.array(sample.labels),
                                np.array(sample.relative_xyz_m, dtype=np.float32)))
                if len(pending) == self.batch_size:
                    yield _collate(pending)
                    pending = []
        if pending:
            yield _collate(pending)


def _collate(items: list[tuple[np.ndarray, ...]]) -> tuple[torch.Tensor, ...]:
    return tuple(torch.from_numpy(np.stack(column)) for column in zip(*items))


def labels_by_head(labels: torch.Tensor) -> dict[str, torch.Tensor]:
    """Split a ``(B, 5)`` label tensor into the heads of :data:`HEAD_NAMES`."""
    return {name: labels[:, column].long() for column, name in enumerate(HEAD_NAMES)}

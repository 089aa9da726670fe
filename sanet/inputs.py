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
Phase I also hands the state heads the box's geometry as fifteen numbers (:func:`box_geometry`): its
centre and size as fractions of the frame, two depth percentiles inside it, and the extent of the
gripper's surface in world metres, back-projected from the depth with the dataset's camera; and it
hands the vote branch frame t's crop as world points (:func:`surface_points`), one per pixel.

A sample is a triple of frames ``(t - 2g, t - g, t)`` with a gap ``g`` from 2 to 6, as in the thesis,
drawn at random among the gaps over which one action runs through the whole triple (the thesis: a
longer gap mixes the next action in); a frame t with no such gap gives no sample. Samples stream from disk a few shards at a time (:class:`ShardStream`), so memory does not
grow with the dataset.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import tempfile
import time
from collections.abc import Iterator, Sequence
from dataclasses import astuple, dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from filelock import FileLock
from tqdm import tqdm

from kukapick.envs.camera import Camera
from kukapick.io import read_json
from kukapick.machine import cpu_model
from kukapick.sanet.labels import HEAD_NAMES
from kukapick.sanet.recording import LABEL_FIELDS, dataset_camera, dataset_settings, load_shard, occlude_gripper
from kukapick.sanet.settings import GAP_RANGE

CROP_MIN_PX = 10.0
CROP_FACTOR = 0.1
#: Depth is fed in units of this many metres (the observer sees the arm 1-2.5 m away).
DEPTH_SCALE_M = 3.0
#: Depth percentiles inside the box given to the state heads: the gripper is the nearest thing in
#: its box, so the low percentile is its distance and the median tells it from what lies behind.
BOX_DEPTH_PERCENTILES = (10, 50)
#: The box's pixels at most this depth percentile are taken for the gripper's surface.
GRIPPER_SURFACE_PERCENTILE = 50
#: The first numbers of :func:`box_geometry`, the box's centre and size: the only ones that need no depth.
BOX_PLACE_SIZE = 4
BOX_GEOMETRY_SIZE = BOX_PLACE_SIZE + len(BOX_DEPTH_PERCENTILES) + 9
#: Part of :class:`InputCache`'s key, with the constants above: raise it when :func:`make_inputs` changes what it
#: computes, so that no cache built by the older code is read back.
INPUTS_VERSION = 1


@dataclass(frozen=True)
class Sample:
    """One training example: the shard, the frame indices (t-2g, t-g, t) and the labels at t."""

    shard: int
    frames: tuple[int, int, int]
    labels: tuple[int, int, int, int, int]  # x, y, z, theta, action
    relative_xyz_m: tuple[float, float, float]  # TCP minus camera eye at t: the intercept branch's target
    approach_axis: tuple[float, float, float]  # the gripper's unit approach axis at t: the theta branch's target
    tcp_m: tuple[float, float, float]  # the TCP in world metres at t: the vote branch's target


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


def box_geometry(depth_mm: np.ndarray, box_xyxy: np.ndarray, camera: Camera) -> np.ndarray:
    """Phase I's box as :data:`BOX_GEOMETRY_SIZE` numbers for the state heads: centre (x, y) and size
    (w, h) as fractions of the frame; the :data:`BOX_DEPTH_PERCENTILES` of the depth inside the box in
    units of :data:`DEPTH_SCALE_M`; then the mean, minimum and maximum world x, y, z (m) of the
    gripper's surface: the box's pixels no deeper than its :data:`GRIPPER_SURFACE_PERCENTILE`
    back-projected with ``camera`` (the camera that rendered the frame, at any resolution).

    The convolutions alone, on a few thousand frames, barely learn where the gripper is; from the box's
    place and distance a dense layer reads it, and from its surface's extent and the approach axis
    where the tool centre point lies (at the surface's far end along the axis)."""
    height, width = depth_mm.shape
    x1, y1, x2, y2 = (float(v) for v in box_xyxy)
    left, top, right, bottom = buffered_box(box_xyxy, width, height, crop_factor=0.0, crop_min_px=0.0)  # no buffer
    window = (slice(top, bottom), slice(left, right))
    depth_m = depth_mm[window].astype(np.float32) / 1000.0
    place = [(x1 + x2) / 2 / width, (y1 + y2) / 2 / height, abs(x2 - x1) / width, abs(y2 - y1) / height]
    surface = depth_m <= np.percentile(depth_m, GRIPPER_SURFACE_PERCENTILE)
    points_m = window_points(depth_mm, window, camera)[surface]
    return np.concatenate([place, np.percentile(depth_m / DEPTH_SCALE_M, BOX_DEPTH_PERCENTILES),
                           points_m.mean(0), points_m.min(0), points_m.max(0)]).astype(np.float32)


def window_points(depth_mm: np.ndarray, window: tuple[slice, slice], camera: Camera) -> np.ndarray:
    """``(h, w, 3)``: the world points (m) that the pixel centres of a frame's ``window`` see, back-projected
    with ``camera`` (the one that rendered the frame, at any resolution)."""
    height, width = depth_mm.shape
    if camera.size_px != (width, height):
        camera = camera.resized(width, height)
    rows, columns = np.mgrid[window]
    return camera.back_project(columns + 0.5, rows + 0.5, depth_mm[window].astype(np.float32) / 1000.0)


def surface_points(depth_mm: np.ndarray, window: tuple[slice, slice], camera: Camera,
                   crop_hw: tuple[int, int]) -> np.ndarray:
    """``(3, *crop_hw)`` float32: the world x, y, z (m) of the surface each pixel of the crop ``window``
    of a frame sees, back-projected with ``camera`` (the one that rendered the frame) and resized by
    nearest neighbour, so that every value is a point on a surface rather than a blend of a near
    and a far one (what the vote branch of :class:`~kukapick.sanet.model.SANet` averages)."""
    resized = cv2.resize(window_points(depth_mm, window, camera).astype(np.float32), (crop_hw[1], crop_hw[0]), interpolation=cv2.INTER_NEAREST)
    return np.ascontiguousarray(resized.transpose(2, 0, 1))


def _resize(image: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    return cv2.resize(image, (hw[1], hw[0]), interpolation=cv2.INTER_AREA)


def make_inputs(rgb: np.ndarray, depth_mm: np.ndarray, frames: Sequence[int], box_xyxy: np.ndarray,
                frame_hw: tuple[int, int], crop_hw: tuple[int, int], camera: Camera, use_depth: bool = True,
                detection: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Phase I for one sample: the masked full frame t ``(C + 2, *frame_hw)`` (RGB-D, then the two
    coordinate channels), the three crops ``(3, C, *crop_hw)``, the box's geometry
    ``(BOX_GEOMETRY_SIZE,)`` and the world points of frame t's crop ``(3, *crop_hw)``
    (:func:`surface_points`); ``camera`` is the one that rendered the frames. Without ``detection``
    (the ablation) the frame is not masked, the coordinate channels cover it all, the "crops" are the
    whole frames, resized, and the geometry is zeros (there is no box)."""
    height, width = rgb.shape[1:3]
    t = frames[-1]
    full = rgbd_channels(rgb[t], depth_mm[t], use_depth)
    if detection:
        left, top, right, bottom = buffered_box(box_xyxy, width, height)
        masked = np.zeros_like(full)
        masked[top:bottom, left:right] = full[top:bottom, left:right]
        full = masked
        window = (slice(top, bottom), slice(left, right))
        geometry = box_geometry(depth_mm[t], box_xyxy, camera)
    else:
        window = (slice(0, height), slice(0, width))
        geometry = np.zeros(BOX_GEOMETRY_SIZE, np.float32)
    crops = [_resize(rgbd_channels(rgb[k][window], depth_mm[k][window], use_depth), crop_hw) for k in frames]
    points = surface_points(depth_mm[t], window, camera, crop_hw)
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
            np.ascontiguousarray(np.stack(crops).transpose(0, 3, 1, 2)), geometry, points)


def occluded_frames(arrays: dict[str, np.ndarray], frames: Sequence[int], side: int) -> tuple[np.ndarray, np.ndarray]:
    """A shard's ``rgb`` and ``depth_mm`` at ``frames``, copied, with the ``occlusion`` test set's patch
    over half of each frame's gripper box (:func:`~kukapick.sanet.recording.occlude_gripper`, ``side``
    0-3): training's occlusion augmentation."""
    rgb = arrays["rgb"][list(frames)].copy()
    depth_m = arrays["depth_mm"][list(frames)].astype(np.float32) / 1000.0
    for row, frame in enumerate(frames):
        occlude_gripper(rgb[row], depth_m[row], arrays["gripper_mask"][frame].copy(), arrays["gripper_box_xyxy"][frame], side)
    return rgb, np.round(depth_m * 1000).astype(np.uint16)


def brighten(frames: torch.Tensor, crops: torch.Tensor, factors: torch.Tensor) -> None:
    """Scales, in place, the RGB channels of a batch of frames ``(B, C + 2, H, W)`` and crops ``(B, 3,
    C, h, w)`` by one factor per sample ``(B,)``, clipped to 1: training's lighting augmentation.
    Depth and the coordinate channels are unchanged. In torch, not numpy: a batch of the quick preset's
    took 0.7 ms against 15 ms on this CPU."""
    frames[:, :3].mul_(factors[:, None, None, None]).clamp_(max=1.0)
    crops[:, :, :3].mul_(factors[:, None, None, None, None]).clamp_(max=1.0)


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
                axis = tuple(float(v) for v in arrays["approach_axis"][t])
                tcp = tuple(float(v) for v in arrays["tcp_m"][t])
                samples.append(Sample(shard, (first, t - int(gap), t),
                                      (x, y, z, int(arrays["theta"][t]), int(span[0])), relative, axis, tcp))
                break
    return samples


def index_samples(shards: Sequence[Path], seed: int = 0) -> list[Sample]:
    """All samples of a dataset, reproducible from ``seed``; reads each shard's labels only."""
    samples: list[Sample] = []
    for index, path in enumerate(shards):
        samples += samples_of_shard(load_shard(path, LABEL_FIELDS), index, np.random.default_rng([seed, index]))
    return samples


class ShardStream(torch.utils.data.IterableDataset):
    """Batches of SA-Net inputs streamed from shards: ``shards_in_memory`` shards are decoded at a
    time, their samples shuffled together, then the next group. Yields
    ``(frame, crops, box_geometry, points, labels, targets)`` tensors of a whole batch, ``targets`` the
    regression targets ``(B, TARGET_SIZE)``: the TCP relative to the camera (m), the approach axis,
    then the TCP in world metres."""

    def __init__(self, shards: Sequence[Path], samples: Sequence[Sample], batch_size: int,
                 frame_hw: tuple[int, int], crop_hw: tuple[int, int], camera: Camera, use_depth: bool = True,
                 detection: bool = True, shuffle: bool = True, seed: int = 0, shards_in_memory: int = 8) -> None:
        self.shards = list(shards)
        self.samples = list(samples)
        self.batch_size = batch_size
        self.options = {"frame_hw": frame_hw, "crop_hw": crop_hw, "camera": camera, "use_depth": use_depth,
                        "detection": detection}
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
                inputs = make_inputs(shard_arrays["rgb"], shard_arrays["depth_mm"], sample.frames,
                                     shard_arrays["gripper_box_xyxy"][sample.frames[-1]], **self.options)
                pending.append((*inputs, np.array(sample.labels), _targets(sample)))
                if len(pending) == self.batch_size:
                    yield _collate(pending)
                    pending = []
        if pending:
            yield _collate(pending)


#: Columns of the regression targets: the TCP relative to the camera (m), the approach axis, the TCP (world m).
TARGET_SIZE = 9


def _targets(sample: Sample) -> np.ndarray:
    return np.array(sample.relative_xyz_m + sample.approach_axis + sample.tcp_m, dtype=np.float32)


#: The masked frame's channels with depth: R, G, B, depth, then the two coordinate channels. The cache
#: always holds them all; the RGB-only ablation drops depth when it reads.
FRAME_CHANNELS_RGBD = 6
FRAME_CHANNELS_RGB_ONLY = [0, 1, 2, 4, 5]


class InputCache:
    """Phase I's inputs of every sample of a dataset, computed once and memory-mapped from disk.

    Decoding the shards and cropping cost more than the training step itself on this CPU, again every
    epoch; the cache (frames and crops with depth in float16, frame t's points in float32; about 0.37
    MB a sample at the quick preset's sizes) is read back a batch at a time, so memory stays flat. It lives in
    ``DATA/.sanet_cache/<sizes>/`` and is rebuilt when the dataset's samples change.
    """

    ARRAYS = ("frames", "crops", "geometry", "points")

    def __init__(self, folder: Path, built: bool = False) -> None:
        self.folder = Path(folder)
        self.built = built  # by the :meth:`build` that returned it, not found built
        #: ``meta.json``: the samples' ``key`` and count and, for caches built since it was recorded, the
        #: build's ``build_seconds`` (s) and ``cpu``
        self.meta = read_json(self.folder / "meta.json")
        for name in self.ARRAYS:
            setattr(self, name, np.load(self.folder / f"{name}.npy", mmap_mode="r"))
        with np.load(self.folder / "labels.npz") as small:
            self.labels, self.targets = small["labels"], small["targets"]

    def __len__(self) -> int:
        return len(self.labels)

    def size_bytes(self) -> int:
        """The cache's files' size on disk (bytes; its arrays are written in full)."""
        return sum(path.stat().st_size for path in self.folder.iterdir())

    @classmethod
    def build(cls, data: Path, shards: Sequence[Path], samples: Sequence[Sample], frame_hw: tuple[int, int],
              crop_hw: tuple[int, int], detection: bool = True, progress: bool = True, occluded: bool = False
              ) -> InputCache:
        """The cache of ``samples`` (in that order), reused when it exists for the same samples and sizes.
        ``occluded``: every sample's frames half-occluded (:func:`occluded_frames`, the side drawn from
        the sample's row), for training's occlusion augmentation."""
        kind = ("box" if detection else "full") + ("_occluded" if occluded else "")
        folder = Path(data) / ".sanet_cache" / f"{frame_hw[0]}x{frame_hw[1]}_{crop_hw[0]}x{crop_hw[1]}_{kind}"
        camera = dataset_camera(data)
        # The recording's settings (its camera among them), not only its labels: a folder re-recorded in
        # another condition has the same labels and boxes, and other frames. The shards' sizes: one recorded
        # again by other code. The phase I constants: inputs computed otherwise.
        phase_one = [CROP_MIN_PX, CROP_FACTOR, DEPTH_SCALE_M, BOX_DEPTH_PERCENTILES, GRIPPER_SURFACE_PERCENTILE, INPUTS_VERSION]
        key = hashlib.sha256(json.dumps([[(Path(path).name, Path(path).stat().st_size) for path in shards],
                                         [astuple(sample) for sample in samples],
                                         dataset_settings(data), BOX_GEOMETRY_SIZE, cls.ARRAYS, TARGET_SIZE, phase_one]
                                        ).encode()).hexdigest()
        meta = folder / "meta.json"
        folder.parent.mkdir(parents=True, exist_ok=True)
        # One build of a folder at a time: two commands on the same data and sizes (two ablations started
        # together) would otherwise replace each other's folder between its rename and its opening.
        with FileLock(folder.parent / f"{folder.name}.lock"):
            if meta.is_file() and read_json(meta).get("key") == key:
                return cls(folder)
            for stale in folder.parent.glob(f"{folder.name}.partial.*"):  # a killed build's: none other runs now
                shutil.rmtree(stale, ignore_errors=True)
            partial = Path(tempfile.mkdtemp(prefix=f"{folder.name}.partial.", dir=folder.parent))
            started = time.perf_counter()
            try:
                cls._write(partial, shards, samples, frame_hw, crop_hw, camera, detection, progress, occluded)
            except BaseException:  # an interrupt or a bad shard leaves no half-written folder behind
                shutil.rmtree(partial, ignore_errors=True)
                raise
            (partial / "meta.json").write_text(json.dumps({
                "key": key, "samples": len(samples), "build_seconds": time.perf_counter() - started, "cpu": cpu_model()}))
            shutil.rmtree(folder, ignore_errors=True)
            partial.rename(folder)
            return cls(folder, built=True)

    @classmethod
    def _write(cls, partial: Path, shards: Sequence[Path], samples: Sequence[Sample], frame_hw: tuple[int, int],
               crop_hw: tuple[int, int], camera: Camera, detection: bool, progress: bool, occluded: bool) -> None:
        """Fill the folder ``partial`` with the arrays and labels of :meth:`build` (all but ``meta.json``)."""
        shapes = {"frames": (len(samples), FRAME_CHANNELS_RGBD, *frame_hw), "crops": (len(samples), 3, 4, *crop_hw),
                  "geometry": (len(samples), BOX_GEOMETRY_SIZE), "points": (len(samples), 3, *crop_hw)}
        arrays = {name: np.lib.format.open_memmap(partial / f"{name}.npy", "w+", np.float16 if name in ("frames", "crops")
                                                  else np.float32, shape) for name, shape in shapes.items()}
        by_shard: dict[int, list[int]] = {}
        for row, sample in enumerate(samples):
            by_shard.setdefault(sample.shard, []).append(row)
        for shard, rows in tqdm(by_shard.items(), desc="caching SA-Net inputs", unit="episode", disable=not progress):
            shard_arrays = load_shard(shards[shard])
            for row in rows:
                frames = samples[row].frames
                rgb, depth_mm, at = shard_arrays["rgb"], shard_arrays["depth_mm"], frames
                if occluded:
                    rgb, depth_mm = occluded_frames(shard_arrays, frames, int(np.random.default_rng(row).integers(4)))
                    at = (0, 1, 2)
                inputs = make_inputs(rgb, depth_mm, at, shard_arrays["gripper_box_xyxy"][frames[-1]], frame_hw, crop_hw,
                                     camera, True, detection)
                for name, value in zip(cls.ARRAYS, inputs):
                    arrays[name][row] = value
        for array in arrays.values():
            array.flush()
        del arrays
        np.savez(partial / "labels.npz", labels=np.array([s.labels for s in samples], np.int64).reshape(-1, 5),
                 targets=np.array([_targets(s) for s in samples], np.float32).reshape(-1, TARGET_SIZE))


class CachedStream(torch.utils.data.IterableDataset):
    """Batches of the cache's rows ``indices``, in the same form as :class:`ShardStream`'s, shuffled
    anew each epoch if ``shuffle``. ``use_depth=False`` drops the depth channel (the RGB-only
    ablation); with ``brightness_range`` each sample's RGB is scaled by a factor drawn uniformly from
    it (training's lighting augmentation, :func:`brighten`; a sample's three frames share it); with
    ``occluded`` (the same rows' :meth:`InputCache.build` with ``occluded=True``) each sample is taken
    from it with probability ``occlusion_fraction`` (training's occlusion augmentation). With
    ``drop_last`` a shorter last batch is left out when a full one exists (training's: a compiled step
    then sees one batch shape, and the shuffle puts other samples last each epoch)."""

    def __init__(self, cache: InputCache, indices: Sequence[int], batch_size: int, use_depth: bool = True,
                 shuffle: bool = True, seed: int = 0, brightness_range: tuple[float, float] | None = None,
                 occluded: InputCache | None = None, occlusion_fraction: float = 0.0, drop_last: bool = False) -> None:
        self.cache = cache
        self.indices = np.asarray(indices, dtype=np.int64)
        self.batch_size = batch_size
        self.use_depth = use_depth
        self.shuffle = shuffle
        self.seed = seed
        self.brightness_range = brightness_range
        self.occluded = occluded
        self.occlusion_fraction = occlusion_fraction
        self.drop_last = drop_last and len(self.indices) >= batch_size
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.indices) // self.batch_size if self.drop_last else -(-len(self.indices) // self.batch_size)

    def __iter__(self) -> Iterator[tuple[torch.Tensor, ...]]:
        rng = np.random.default_rng([self.seed, self.epoch])
        self.epoch += 1
        order = rng.permutation(self.indices) if self.shuffle else self.indices
        frame_channels = slice(None) if self.use_depth else FRAME_CHANNELS_RGB_ONLY
        crop_channels = 4 if self.use_depth else 3
        for start in range(0, len(self) * self.batch_size, self.batch_size):
            rows = np.sort(order[start:start + self.batch_size])  # sorted: the memory map reads forwards
            hidden = None if self.occluded is None else rng.random(len(rows)) < self.occlusion_fraction
            arrays = {name: self._read(name, rows, hidden) for name in InputCache.ARRAYS}
            # float16 to float32 in torch: numpy took 9 ms a batch of the quick preset's, torch 1.4 ms
            frames = torch.from_numpy(arrays["frames"][:, frame_channels]).float()
            crops = torch.from_numpy(arrays["crops"][:, :, :crop_channels]).float()
            if self.brightness_range is not None:
                factors = rng.uniform(*self.brightness_range, size=len(rows))
                brighten(frames, crops, torch.from_numpy(factors.astype(np.float32)))
            yield (frames, crops, torch.from_numpy(arrays["geometry"]),
                   torch.from_numpy(arrays["points"]), torch.from_numpy(self.cache.labels[rows]),
                   torch.from_numpy(self.cache.targets[rows]))


    def _read(self, name: str, rows: np.ndarray, hidden: np.ndarray | None) -> np.ndarray:
        """The cache's array ``name`` at ``rows``, the ``hidden`` ones from the occluded cache (each row read once)."""
        clean = getattr(self.cache, name)
        if hidden is None or not hidden.any():
            return clean[rows]
        out = np.empty((len(rows), *clean.shape[1:]), clean.dtype)
        out[~hidden] = clean[rows[~hidden]]
        out[hidden] = getattr(self.occluded, name)[rows[hidden]]
        return out


def _collate(items: list[tuple[np.ndarray, ...]]) -> tuple[torch.Tensor, ...]:
    return tuple(torch.from_numpy(np.stack(column)) for column in zip(*items))


def labels_by_head(labels: torch.Tensor) -> dict[str, torch.Tensor]:
    """Split a ``(B, 5)`` label tensor into the heads of :data:`HEAD_NAMES`."""
    return {name: labels[:, column].long() for column, name in enumerate(HEAD_NAMES)}

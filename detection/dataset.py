"""Detector datasets in LabelImg's format: render them, find and validate them, read them for torch.

Reading works on any LabelImg folder, rendered or annotated by a person: XML files beside the images
or in a folder of their own, ``.jpg``/``.jpeg``/``.png`` images, float coordinates, ``difficult``
objects. The XML is the index: each file names its image (``filename``), looked up in the image
folder (failing that, the image named after the XML or ``filename``'s stem, see ``_image_of``); an
image no XML belongs to is left out, and counted. Files are always taken in sorted order. Box
coordinates are pixel coordinates as LabelImg stores them (the drawn corners' canvas positions,
truncated; xmin and ymin at least 1), used as they are, on the image's pixels as stored (EXIF
orientation ignored, as LabelImg ignores it).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from kukapick.detection.labelimg import AnnotationError, BoxAnnotation, ImageAnnotation, read_xml, to_xml
from kukapick.io import write_bytes_atomic

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
SPLITS = ("train", "val", "test")
#: Objects with fewer visible pixels than this in the rendered frame are left out of the annotation.
MIN_VISIBLE_PIXELS = 80
#: pybullet_data objects that may stand in the tray as distractors (never annotated).
DISTRACTOR_URDFS = ("cube_small.urdf", "teddy_vhacd.urdf", "lego/lego.urdf", "jenga/jenga.urdf",
                    "random_urdfs/000/000.urdf", "random_urdfs/001/001.urdf", "random_urdfs/002/002.urdf")


@dataclass(frozen=True)
class Sample:
    """An annotation file and the image it names."""

    xml_path: Path
    image_path: Path
    annotation: ImageAnnotation


# --- finding and validating ---------------------------------------------------------------------
def find_samples(data_dir: Path, annotations_dir: Path | None = None
                 ) -> tuple[list[Sample], list[tuple[str, str]], list[Path]]:
    """All usable samples of a LabelImg folder, ``(file, reason)`` for every file that is not, and the
    images no XML belongs to (LabelImg writes none for an image never saved), all sorted.

    ``annotations_dir`` defaults to ``data_dir``: XML beside the images. An XML's image is the file its
    ``<filename>`` names, else (see :func:`_image_of`) the one image with the XML's or ``<filename>``'s stem.
    """
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise FileNotFoundError(f"dataset folder not found: {data_dir}")
    xml_dir = Path(annotations_dir) if annotations_dir else data_dir
    xml_files = sorted(xml_dir.glob("*.xml"))
    if not xml_files:
        raise FileNotFoundError(f"no LabelImg .xml files in {xml_dir}")
    images = sorted(path for path in data_dir.iterdir() if path.is_file() and path.suffix.lower() in IMAGE_SUFFIXES)
    by_name: dict[str, list[Path]] = {}  # lower-cased: cameras write .JPG, and LabelImg lists those as images too
    for path in images:
        by_name.setdefault(path.name.lower(), []).append(path)
    samples, bad = [], []
    for xml_path in xml_files:
        try:
            annotation = read_xml(xml_path)
            samples.append(Sample(xml_path, _image_of(xml_path, annotation.filename, data_dir, by_name), annotation))
        except AnnotationError as error:
            bad.append((str(xml_path), str(error)))
    claimed = {s.image_path for s in samples}  # also the images two XMLs claim, which neither may then keep
    samples = _one_xml_per_image(samples, bad)
    bad.sort()
    # An image is annotated when an XML uses it, or when a broken XML (which cannot say what it means) bears its name.
    broken_stems = {Path(xml).stem for xml, _ in bad}
    return samples, bad, [path for path in images if path not in claimed and path.stem not in broken_stems]


def _one_xml_per_image(samples: list[Sample], bad: list[tuple[str, str]]) -> list[Sample]:
    """``samples`` less those whose image another XML also claims (their reasons added to ``bad``), but
    for the XML named after the image, which LabelImg pairs with it: two XMLs on one image arise when
    a renamed pair keeps a stale ``<filename>``, and one image's boxes would then train another."""
    by_image: dict[Path, list[Sample]] = {}
    for sample in samples:
        by_image.setdefault(sample.image_path, []).append(sample)
    kept = []
    for image, claims in by_image.items():
        owner = next((s for s in claims if s.xml_path.stem == image.stem), None) if len(claims) > 1 else claims[0]
        kept += [owner] if owner is not None else []
        for sample in claims:
            if sample is not owner:
                others = ", ".join(s.xml_path.name for s in claims if s is not sample)
                bad.append((str(sample.xml_path), f"{sample.xml_path}: <filename> {sample.annotation.filename!r} "
                                                  f"is {image.name}, which {others} annotate(s) too: fix <filename>"))
    return sorted(kept, key=lambda s: s.xml_path)


def _image_of(xml_path: Path, filename: str, data_dir: Path, by_name: dict[str, list[Path]]) -> Path:
    """The image of an XML: ``<filename>`` in ``data_dir`` if it is there and an image; else, as older
    LabelImg wrote the stem alone and a renamed image leaves ``<filename>`` stale, the one image named
    ``<xml stem>``, or else ``<filename stem>``, with an image suffix in any case (``by_name``: the
    folder's images by lower-cased name). None, or more than one for a stem (``a.jpg`` beside
    ``a.png``), is an :class:`AnnotationError` saying what was tried or found."""
    named = data_dir / Path(filename).name
    if named.is_file() and named.suffix.lower() in IMAGE_SUFFIXES:
        return named
    stems = list(dict.fromkeys((xml_path.stem, Path(filename).stem)))
    for stem in stems:
        found = [path for suffix in IMAGE_SUFFIXES for path in by_name.get(f"{stem}{suffix}".lower(), [])]
        if len(found) > 1:
            raise AnnotationError(f"{xml_path}: <filename> {filename!r} names no image here, and "
                                  f"{', '.join(path.name for path in found)} could each be it: fix <filename>")
        if found:
            return found[0]
    tried = " or ".join(f"{stem}{'/'.join(IMAGE_SUFFIXES)}" for stem in stems) + " (any case)"
    if named.is_file():
        raise AnnotationError(f"{xml_path}: <filename> {filename!r} is not a {'/'.join(IMAGE_SUFFIXES)} image, "
                              f"and there is no {tried} in {data_dir}")
    raise AnnotationError(f"{xml_path}: image {named} is missing, and there is no {tried} in {data_dir} either")


def validate(sample: Sample, classes: list[str] | None) -> list[str]:
    """Everything wrong with one sample (empty when it is usable); reads the image."""
    where = str(sample.xml_path)
    if not sample.image_path.is_file():
        return [f"{where}: image {sample.image_path} is missing"]
    image = cv2.imread(str(sample.image_path), cv2.IMREAD_UNCHANGED)  # as stored, like read_rgb
    if image is None:
        return [f"{where}: image {sample.image_path} cannot be read"]
    problems = []
    height, width = image.shape[:2]
    annotation = sample.annotation
    if (annotation.width, annotation.height) != (width, height):
        problems.append(f"{where}: <size> says {annotation.width}x{annotation.height}, "
                        f"image {sample.image_path.name} is {width}x{height}")
    for index, box in enumerate(annotation.objects):
        label = f"{where}: object {index + 1} ({box.name})"
        if classes is not None and box.name not in classes:
            problems.append(f"{label}: unknown class, expected one of {classes}")
        if box.xmax < box.xmin or box.ymax < box.ymin:
            problems.append(f"{label}: box {box.xyxy} has its corners swapped (xmin, ymin, xmax, ymax)")
        elif box.xmax == box.xmin or box.ymax == box.ymin:
            problems.append(f"{label}: box {box.xyxy} has zero area")
        elif box.xmin < 0 or box.ymin < 0 or box.xmax > width or box.ymax > height:
            problems.append(f"{label}: box {box.xyxy} lies outside the {width}x{height} image")
    return problems


def check_dataset(data_dir: Path, classes: list[str] | None = None,
                  annotations_dir: Path | None = None) -> dict[str, Any]:
    """The report of ``kukapick detector check``: counts, box statistics and every bad file."""
    samples, bad, unannotated = find_samples(data_dir, annotations_dir)
    good = []
    for sample in samples:
        problems = validate(sample, classes)
        if problems:
            bad.extend((str(sample.xml_path), problem) for problem in problems)
        else:
            good.append(sample)
    per_class = Counter(box.name for s in good for box in s.annotation.objects)
    sides = {name: [] for name in per_class}
    for sample in good:
        for box in sample.annotation.objects:
            sides[box.name].append(math.sqrt((box.xmax - box.xmin) * (box.ymax - box.ymin)))
    return {
        "data": str(data_dir), "images": len(good), "objects_per_class": dict(sorted(per_class.items())),
        "images_without_objects": sum(not s.annotation.objects for s in good),
        "verified_images": sum(s.annotation.verified for s in good),
        "difficult_objects": sum(b.difficult for s in good for b in s.annotation.objects),
        "box_side_px": {name: {"min": float(np.min(v)), "median": float(np.median(v)), "max": float(np.max(v))}
                        for name, v in sorted(sides.items())},
        "bad_files": [{"file": file, "reason": reason} for file, reason in bad],
        # The XML's image when it is not the file <filename> names (found by its stem, see _image_of).
        "images_not_as_named": [{"file": str(s.xml_path), "filename": s.annotation.filename,
                                 "image": str(s.image_path)}
                                for s in good if s.image_path.name != Path(s.annotation.filename).name],
        "images_without_xml": [str(path) for path in unannotated],
        "classes_differing_in_case": names_differing_in_case(list(per_class)),
    }


def load_samples(data_dir: Path, classes: list[str] | None, annotations_dir: Path | None = None,
                 skip_bad: bool = False) -> tuple[list[Sample], list[str]]:
    """Valid samples; a bad one raises :class:`AnnotationError` unless ``skip_bad`` (then it is listed).

    Prints how many images have no XML: they are left out, and LabelImg's way of saying "not annotated"
    is writing nothing."""
    samples, bad, unannotated = find_samples(data_dir, annotations_dir)
    if unannotated:
        print(f"note: {len(unannotated)} image(s) in {data_dir} have no XML and are left out "
              f"(`kukapick detector check` names them)")
    problems = [reason for _, reason in bad]
    usable = []
    for sample in samples:
        found = validate(sample, classes)
        problems.extend(found)
        if not found:
            usable.append(sample)
    if problems and not skip_bad:
        raise AnnotationError(f"{len(problems)} problem(s) in {data_dir} (--skip-bad, or skip_bad=True in Python, "
                              f"leaves those files out):\n  " + "\n  ".join(problems))
    return usable, problems


def collect_classes(samples: list[Sample]) -> list[str]:
    """Class names found in the data, sorted."""
    return sorted({box.name for s in samples for box in s.annotation.objects})


def names_differing_in_case(names: list[str]) -> list[list[str]]:
    """Groups of class names that differ only in case (``duck`` beside ``Duck``): a typo in one XML, which
    would otherwise train as a class of its own."""
    groups: dict[str, list[str]] = {}
    for name in sorted(set(names)):
        groups.setdefault(name.casefold(), []).append(name)
    return [group for group in groups.values() if len(group) > 1]


def read_rgb(path: Path) -> np.ndarray:
    """An image file as (H, W, 3) uint8 RGB, its pixels as stored.

    A JPEG's EXIF orientation is ignored, as LabelImg ignores it (HumanSignal/labelImg#198): a phone
    photo's boxes were drawn on the unrotated pixels, and :func:`validate` checks them against those.
    """
    image = cv2.imread(str(path), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    if image is None:
        raise AnnotationError(f"image {path} cannot be read")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


# --- rendering ----------------------------------------------------------------------------------
def boxes_from_segmentation(segmentation: np.ndarray, body_ids: dict[str, int],
                            min_pixels: int = MIN_VISIBLE_PIXELS) -> list[BoxAnnotation]:
    """Tight pixel boxes (xmin, ymin, xmax exclusive, ymax exclusive) of each visible body."""
    boxes = []
    for name, body_id in body_ids.items():
        rows, cols = np.nonzero(segmentation == body_id)
        if rows.size < min_pixels:
            continue
        boxes.append(BoxAnnotation(name, int(cols.min()), int(rows.min()), int(cols.max()) + 1, int(rows.max()) + 1))
    return boxes


def split_counts(n_images: int, fractions: Sequence[float]) -> list[int]:
    """Images per split (train, val, test), summing to ``n_images``: each fraction's share rounded down, the
    images left over to the largest remainders (rounding each share alone can give more than ``n_images``)."""
    shares = [fraction * n_images for fraction in fractions]
    counts = [math.floor(share) for share in shares]
    by_remainder = sorted(range(len(shares)), key=lambda split: shares[split] - counts[split], reverse=True)
    for split in by_remainder[:n_images - sum(counts)]:
        counts[split] += 1
    return counts


def render_dataset(out_dir: Path, n_images: int, seed: int = 0, distractors: bool = True,
                   split_fractions: tuple[float, float, float] = (0.8, 0.1, 0.1), progress: bool = True) -> dict:
    """Render ``n_images`` detector-camera scenes into ``out_dir/{train,val,test}`` with LabelImg XML.

    Each image: a seeded KukaPick-v0 reset (object sizes, positions, yaw), the arm at a random pose
    (it occludes sometimes), random light, and with ``distractors`` up to two unannotated objects from
    ``pybullet_data`` in the tray. Refuses to write into a folder that already holds a dataset.
    """
    import gymnasium as gym
    import pybullet as p
    from tqdm import tqdm

    from kukapick.envs import DETECTOR_CAMERA, Lighting

    out_dir = Path(out_dir)
    if n_images <= 0:
        raise ValueError(f"images must be positive, got {n_images}")
    if len(split_fractions) != 3 or min(split_fractions) < 0 or abs(sum(split_fractions) - 1) > 1e-6:
        raise ValueError(f"split fractions must be three non-negative numbers summing to 1, got {split_fractions}")
    if any(next((out_dir / split).glob("*.xml"), None) for split in SPLITS):
        raise FileExistsError(f"{out_dir} already holds a dataset; choose another --out")
    split_of = [split for split, count in zip(SPLITS, split_counts(n_images, split_fractions)) for _ in range(count)]
    rng = np.random.default_rng(seed)
    env = gym.make("KukaPick-v0")
    base = env.unwrapped
    floor = base.sim.layout.tray_floor_z_m
    per_class: Counter = Counter()
    for index in tqdm(range(n_images), desc="rendering", disable=not progress):
        base.reset(seed=int(rng.integers(1 << 31)))
        low, high = base.workspace_low_m + [0, 0, 0.05], base.workspace_high_m
        base.arm.reset_to(rng.uniform(low, high) + [0, 0, floor])
        placed = []
        if distractors:
            for _ in range(int(rng.integers(0, 3))):
                xy = rng.uniform([0.48, -0.09], [0.80, 0.25])
                placed.append(base.sim.load_urdf(DISTRACTOR_URDFS[int(rng.integers(len(DISTRACTOR_URDFS)))],
                                                 (xy[0], xy[1], floor + 0.05),
                                                 p.getQuaternionFromEuler((0, 0, rng.uniform(-math.pi, math.pi))),
                                                 scale=float(rng.uniform(0.7, 1.2))))
            base.sim.step(30)
        lighting = Lighting(direction=tuple(rng.uniform([-1, -1, 0.5], [1, 1, 1.5])),
                            color=tuple(rng.uniform(0.75, 1.0, size=3)), ambient=float(rng.uniform(0.4, 0.8)),
                            diffuse=float(rng.uniform(0.2, 0.5)), specular=float(rng.uniform(0.0, 0.2)))
        frame = base.render_camera_frame(DETECTOR_CAMERA, lighting)
        for body in placed:
            base.sim.remove_body(body)
        boxes = boxes_from_segmentation(frame.segmentation, base.task.body_ids)
        per_class.update(box.name for box in boxes)
        folder = out_dir / split_of[index]
        name = f"{index:06d}"
        ok, encoded = cv2.imencode(".png", cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR))
        if not ok:
            raise RuntimeError(f"could not encode image {index}")
        write_bytes_atomic(folder / f"{name}.png", encoded.tobytes())
        annotation = ImageAnnotation(filename=f"{name}.png", width=DETECTOR_CAMERA.width,
                                     height=DETECTOR_CAMERA.height, objects=tuple(boxes),
                                     folder=folder.name, path=str((folder / f"{name}.png").resolve()))
        write_bytes_atomic(folder / f"{name}.xml", to_xml(annotation).encode())
    env.close()
    return {"images": n_images, "splits": dict(Counter(split_of)), "objects_per_class": dict(per_class)}

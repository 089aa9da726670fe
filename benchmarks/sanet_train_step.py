"""SA-Net's quick-preset training step on this CPU, in each precision and with and without
``torch.compile``, and the fast preset's (``sanet train --preset fast``), in one run, and what the main
run's steps would take here.

    python benchmarks/sanet_train_step.py [--episodes 40] [--rounds 6] [--steps-per-round 5] [--malloc-defaults] [--json runs/bench/sanet_train_step.json]

To publish it, write it under ``docs/results/``, one file per CPU (``--json
docs/results/sanet_train_step_amd_epyc.json``): ``kukapick report`` writes a bullet for each
``docs/results/sanet_train_step*.json``.

The peer is the eager float32 step (``sanet train --no-compile --precision fp32``); each variant's ratio is
against it. A step is what ``sanet train``'s loop does per batch: read the batch from the input cache,
brighten it, forward, loss, backward, Adam, with freed memory kept as ``sanet train`` keeps it
(:func:`kukapick.machine.keep_freed_memory`; ``--malloc-defaults`` times the steps without). The batches are
real: a few episodes are recorded into a temporary folder first (random driver, no DQN), since the vote
branch's work depends on the gripper's pixels. The projection multiplies the step ``--precision auto`` would
pick here by the number of training steps the main run of ``docs/results/sanet_quick.json`` took (its folds'
epochs over its fit slices, validation passes aside), beside what that run's epochs took on the CPU that
trained it, and so does the fast preset's step (the same batch size and epochs, so the same number of
steps).

Whether a faster step is in software's reach: each preset's step is counted in floating-point operations
(its convolutions and matrix products forward and backward, torch's ``FlopCounterMode``), and this CPU's
rate for a 2048 x 2048 matrix product in the precision ``--precision auto`` picks, on the same threads, is
the roofline peer: the share of it each variant reaches, and the least time the main run's steps could take
here even at that rate.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from kukapick.io import read_json, write_json_atomic
from kukapick.machine import cpu_has_bf16, cpu_model, keep_freed_memory
from kukapick.sanet.inputs import CachedStream, InputCache, index_samples
from kukapick.sanet.model import SANet, SANetConfig
from kukapick.sanet.recording import RecordingConfig, list_shards, record_dataset
from kukapick.sanet.settings import PRESETS, TrainPreset
from kukapick.sanet.train import autocast_dtype, compiled_training_loss, forward_training_loss, training_step

#: (name, preset, compiled, precision) in the order they are timed; the first is the peer.
VARIANTS = (("float32 eager", "quick", False, "fp32"), ("float32 compiled", "quick", True, "fp32"),
            ("bfloat16 compiled", "quick", True, "bf16"), ("fast preset compiled", "fast", True, "auto"))


class TrainingStep:
    """One variant's model, optimiser and step, as ``sanet train`` builds them (its :func:`training_step`)."""

    def __init__(self, stream: CachedStream, config: SANetConfig, settings: TrainPreset, compiled: bool,
                 precision: str) -> None:
        torch.manual_seed(0)
        self.model = SANet(config).to(memory_format=torch.channels_last)
        self.training_loss = compiled_training_loss() if compiled else forward_training_loss
        self.optimiser = torch.optim.Adam(self.model.parameters(), lr=settings.lr)
        self.settings, self.dtype, self.stream = settings, autocast_dtype(precision, "cpu"), stream
        self.batches: Iterator = iter(())

    def __call__(self) -> float:
        """One step, the batch's read included; its ms."""
        started = time.perf_counter()
        batch = next(self.batches, None)
        if batch is None:  # a new epoch of the small set
            self.batches = iter(self.stream)
            batch = next(self.batches)
        training_step(self.training_loss, self.model, self.optimiser, batch, torch.zeros(3), torch.ones(3),
                      self.settings, self.dtype)
        return 1000 * (time.perf_counter() - started)


def time_variants(steps: dict[str, Callable[[], float]], rounds: int, steps_per_round: int, warmup: int = 3) -> dict[str, float]:
    """Median ms a step of each variant, timed in turns (``steps_per_round`` steps each, ``rounds`` times)
    so that the machine's drift during the run (a shared VM's speed wanders by a fifth) falls on all alike."""
    for step in steps.values():
        for _ in range(warmup):  # compilation, and the first steps' allocations
            step()
    times_ms: dict[str, list[float]] = {name: [] for name in steps}
    for _ in range(rounds):
        for name, step in steps.items():
            times_ms[name] += [step() for _ in range(steps_per_round)]
    return {name: statistics.median(times) for name, times in times_ms.items()}


def step_gflop(stream: CachedStream, config: SANetConfig, settings: TrainPreset) -> float:
    """GFLOP of one training step on a batch of ``stream``: the forward pass, loss and backward pass of its
    convolutions and matrix products (what ``FlopCounterMode`` counts; batch norm, pools, the gates'
    element-wise work and Adam's update are not counted)."""
    *inputs, labels, targets = next(iter(stream))
    model = SANet(config)
    with FlopCounterMode(display=False) as counter:
        forward_training_loss(model, inputs, labels, targets, torch.zeros(3), torch.ones(3), settings, None).backward()
    return counter.get_total_flops() / 1e9


class MatrixProduct:
    """A ``size`` x ``size`` matrix product in ``dtype`` on torch's threads, timed in the variants' turns: this
    CPU's rate for it is about the most its convolutions can reach."""

    def __init__(self, dtype: torch.dtype, size: int = 2048) -> None:
        self.a, self.b = torch.randn(size, size, dtype=dtype), torch.randn(size, size, dtype=dtype)
        self.gflop = 2 * size ** 3 / 1e9

    def __call__(self) -> float:
        """One product; its ms."""
        started = time.perf_counter()
        self.a @ self.b
        return 1000 * (time.perf_counter() - started)


def main_run_steps(results_json: Path) -> dict:
    """The main run of ``sanet_quick.json``: its training steps (about: folds split the samples evenly) and
    its epochs' seconds."""
    results = read_json(results_json)
    if results.get("main_run") not in results.get("runs", {}):
        raise SystemExit(f"{results_json}: no main run (a 'main_run' naming one of its 'runs', as sanet eval writes)")
    run = results["runs"][results["main_run"]]
    train = run["settings"]["train"]
    folds = run["settings"]["folds"]
    fit_samples = run["samples"] * (1 - 1 / folds) * (1 - train["validation_fraction"])
    steps = run["folds_run"] * train["max_epochs"] * int(fit_samples // train["batch_size"])
    return {"run": results["main_run"], "steps": steps, "train_seconds": run["train_seconds"],
            "precision": run["settings"]["precision"], "cpu": run.get("cpu")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=40, help="episodes of 12 frames recorded for the batches")
    parser.add_argument("--rounds", type=int, default=6, help="turns of timing, each variant in each")
    parser.add_argument("--steps-per-round", type=int, default=5, help="timed steps per variant and turn")
    parser.add_argument("--main-run", default="docs/results/sanet_quick.json", help="the projection's run")
    parser.add_argument("--json", default="runs/bench/sanet_train_step.json")  # docs/results/ only when asked
    parser.add_argument("--malloc-defaults", action="store_true",
                        help="leave glibc's malloc as it is (sanet train keeps freed memory: kukapick.machine.keep_freed_memory)")
    args = parser.parse_args()
    kept_freed_memory = not args.malloc_defaults and keep_freed_memory()
    main_run = main_run_steps(Path(args.main_run))  # read first: a bad file fails before minutes of timing
    with tempfile.TemporaryDirectory() as folder:
        data = Path(folder)
        record_dataset(data, args.episodes, seed=0, config=RecordingConfig(frames_per_episode=12, dqn_fraction=0.0))
        shards = list_shards(data)
        samples = index_samples(shards)
        streams = {}  # one input cache and stream per preset, shared by its variants
        for preset in dict.fromkeys(preset for _, preset, _, _ in VARIANTS):
            settings = PRESETS[preset]
            cache = InputCache.build(data, shards, samples, settings.frame_hw, settings.crop_hw)
            streams[preset] = CachedStream(cache, np.arange(len(samples)), settings.batch_size, seed=0,
                                           brightness_range=settings.brightness_range, drop_last=True)
        configs = {preset: SANetConfig.for_ablation("none", **PRESETS[preset].model_sizes()) for preset in streams}
        steps = {name: TrainingStep(streams[preset], configs[preset], PRESETS[preset], compiled, precision)
                 for name, preset, compiled, precision in VARIANTS}
        matrix_product = MatrixProduct(torch.bfloat16 if cpu_has_bf16() else torch.float32)
        step_ms = time_variants(steps | {"matrix product": matrix_product}, args.rounds, args.steps_per_round)
        gflop = {preset: step_gflop(streams[preset], configs[preset], PRESETS[preset]) for preset in streams}
    auto = "bfloat16 compiled" if cpu_has_bf16() else "float32 compiled"
    matmul_dtype = matrix_product.a.dtype
    peak_gflops = matrix_product.gflop / step_ms.pop("matrix product") * 1000
    peer = VARIANTS[0][0]
    variant_gflop = {name: gflop[preset] for name, preset, _, _ in VARIANTS}
    for name, ms in step_ms.items():
        rate = variant_gflop[name] / ms * 1000
        print(f"{name:20s} {ms:6.0f} ms a step ({step_ms[peer] / ms:.2f}x the eager float32 step's speed), "
              f"{variant_gflop[name]:.1f} GFLOP: {rate:.0f} GFLOP/s, {100 * rate / peak_gflops:.0f}% of the matrix product's")
    print(f"{str(matmul_dtype).removeprefix('torch.')} matrix product 2048 x 2048: {peak_gflops:.0f} GFLOP/s")
    projected_s = main_run["steps"] * step_ms[auto] / 1000
    fast = next(name for name, preset, _, _ in VARIANTS if preset == "fast")
    projected_fast_s = main_run["steps"] * step_ms[fast] / 1000  # the same epochs, batch size
    print(f"CPU: {cpu_model()}, bfloat16 instructions: {'yes' if cpu_has_bf16() else 'no'} "
          f"(--precision auto takes {auto.split()[0]}), {torch.get_num_threads()} torch threads, "
          f"freed memory {'kept' if kept_freed_memory else 'returned (malloc defaults)'}")
    print(f"{main_run['run']}: about {main_run['steps']} training steps, {projected_s / 60:.0f} min here at "
          f"{step_ms[auto]:.0f} ms; its epochs took {main_run['train_seconds'] / 60:.0f} min "
          f"({1000 * main_run['train_seconds'] / main_run['steps']:.0f} ms a step, validation included) in {main_run['precision']}")
    print(f"with --preset fast: {projected_fast_s / 60:.0f} min here")
    floor_s = main_run["steps"] * gflop["quick"] / peak_gflops
    print(f"at the matrix product's rate the quick preset's steps would take at least {floor_s / 60:.0f} min here")
    write_json_atomic(Path(args.json), {
        "cpu": cpu_model(), "bf16_instructions": cpu_has_bf16(), "threads": torch.get_num_threads(),
        "kept_freed_memory": kept_freed_memory,
        "episodes": args.episodes, "samples": len(samples), "steps_timed": args.rounds * args.steps_per_round, "ms_per_step": step_ms, "peer": peer,
        "auto": auto, "main_run": main_run, "projected_train_seconds": projected_s,
        "projected_fast_train_seconds": projected_fast_s, "gflop_per_step": gflop,
        "matmul_dtype": str(matmul_dtype).removeprefix("torch."), "matmul_gflops": peak_gflops,
        "floor_train_seconds": floor_s})
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()

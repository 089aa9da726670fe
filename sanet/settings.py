"""The choices of the ``kukapick sanet`` commands: ablations, test-set conditions, training presets and
precisions. Kept free of torch and PyBullet imports, so that building the CLI's parser (every
``kukapick`` command does) stays fast."""

from __future__ import annotations

from dataclasses import dataclass

#: The frame gaps g of a sample's triple t-2g, t-g, t (frames), as in the thesis.
GAP_RANGE = (2, 6)
#: ``kukapick sanet train --ablation``: the thesis's four (Tables 4.7-4.10) and one per addition to it
#: (:class:`kukapick.sanet.model.SANetConfig.for_ablation`).
ABLATIONS = ("none", "no_relative_xy", "theta_frame_t_only", "rgb_only", "no_detection", "no_box_geometry",
             "no_point_votes", "no_vote_heading")
#: ``kukapick sanet dataset --condition``: the robustness sets of the thesis's Tables 4.5 and 4.6.
CONDITIONS = ("normal", "distractor", "occlusion", "dim")
#: How a ``distractor`` set's look-alike lies (its ``dataset.json`` records this): sets recorded before it was
#: placed so had it 7-33 cm above the tray floor, floating (or falling, in the episodes the DQN drives); a set
#: recorded with an earlier placement is not resumed with this one, and the report tells such sets apart.
DISTRACTOR_PLACEMENT = ("static, its visual shapes lowered onto the table or tray, clear of the duck and the ball;"
                        " out of the scene while each reset settles them")

#: The approach axis's loss weight. The MSE of a unit vector is small (10 degrees off: 0.01): at weight 1
#: the axis came out 10.6 degrees off on average (fold 1 of 3000 episodes of 12 frames), at 100 5.6
#: degrees. The heading features it trains are shared by the theta, action and state heads and the vote
#: branch; over the 5 folds of 3000 episodes, as trained, theta rose from 98.9 to 99.4 and action from
#: 98.5 to 98.8, X, Y and Z stayed within 0.3 points (``docs/RESULTS.md``).
APPROACH_AXIS_WEIGHT = 100.0
#: The TCP losses are linear beyond this error (cm). At 1 cm the gradient of a 5 mm error is half that of
#: a 2 cm one; at 1 mm, over the 5 folds of 3000 episodes, the voted TCP's mean error fell from 8.1 / 7.6
#: / 9.3 to 7.9 / 7.5 / 9.1 mm (x, y, z) and held-out X, Y, Z (each fold's vote
#: sharpness calibrated, ``docs/results/sanet_ablations.json``) rose from 94.8 / 91.2 / 90.7 to 95.1 / 91.4 / 91.1.
TCP_HUBER_BETA_CM = 0.1


@dataclass(frozen=True)
class TrainPreset:
    """Input sizes (pixels) and optimisation settings of one training run."""

    frame_hw: tuple[int, int]
    crop_hw: tuple[int, int]
    batch_size: int
    lr: float
    max_epochs: int
    patience: int = 5  # the thesis's early stopping: 5 epochs without a better validation loss
    validation_fraction: float = 0.1
    #: Training samples' RGB is scaled by a factor drawn from this range, so that dimmer light than
    #: the recording's is not new to the net (the ``dim`` test set halves the light).
    brightness_range: tuple[float, float] | None = (0.5, 1.1)
    #: This share of the training samples is taken with the gripper half-occluded as in the
    #: ``occlusion`` test set (:func:`~kukapick.sanet.inputs.occluded_frames`); 0 turns it off.
    occlusion_fraction: float = 0.0
    approach_axis_weight: float = APPROACH_AXIS_WEIGHT
    #: Where the voted TCP's losses turn from quadratic to linear, in cm
    #: (:func:`kukapick.sanet.train.sanet_loss`).
    tcp_huber_beta_cm: float = TCP_HUBER_BETA_CM
    #: Channels of the vote branch's convolutions (:class:`kukapick.sanet.model.PointVotes`).
    vote_channels: int = 32

    def model_sizes(self) -> dict:
        """The :class:`kukapick.sanet.model.SANetConfig` fields this preset sets."""
        return {"frame_hw": self.frame_hw, "crop_hw": self.crop_hw, "vote_channels": self.vote_channels}


#: ``quick`` halves the crop (75 x 50): the gripper's buffered box spans about 70 x 80 px (width x height) of the
#: quick set's 320 x 240 observer frames and 95 x 105 at 480 x 360, so the thesis's 150 x 100 would only upsample
#: it, at twice the cost. ``full`` is the thesis's crop on a 240 x 320 input frame. ``quick``'s 6 epochs are sized
#: for the quick set, 6000 episodes of 12 frames: with each training step compiled
#: (:func:`kukapick.sanet.train.compiled_training_loss`) and its batches converted and brightened in torch, an
#: epoch's steps over it took 66 s on this 2-core CPU, and the whole ``sanet train`` command of 5 folds 38 minutes
#: (its input cache built beforehand, which takes about 6 minutes more); later the same machine ran about 1.5 times
#: slower (the same code's epoch 94 s with ``--max-epochs 2``), and the command took 57 min 21 s (53 min 34 s of it
#: in the epochs: the main table). Both were CPUs with bfloat16 instructions; on one without them (an AVX-512 Xeon
#: at 2.0 GHz, float32) a step took about twice as long, and the same steps would take about 100-120 minutes
#: (``benchmarks/sanet_train_step.py``); the main command's epochs took 133 minutes there and 93 on an AMD EPYC
#: without them (the reruns in ``docs/RESULTS.md``). Trained up to 10 epochs instead (``--max-epochs 10``, 85
#: minutes), the same 5 folds scored X / Y / Z 97.65 / 95.65 / 95.63 against 97.16 / 94.81 / 95.30, beyond the
#: thesis's X and Y but not its Z (``docs/RESULTS.md``); the preset keeps 6 for the 45-minute goal, which 6 miss
#: too on those CPUs, but not on an AMD EPYC of family 26 with AVX512-BF16, where in bfloat16 the 5 folds took 37 min
#: 27 s, the input cache's build included (two commands: fold 1, then the rest), and scored 97.19 / 95.03 / 94.93. At
#: the same number of steps, twice the episodes beat twice the epochs: over the 5 folds, 6000 episodes at 6 epochs
#: against 3000 at 12 (both with the dense vote loss of the time), X / Y / Z / action (calibrated, as the
#: main table) 97.1 / 94.7 / 95.1 / 99.4 against 96.6 / 94.8 / 94.4 / 98.9 (``docs/RESULTS.md``); on 500 new
#: episodes (``kukapick sanet dataset --out test_normal500 --episodes 500 --frames 12 --seed 5``, then ``sanet eval
#: --run RUN --test-data test_normal500``), fold 1's models 97.7 / 91.9 / 94.0 / 99.4 against 97.1 / 93.7 / 94.3 /
#: 98.8. Doubling again does not pay: fold 1 of 12000 episodes at 3 epochs against 6000 at 6, on one CPU in
#: bfloat16, X / Y / Z 96.52 / 94.00 / 94.78 against 97.29 / 95.10 / 95.36, its epochs 1.7 times as long (its 25.5 GB
#: input cache does not fit in that machine's 24 GiB of memory; ``docs/RESULTS.md``). What does pay, beyond the
#: 45 minutes: 12000 episodes with ``--frame-size 80x60 --max-epochs 8`` (its input cache 13.4 GB, which fits) reached
#: the thesis's figures on every head over the 5 folds, X / Y / Z 97.66 / 96.16 / 96.58, in 88 min 16 s on that AMD EPYC
#: in bfloat16 (``docs/RESULTS.md``). On 3000 episodes, fold 1 at 8,
#: 10 and 12 epochs had scored X / Y / Z 97.5 / 93.9 / 95.0, 97.9 / 94.8 / 94.9
#: and 97.8 / 94.9 / 94.8: more epochs gave less each time. Its learning rate (chosen at 8 epochs) is the one of
#: 1e-3, 2e-3, 3e-3, 5e-3, 8e-3 and 1.5e-2 that scored best on fold 1's validation slice (``--lr``; the test fold
#: played no part; X, Y, Z once calibrated): at 1e-3 the net underfit in 8 epochs (fold 1's validation loss still
#: fell from 4.55 to 4.33 in the last epoch). Over the 5 folds, 8e-3 against 1e-3 (vote branch dilated 2 and 4): the
#: voted TCP's held-out error 6.6 / 6.4 / 7.8 mm (x, y, z) against 7.9 / 7.5 / 9.1, X / Y / Z (calibrated) 95.5 /
#: 93.2 / 93.1 against 95.1 / 91.4 / 91.1. At 1.5e-2 the action head lost 3 points on fold 1 (``docs/RESULTS.md``,
#: the ablation tables). ``fast`` is ``quick`` at about half the compute a step: the masked frame at 80 x 60 (the
#: bottom stream's first convolution and pool, over a 160 x 120 frame that is mostly masked to zeros, are the net's
#: largest layers) and the vote branch 16 channels wide (``benchmarks/sanet_train_step.py`` times both presets'
#: steps). On the first 3000 episodes of the quick set (folds 1 and 2, ``--only-folds 2``, on an AVX-512 Xeon
#: without bfloat16 instructions) its epochs took 18.7 against 37.8 minutes, and it scored X / Y / Z / theta /
#: action 95.37 / 93.05 / 91.62 / 99.67 / 98.65 against 96.20 / 93.39 / 92.50 / 99.67 / 99.02 (``docs/RESULTS.md``):
#: twice the speed for about a point of X and Z. Trained to 10 epochs instead (``--max-epochs 10``), its fold 1
#: scored X / Y / Z (calibrated) 96.60 / 93.84 / 93.99 against quick's 97.06 / 93.01 / 93.73 at 6, in 826 against
#: 1159 s of epochs. Its loss is the narrower vote branch's: the quick preset with the masked frame alone at 80 x 60
#: (``--frame-size 80x60``) scored 96.03 / 93.48 / 93.14 / 99.50 / 98.52 on the same folds, within their spread of
#: quick's. On one day, with freed memory kept, a fold's epochs took about 530 s so (its second; its first, 630 s,
#: included compiling its step) against quick's 735 and fast's 402. Over the 5 folds of the quick set
#: (``--frame-size 80x60``, float32 on that Xeon) it scored X / Y / Z / theta / action 97.17 / 94.93 / 94.80 / 99.83
#: / 99.31 against 97.31 / 95.02 / 94.83 / 99.80 / 99.32 for quick on the same CPU in the same precision, its epochs
#: 83 against 133 minutes (``docs/RESULTS.md``): quick keeps its 160 x 120 frame only because its published figures
#: were measured with it.
PRESETS = {
    "quick": TrainPreset(frame_hw=(120, 160), crop_hw=(75, 50), batch_size=32, lr=8e-3, max_epochs=6),
    "fast": TrainPreset(frame_hw=(60, 80), crop_hw=(75, 50), batch_size=32, lr=8e-3, max_epochs=6, vote_channels=16),
    "full": TrainPreset(frame_hw=(240, 320), crop_hw=(150, 100), batch_size=64, lr=5e-4, max_epochs=60),
}

#: ``kukapick sanet train --precision``: see :func:`kukapick.sanet.train.autocast_dtype`.
PRECISIONS = ("auto", "bf16", "fp32")


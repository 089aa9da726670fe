"""SA-Net's phase II in PyTorch: the two-stream network of the thesis (section 3.3.2, Tables 3.1, 3.2).

Bottom stream: the masked full RGB-D frame at time t -> five convolutions and three average pools ->
``fc_b_1`` (128) -> ``fc_b_2`` (64) -> ``fc_b_3`` (32), plus the *intercept branch* ``fc_b_4`` (64) ->
``fc_b_5`` (32), which regresses the gripper's position relative to the camera in metres (an
auxiliary target; the thesis: "learns the relative distance from the observer and the object for
each of the coordinates and can be negative"). X, Y and Z are read from ``fc_b_3`` joined with
``fc_b_5``.

Top stream: the three RGB-D crops t-2, t-1, t -> time-distributed convolutions (CNN1, CNN2, pool,
CNN3) -> two ConvLSTM layers (20 filters each) -> flattened -> action. A second time-distributed
branch gives per-frame heading features; theta is read from those of all three frames (frame t
only in the ``theta_frame_t_only`` ablation), and frame t's features also regress the gripper's unit
approach axis (an auxiliary target: the heading class is coarse, while where the TCP lies beyond
the gripper's box depends on the exact axis). The streams share features: the action and theta heads
also see the bottom stream's ``fc_b_3``, and the state heads see the top stream's heading features
of frame t (where the fingertips lie within the gripper's box depends on which way it points).

Two additions to the thesis, both so that the box's place in the frame, from which X, Y and Z are
read, does not have to be inferred from pooled edges on this CPU's budget of a few epochs: the
masked frame carries two coordinate channels (pixel column and row, inside the box only; see
:func:`kukapick.sanet.inputs.make_inputs`), and the *box branch* (two dense layers of 32) reads
phase I's box geometry (:func:`kukapick.sanet.inputs.box_geometry`: centre, size, two depth
percentiles, and the extent of the gripper's surface back-projected into world metres) into the
intercept branch and the state heads. The ``no_box_geometry`` ablation drops it; beside the vote
branch it adds little: on fold 1 of 6000 episodes of 12 frames (both with the dense vote loss of the time)
X, Y, Z came out within 0.3 points of the full model's, as trained and with the vote sharpness calibrated as
in the main table (``docs/RESULTS.md``'s ablation table, ``docs/results/sanet_ablations.json``).

A third addition, for the precision the grid cells need (the thesis's 95% on 9 cm cells means the
TCP to about 4 mm): the *vote branch* (:class:`PointVotes`) looks at frame t's crop with the world
points its depth back-projects to, lets every pixel vote for the TCP (its point plus a learned
offset) and adds the X, Y, Z logits of the voted TCP's cell to the state heads'. Where the TCP lies
from a pixel depends on the whole gripper's pose, which a pixel's neighbourhood does not show, so the
branch is conditioned on the top stream's heading features of frame t (``vote_heading``) and its
dilated convolutions let every pixel see about the whole crop (``vote_dilations``). The ``no_point_votes``
ablation drops the branch; so does ``rgb_only`` (the points are the depth), which also keeps only the
box's centre and size of the box branch's numbers (``depth_free_box``); ``no_vote_heading`` keeps
it without the heading features.

Where the sizes differ from the thesis, and why: the thesis's frame is 640 x 480 and every layer
strides by 3; our frame is 160 x 120 (a quarter in each direction; the observer renders at 320 x 240
and SA-Net's input is half that), so the strides after the first layers are 2 or 1 and the later
convolutions are padded, otherwise the map would vanish before CNN5. The crops are 150 x 100
(height x width) as in the thesis in the ``full`` preset and half that in ``quick`` and ``fast``
(:data:`kukapick.sanet.settings.PRESETS`); ``Timedistributed_CNN3`` keeps stride 1 and the ConvLSTMs
stride 1 for the same reason (the map is 12 x 8 by then, 6 x 4 from the half-size crops). Depths (32 channels, 20 LSTM filters), kernel shapes
((3, 9) and (3, 3)) and the fully connected widths are the thesis's.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn

from kukapick.sanet.inputs import BOX_GEOMETRY_SIZE, BOX_PLACE_SIZE
from kukapick.sanet.labels import GRID, NUM_CLASSES
from kukapick.sanet.settings import ABLATIONS, PRESETS

#: The vote branch's offsets reach at most this far (m) from the surface point that casts them.
VOTE_REACH_M = 0.25


@dataclass(frozen=True)
class SANetConfig:
    """Input sizes (pixels) and the ablation switches of :class:`SANet`; by default the ``quick``
    preset's network (:data:`kukapick.sanet.settings.PRESETS`)."""

    frame_hw: tuple[int, int] = PRESETS["quick"].frame_hw
    crop_hw: tuple[int, int] = PRESETS["quick"].crop_hw
    use_depth: bool = True
    #: Phase I crops around the gripper and masks the frame to it; off, the inputs are whole frames (the
    #: ``no_detection`` ablation: its inputs change, not the net; :func:`kukapick.sanet.inputs.make_inputs`).
    detection: bool = True
    relative_xy_branch: bool = True
    temporal_theta: bool = True
    box_geometry: bool = True
    #: Without depth, the box branch reads only the box's centre and size (:data:`BOX_PLACE_SIZE`); the
    #: other numbers come from the depth. Runs saved before this switch fed it them all, depth or not.
    depth_free_box: bool = True
    point_votes: bool = True
    #: The vote branch sees the top stream's heading features of frame t (:class:`PointVotes`).
    vote_heading: bool = True
    #: The vote branch's cell-logit sharpness at the start of training (learned; see :meth:`PointVotes.cell_logits`).
    vote_sharpness: float = 4.0
    #: Channels of the vote branch's convolutions (:class:`PointVotes`; 64 doubles a training step's time).
    vote_channels: int = PRESETS["quick"].vote_channels
    #: Dilations of the vote branch's dilated convolutions, in order (:class:`PointVotes`).
    vote_dilations: tuple[int, ...] = (2, 4, 8)

    @property
    def in_channels(self) -> int:
        return 4 if self.use_depth else 3

    @property
    def box_geometry_size(self) -> int:
        """How many of :func:`~kukapick.sanet.inputs.box_geometry`'s numbers the box branch reads."""
        return BOX_GEOMETRY_SIZE if self.use_depth or not self.depth_free_box else BOX_PLACE_SIZE

    @classmethod
    def for_ablation(cls, ablation: str, **sizes) -> SANetConfig:
        """The configuration of one of :data:`ABLATIONS` (``rgb_only`` also drops the vote branch, whose
        points come from the depth, and the box numbers that come from the depth)."""
        if ablation not in ABLATIONS:
            raise ValueError(f"ablation must be one of {ABLATIONS}, got {ablation!r}")
        return cls(**sizes, use_depth=ablation != "rgb_only", detection=ablation != "no_detection",
                   relative_xy_branch=ablation != "no_relative_xy",
                   temporal_theta=ablation != "theta_frame_t_only", box_geometry=ablation != "no_box_geometry",
                   point_votes=ablation not in ("no_point_votes", "rgb_only"),
                   vote_heading=ablation != "no_vote_heading")

    def to_dict(self) -> dict:
        return asdict(self)


class ConvLSTMCell(nn.Module):
    """One ConvLSTM step (Shi et al. 2015): gates from a single convolution over ``[x, h]``.

    ``i, f, o = sigmoid(.)``, ``g = tanh(.)``, ``c' = f * c + i * g``, ``h' = o * tanh(c')``.
    The convolution's output channels are ordered i, f, o, g (``hidden_channels`` each).
    """

    def __init__(self, in_channels: int, hidden_channels: int, kernel_size: int = 3) -> None:
        super().__init__()
        self.hidden_channels = hidden_channels
        self.gates = nn.Conv2d(in_channels + hidden_channels, 4 * hidden_channels, kernel_size,
                               padding=kernel_size // 2)

    def forward(self, x: torch.Tensor, state: tuple[torch.Tensor, torch.Tensor] | None = None
                ) -> tuple[torch.Tensor, torch.Tensor]:
        if state is None:
            zeros = x.new_zeros(x.shape[0], self.hidden_channels, *x.shape[2:])
            state = (zeros, zeros)
        h, c = state
        i, f, o, g = torch.split(self.gates(torch.cat([x, h], dim=1)), self.hidden_channels, dim=1)
        c_next = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
        h_next = torch.sigmoid(o) * torch.tanh(c_next)
        return h_next, c_next


class ConvLSTM(nn.Module):
    """A ConvLSTM layer over a sequence ``(batch, time, channels, H, W)``; returns every step's h."""

    def __init__(self, in_channels: int, hidden_channels: int, kernel_size: int = 3) -> None:
        super().__init__()
        self.cell = ConvLSTMCell(in_channels, hidden_channels, kernel_size)

    def forward(self, sequence: torch.Tensor) -> torch.Tensor:
        state = None
        outputs = []
        for step in range(sequence.shape[1]):
            state = self.cell(sequence[:, step], state)
            outputs.append(state[0])
        return torch.stack(outputs, dim=1)


def _conv(in_channels: int, out_channels: int, kernel: tuple[int, int], stride: int, dilation: int = 1
          ) -> nn.Sequential:
    padding = (dilation * (kernel[0] // 2), dilation * (kernel[1] // 2))
    return nn.Sequential(nn.Conv2d(in_channels, out_channels, kernel, stride, padding, dilation),
                         nn.BatchNorm2d(out_channels), nn.ReLU(inplace=True))


def _flat_size(module: nn.Module, channels: int, hw: tuple[int, int]) -> int:
    with torch.no_grad():
        return int(module(torch.zeros(1, channels, *hw)).flatten(1).shape[1])


class PointVotes(nn.Module):
    """The vote branch: where the tool centre point is (world m), from frame t's crop and its points.

    A strided convolution, ``dilations`` dilated ones (for a wider view at the same cost) and a 1 x 1
    convolution, ``channels`` wide, over the crop's RGB-D and its surface points
    (:func:`kukapick.sanet.inputs.surface_points`) give, at half the crop's size, a weight and an offset
    (at most :data:`VOTE_REACH_M`) per pixel; each pixel votes for its point plus its offset, and the
    TCP is the softmax-weighted mean of the votes. A weighted mean of surface points keeps the depth's
    precision, which pooled features lose; the offsets reach the TCP between the fingers, which no pixel
    sees (``kukapick sanet eval`` prints the voted TCP's error). ``cell_logits`` turns the TCP into X,
    Y, Z logits: minus the squared distance (in cells) to each cell's centre, times a learned sharpness
    per axis, which starts at ``sharpness`` (SA-Net's ``SANetConfig.vote_sharpness``, 4) and barely
    moves in a run's few thousand steps. The state heads learn only a residual to these logits. Started at 20, the residual learns otherwise and the held-out X, Y, Z come out
    no better (``docs/RESULTS.md``), so training chooses it per axis once the weights are fixed
    (:func:`kukapick.sanet.train.calibrate_vote_sharpness`).

    With ``context_size``, a context vector (SA-Net gives the top stream's heading features of frame t)
    scales and shifts each channel of the dilated convolutions' inputs (FiLM, Perez et al.
    2018): the offset from a pixel to the TCP depends on the gripper's whole pose, and with that
    context X, Y and Z gained 1.6-4.2 points each on fold 1 of 3000 episodes of 12 frames (8 epochs,
    dilations 2 and 4, against either of two full-model runs so trained) and 0.6-2.2 on fold 1 of 6000
    (both with the dense vote loss of the time; ``--ablation no_vote_heading`` in ``docs/RESULTS.md``'s
    ablation tables, as trained). The modulation starts at zero, so an untrained branch
    votes as it would without it. For the same reason each vote sees about the whole crop: the third
    dilated convolution (dilation 8) widens a vote's view from 27 to 59 of the crop's pixels, and on
    fold 1 of 3000 episodes of 12 frames it cut the voted TCP's held-out error from 6.0 / 6.0 / 8.0 mm to
    5.2 / 5.4 / 5.9 (x, y, z; ``kukapick sanet eval --run`` prints them) and the validation loss (``result.json``)
    from 3.93 to 3.44, for 9-22 % more time per fold ("its vote branch dilated 2 and 4" in
    ``docs/RESULTS.md``). Twice the channels (64) gained less with dilations 2 and 4 (5.4 / 5.8 / 6.6
    mm) and, with the third dilation as well, halved the training steps' speed.

    The votes and their weights are computed, and tallied, in float32 whatever autocast computes the
    convolutions in (bfloat16 keeps 8 bits of mantissa: millimetres at a metre). Only their weighted
    mean is trained. Pulling every single vote within reach towards the TCP as well (a dense vote loss,
    as VoteNet and PVN3D supervise their votes) was part of the design until, over the 5 folds of 6000
    episodes of 12 frames, training without it scored X / Y / Z 97.16 / 94.81 / 95.30 against 97.12 /
    94.73 / 95.07 (action 99.27 against 99.36), its voted TCP off by 4.3 / 4.6 / 5.1 mm against 4.5 /
    4.7 / 5.4, so it was dropped (``docs/RESULTS.md``).
    """

    def __init__(self, in_channels: int, context_size: int = 0, sharpness: float = 4.0, channels: int = 32,
                 dilations: Sequence[int] = (2, 4, 8)) -> None:
        super().__init__()
        self.features = nn.Sequential(_conv(in_channels + 3, channels, (3, 3), 2),
                                      *(_conv(channels, channels, (3, 3), 1, dilation=d) for d in dilations),
                                      nn.Conv2d(channels, 4, 1))
        self.film = None
        if context_size:  # (scale, shift) per channel of each dilated convolution
            self.film = nn.Linear(context_size, len(dilations) * 2 * channels)
            nn.init.zeros_(self.film.weight)
            nn.init.zeros_(self.film.bias)
        self.register_buffer("grid_low_m", torch.tensor(GRID.low_m, dtype=torch.float32))
        self.register_buffer("cell_size_m", torch.tensor(GRID.cell_size_m, dtype=torch.float32))
        self.register_buffer("grid_centre_m", torch.tensor((np.array(GRID.low_m) + GRID.high_m) / 2, dtype=torch.float32))
        self.sharpness = nn.Parameter(torch.full((3,), float(sharpness)))

    def forward(self, crop: torch.Tensor, points_m: torch.Tensor, context: torch.Tensor | None = None) -> torch.Tensor:
        """``crop (B, C, h, w)``, ``points_m (B, 3, h, w)`` and, with ``context_size``, ``context
        (B, context_size)`` -> the TCP ``(B, 3)`` in world metres."""
        centred = (points_m - self.grid_centre_m[:, None, None]) / self.cell_size_m[:, None, None]
        hidden = self.features[0](torch.cat([crop, centred], dim=1))
        dilated = self.features[1:-1]
        film = None if self.film is None else self.film(context).unflatten(1, (len(dilated), 2, hidden.shape[1], 1, 1))
        for step, conv in enumerate(dilated):
            if film is not None:
                hidden = hidden * (1 + film[:, step, 0]) + film[:, step, 1]
            hidden = conv(hidden)
        out = self.features[-1](hidden).float()  # the votes and their weights in float32 (tallied below)
        points = nn.functional.interpolate(points_m, size=out.shape[2:], mode="nearest")
        votes = (points + VOTE_REACH_M * torch.tanh(out[:, 1:])).flatten(2)
        weights = torch.softmax(out[:, 0].flatten(1), dim=1)
        with torch.autocast(votes.device.type, enabled=False):  # bfloat16 would round metres to millimetres
            return torch.einsum("bn,bcn->bc", weights, votes)

    def cell_logits(self, tcp_m: torch.Tensor) -> dict[str, torch.Tensor]:
        """X, Y, Z logits ``(B, cells)`` from the TCP ``(B, 3)``: the nearest cell centre scores highest."""
        position = (tcp_m - self.grid_low_m) / self.cell_size_m - 0.5  # in cells, 0 at the first centre
        logits = {}
        for axis, name in enumerate(("x", "y", "z")):
            centres = torch.arange(GRID.cells[axis], dtype=tcp_m.dtype, device=tcp_m.device)
            logits[name] = -self.sharpness[axis] * (position[:, axis:axis + 1] - centres) ** 2
        return logits


class SANet(nn.Module):
    """Two-stream SA-Net. ``forward(frame, crops, box_geometry, points)`` with ``frame (B, C + 2, H, W)``,
    ``crops (B, 3, C, h, w)`` (frames t-2, t-1, t), ``box_geometry (B, BOX_GEOMETRY_SIZE)`` and
    ``points (B, 3, h, w)`` (frame t's crop in world metres) returns a dict of logits per head in
    :data:`~kukapick.sanet.labels.HEAD_NAMES`, ``approach_axis`` (B, 3), when the intercept branch is
    on ``relative_xyz`` (B, 3), and when the vote branch is on ``tcp_m`` (B, 3).
    """

    def __init__(self, config: SANetConfig = SANetConfig()) -> None:
        super().__init__()
        self.config = config
        channels = config.in_channels
        k39 = (3, 9)
        self.bottom = nn.Sequential(
            _conv(channels + 2, 32, k39, 2),       # state_CNN1 (+2: the coordinate channels)
            nn.AvgPool2d(4, 3),                    # state_pool1
            _conv(32, 32, k39, 1),                 # state_CNN2
            _conv(32, 32, k39, 2),                 # state_CNN3
            nn.AvgPool2d(2, 2),                    # state_pool2
            _conv(32, 32, k39, 1),                 # state_CNN4
            _conv(32, 32, k39, 1),                 # state_CNN5
            nn.AvgPool2d(2, 2),                    # state_pool3
            nn.Flatten(),
        )
        bottom_flat = _flat_size(self.bottom, channels + 2, config.frame_hw)
        self.fc_b_1 = nn.Sequential(nn.Linear(bottom_flat, 128), nn.ReLU(inplace=True))
        self.fc_b_23 = nn.Sequential(nn.Linear(128, 64), nn.ReLU(inplace=True), nn.Linear(64, 32), nn.ReLU(inplace=True))
        state_width = 32 + 32  # fc_b_3 and the top stream's heading features of frame t (shared)
        box_width = 0
        if config.box_geometry:
            self.box_branch = nn.Sequential(nn.Linear(config.box_geometry_size, 32), nn.ReLU(inplace=True),
                                            nn.Linear(32, 32), nn.ReLU(inplace=True))
            box_width = 32
            state_width += box_width
        if config.relative_xy_branch:
            self.fc_b_45 = nn.Sequential(nn.Linear(128 + box_width, 64), nn.ReLU(inplace=True),
                                         nn.Linear(64, 32), nn.ReLU(inplace=True))
            self.relative_xyz = nn.Linear(32, 3)
            state_width += 32
        self.state_heads = nn.ModuleDict({name: nn.Linear(state_width, NUM_CLASSES[name]) for name in ("x", "y", "z")})
        if config.point_votes:
            self.point_votes = PointVotes(channels, context_size=32 if config.vote_heading else 0,
                                          sharpness=config.vote_sharpness, channels=config.vote_channels,
                                          dilations=config.vote_dilations)

        self.time_distributed = nn.Sequential(
            _conv(channels, 32, (3, 3), 2),        # Timedistributed_CNN1
            _conv(32, 32, (3, 3), 2),              # Timedistributed_CNN2
            nn.AvgPool2d(4, 3),                    # Timedistributed_pool1
            _conv(32, 32, k39, 1),                 # Timedistributed_CNN3
        )
        with torch.no_grad():
            td_shape = self.time_distributed(torch.zeros(1, channels, *config.crop_hw)).shape[1:]
        self.conv_lstm1 = ConvLSTM(32, 20)
        self.conv_lstm2 = ConvLSTM(20, 20)
        lstm_flat = 20 * td_shape[1] * td_shape[2]
        self.action_fc = nn.Sequential(nn.Linear(lstm_flat, 64), nn.ReLU(inplace=True))
        self.action_head = nn.Linear(64 + 32, NUM_CLASSES["action"])
        self.theta_branch = nn.Sequential(  # the second time-distributed branch, per frame
            _conv(32, 16, (3, 3), 2), nn.AdaptiveAvgPool2d((2, 2)), nn.Flatten(),
            nn.Linear(64, 32), nn.ReLU(inplace=True),
        )
        self.approach_axis = nn.Linear(32, 3)
        theta_frames = 3 if config.temporal_theta else 1
        self.theta_head = nn.Linear(32 * theta_frames + 32, NUM_CLASSES["theta"])

    def forward(self, frame: torch.Tensor, crops: torch.Tensor, box_geometry: torch.Tensor,
                points: torch.Tensor) -> dict[str, torch.Tensor]:
        batch, steps = crops.shape[:2]
        features = self.fc_b_1(self.bottom(frame))
        shared = self.fc_b_23(features)
        state_features = [shared]
        out: dict[str, torch.Tensor] = {}
        if self.config.box_geometry:
            box_features = self.box_branch(box_geometry[:, :self.config.box_geometry_size])
            state_features.append(box_features)
            features = torch.cat([features, box_features], dim=1)
        if self.config.relative_xy_branch:
            intercept = self.fc_b_45(features)
            out["relative_xyz"] = self.relative_xyz(intercept)
            state_features.append(intercept)
        per_frame = self.time_distributed(crops.flatten(0, 1))                # (B*T, 32, h, w)
        sequence = per_frame.unflatten(0, (batch, steps))
        memory = self.conv_lstm2(self.conv_lstm1(sequence))[:, -1]            # h of the last step
        out["action"] = self.action_head(torch.cat([self.action_fc(memory.flatten(1)), shared], dim=1))
        theta_features = self.theta_branch(per_frame).unflatten(0, (batch, steps))
        # Where the fingertips are relative to the box depends on the heading: the state heads see it.
        heading = theta_features[:, -1]  # frame t's
        state_features.append(heading)
        out["approach_axis"] = self.approach_axis(heading)
        if not self.config.temporal_theta:
            theta_features = theta_features[:, -1:]
        out["theta"] = self.theta_head(torch.cat([theta_features.flatten(1), shared], dim=1))
        state = torch.cat(state_features, dim=1)
        for name, head in self.state_heads.items():
            out[name] = head(state)
        if self.config.point_votes:
            out["tcp_m"] = self.point_votes(crops[:, -1], points, heading if self.config.vote_heading else None)
            for name, logits in self.point_votes.cell_logits(out["tcp_m"]).items():
                out[name] = out[name] + logits
        return out

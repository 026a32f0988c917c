"""The study's three models (STUDY.md), ``torch.nn`` only.

All three share: a backbone giving S × S features at stride 4 (ResNet-50 as in the study, 1024 channels; a tiny
one for CPU tests), then three 1 × 1 convolutions to S × S × 4F: per cell and future step k, the agent's centre
offset (Δx, Δy) from its present centre (BEV metres) and two raw AT/CT scale values (``positive_scale`` makes
them the Laplace diversities b̂ > 0).

- track-free CNN: the (3 + P)-channel uint8 image, scaled to [0, 1];
- track-based CNN: the same net on the (3 + 1 + 2(P − 1))-channel displacement image;
- hybrid CNN-LSTM: the track-free image plus, per agent, an LSTM over its states (oldest to present); the final
  hidden state is written into the cell holding the agent's present centre (cells without an agent: zero) and
  concatenated with the CNN features before the head.

With compact samples (any of the three inputs) the :class:`InputComposer` builds the image on the model's
device from ``map``, the label stack's blocks (and ``box_vectors``), equal to the dense image the reader
would have shipped.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from lyftprep.features.label_blocks import BLOCK_PX, block_grid

INPUT_KINDS = ("trackfree", "trackbased", "hybrid")
BACKBONES = ("resnet50", "tiny")
OUTPUT_STRIDE = 4
_INV_255 = np.float32(1.0 / 255.0)  # the reader's constant: map / 255 as float32 × float32 (bit-equal)


def input_channels(inputs: str, history_steps: int) -> int:
    """Channels of the model's image: 3 + P (track-free, hybrid) or 3 + 1 + 2 (P − 1) (track-based)."""
    return 3 + history_steps if inputs in ("trackfree", "hybrid") else 4 + 2 * (history_steps - 1)


# ---- backbones ---------------------------------------------------------------------------------------------
class Bottleneck(nn.Module):
    """ResNet's 1×1 → 3×3 → 1×1 block (expansion 4), stride on the 3×3 as in torchvision's v1.5."""

    expansion = 4

    def __init__(self, in_ch: int, planes: int, stride: int = 1) -> None:
        super().__init__()
        out_ch = planes * self.expansion
        self.conv1 = nn.Conv2d(in_ch, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, stride=stride, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, out_ch, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(out_ch)
        self.down = None
        if stride != 1 or in_ch != out_ch:
            self.down = nn.Sequential(nn.Conv2d(in_ch, out_ch, 1, stride=stride, bias=False), nn.BatchNorm2d(out_ch))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.bn1(self.conv1(x)))
        y = F.relu(self.bn2(self.conv2(y)))
        y = self.bn3(self.conv3(y))
        return F.relu(y + (x if self.down is None else self.down(x)))


def _stage(in_ch: int, planes: int, blocks: int, stride: int) -> nn.Sequential:
    layers = [Bottleneck(in_ch, planes, stride)]
    layers += [Bottleneck(planes * 4, planes) for _ in range(blocks - 1)]
    return nn.Sequential(*layers)


class ResNet50Backbone(nn.Module):
    """ResNet-50's stem and stages 1-3 (3, 4, 6 bottlenecks; stage 3 is 1024 channels wide, the study's feature
    width), with the stride-8 and stride-16 stages upsampled and added to 1 × 1 projections of the stride-4
    stage, so the output is 1024 × S × S at stride 4 (128 × 128 for a 512² input) with stage-3 context.
    ResNet's stage 4 (2048 channels, stride 32) is left out: the study's features are 1024 wide."""

    def __init__(self, in_channels: int, out_channels: int = 1024) -> None:
        super().__init__()
        self.stem = nn.Sequential(
            nn.Conv2d(in_channels, 64, 7, stride=2, padding=3, bias=False),
            nn.BatchNorm2d(64),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(3, stride=2, padding=1),
        )
        self.layer1 = _stage(64, 64, 3, 1)  # 256 ch, stride 4
        self.layer2 = _stage(256, 128, 4, 2)  # 512 ch, stride 8
        self.layer3 = _stage(512, 256, 6, 2)  # 1024 ch, stride 16
        self.lat1 = nn.Conv2d(256, out_channels, 1)
        self.lat2 = nn.Conv2d(512, out_channels, 1)
        self.lat3 = nn.Conv2d(1024, out_channels, 1)
        self.out_channels = out_channels

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        c1 = self.layer1(self.stem(x))
        c2 = self.layer2(c1)
        c3 = self.layer3(c2)
        p = self.lat2(c2) + F.interpolate(self.lat3(c3), size=c2.shape[-2:], mode="nearest")
        return F.relu(self.lat1(c1) + F.interpolate(p, size=c1.shape[-2:], mode="nearest"))


class _Residual(nn.Module):
    def __init__(self, ch: int, dilation: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(ch, ch, 3, padding=dilation, dilation=dilation, bias=False)
        self.bn1 = nn.BatchNorm2d(ch)
        self.conv2 = nn.Conv2d(ch, ch, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(ch)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.bn1(self.conv1(x)))
        return F.relu(x + self.bn2(self.conv2(y)))


class TinyBackbone(nn.Module):
    """Two stride-2 convolutions to stride 4, then ``blocks`` residual blocks with growing dilation (1, 2, 4, …)
    for context: ~``width``² × 40 weights, for CPU tests and the small study."""

    def __init__(self, in_channels: int, width: int = 32, blocks: int = 2) -> None:
        super().__init__()
        self.stem = nn.Sequential(
            nn.Conv2d(in_channels, width, 3, stride=2, padding=1, bias=False),
            nn.BatchNorm2d(width),
            nn.ReLU(inplace=True),
            nn.Conv2d(width, width, 3, stride=2, padding=1, bias=False),
            nn.BatchNorm2d(width),
            nn.ReLU(inplace=True),
        )
        self.blocks = nn.Sequential(*[_Residual(width, 2**i) for i in range(blocks)])
        self.out_channels = width

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.blocks(self.stem(x))


# ---- compact → dense --------------------------------------------------------------------------------------
def compose_labels(
    label_blocks: torch.Tensor, label_block_numbers: torch.Tensor, shape: tuple[int, int, int]
) -> torch.Tensor:
    """(B, P, H, W) label stacks from their 16 × 16 blocks, on the blocks' device: ``label_blocks`` (B, n, 16, 16)
    at block ``label_block_numbers`` (B, n) (``k × Hb × Wb + block row × Wb + block col``; -1: padding, dropped),
    zero elsewhere. One zero fill and one scatter, straight into the (B, P, H, W) layout (no permuting copy)."""
    p, h, w = shape
    b, n = label_block_numbers.shape
    hb, wb = block_grid(h, w)
    rows = b * p * hb  # block rows of the batch; one more is the padding's scratch row
    canvas = torch.zeros((rows + 1, BLOCK_PX, wb, BLOCK_PX), dtype=label_blocks.dtype, device=label_blocks.device)
    if n:
        numbers = label_block_numbers.to(torch.int64)
        pad = numbers < 0
        base = torch.arange(b, device=numbers.device).unsqueeze(1) * (p * hb * wb)
        flat = torch.where(pad, rows * wb, numbers + base)  # the scratch row's first block for padding
        row, col = torch.div(flat, wb, rounding_mode="floor"), torch.remainder(flat, wb)
        canvas[row.reshape(-1), :, col.reshape(-1)] = label_blocks.reshape(b * n, BLOCK_PX, BLOCK_PX)
    return canvas[:rows].view(b, p, hb * BLOCK_PX, wb * BLOCK_PX)[..., :h, :w]


class InputComposer(nn.Module):
    """The reader's dense ``image`` from the compact form, on the tensors' device, for all three inputs: the
    loader ships the uint8 ``map`` (B, 3, H, W) and the label stacks' non-empty 16 × 16 blocks (``label_blocks``
    (B, n, 16, 16), ``label_block_numbers`` (B, n); plus ``box_vectors`` track-based), ~1 MB a sample, and the
    label stack (:func:`compose_labels`), the occupancy (``labels > 0``) and displacement channels are made here.

    - track-free / hybrid: uint8 (B, 3 + P, H, W): the map, then occupancy at t, t − 1, … as 0/255;
    - track-based: float32 (B, 4 + 2 (P − 1), H, W): map / 255, occupancy at t as 0/1, then for k = 1 … P − 1
      the (dx, dy) channels ``box_vectors[k][labels[k]]`` (one gather per batch).

    Equal, bit for bit, to the reader's dense ``image`` on uint8 and wider labels (tests/torch/test_models.py).
    """

    def __init__(self, inputs: str = "trackbased", history_steps: int = 11) -> None:
        super().__init__()
        if inputs not in INPUT_KINDS:
            raise ValueError(f"inputs={inputs!r}: expected one of {', '.join(INPUT_KINDS)}")
        self.inputs = inputs
        self.history_steps = int(history_steps)

    def forward(
        self,
        map_u8: torch.Tensor,
        label_blocks: torch.Tensor,
        label_block_numbers: torch.Tensor,
        box_vectors: torch.Tensor | None = None,
    ) -> torch.Tensor:
        h, w = map_u8.shape[-2:]
        labels = compose_labels(label_blocks, label_block_numbers, (self.history_steps, h, w))
        if self.inputs == "trackbased":
            if box_vectors is None:
                raise ValueError("the track-based image needs box_vectors")
            if box_vectors.shape[1] != self.history_steps:
                raise ValueError(f"box_vectors have {box_vectors.shape[1]} steps, the composer {self.history_steps}")
            return _displacement_image(map_u8, labels, box_vectors)
        return _occupancy_image(map_u8, labels)


def _occupancy_image(map_u8: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    b, p, h, w = labels.shape
    out = torch.empty((b, 3 + p, h, w), dtype=torch.uint8, device=labels.device)
    out[:, :3] = map_u8
    torch.ne(labels, 0, out=out[:, 3:])  # 0/1 as uint8, then 0/255 in place
    out[:, 3:] *= 255
    return out


def _displacement_image(map_u8: torch.Tensor, labels: torch.Tensor, box_vectors: torch.Tensor) -> torch.Tensor:
    b, p, h, w = labels.shape
    out = torch.empty((b, 4 + 2 * (p - 1), h, w), dtype=torch.float32, device=labels.device)
    out[:, :3] = map_u8.to(torch.float32) * torch.tensor(_INV_255, device=labels.device)
    out[:, 3] = labels[:, 0] != 0
    if p > 1:
        idx = labels[:, 1:].reshape(b, p - 1, h * w).to(torch.int64)
        vec = box_vectors[:, 1:].to(torch.float32)
        dx = torch.gather(vec[..., 0], 2, idx)
        dy = torch.gather(vec[..., 1], 2, idx)
        out[:, 4:] = torch.stack([dx, dy], dim=2).reshape(b, 2 * (p - 1), h, w)
    return out


class DisplacementComposer(InputComposer):
    """The track-based :class:`InputComposer` (the name older code imports)."""

    def __init__(self, history_steps: int = 11) -> None:
        super().__init__("trackbased", history_steps)


# ---- the models -------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ModelSpec:
    """Everything needed to rebuild a model (stored in checkpoints)."""

    inputs: str = "trackfree"
    backbone: str = "tiny"
    history_steps: int = 11
    future_steps: int = 50
    output_grid: int = 128
    width: int = 32  # tiny backbone width
    blocks: int = 2  # tiny backbone residual blocks
    features: int = 1024  # resnet50 output channels
    head_channels: int = 256
    lstm_hidden: int = 64
    state_features: int = 5

    def __post_init__(self) -> None:
        if self.inputs not in INPUT_KINDS:
            raise ValueError(f"inputs={self.inputs!r}: expected one of {', '.join(INPUT_KINDS)}")
        if self.backbone not in BACKBONES:
            raise ValueError(f"backbone={self.backbone!r}: expected one of {', '.join(BACKBONES)}")

    def to_dict(self) -> dict:
        return asdict(self)


class MotionModel(nn.Module):
    """One of the three models; ``forward(batch)`` → (B, F, 4, S, S): per step (Δx, Δy, raw b_AT, raw b_CT)."""

    def __init__(self, spec: ModelSpec) -> None:
        super().__init__()
        self.spec = spec
        in_ch = input_channels(spec.inputs, spec.history_steps)
        if spec.backbone == "resnet50":
            self.backbone = ResNet50Backbone(in_ch, spec.features)
        else:
            self.backbone = TinyBackbone(in_ch, spec.width, spec.blocks)
        feat = self.backbone.out_channels
        self.composer = InputComposer(spec.inputs, spec.history_steps)
        self.lstm = None
        if spec.inputs == "hybrid":
            self.state_in = nn.Linear(spec.state_features + 1, spec.lstm_hidden)
            self.lstm = nn.LSTM(spec.lstm_hidden, spec.lstm_hidden, batch_first=True)
            feat += spec.lstm_hidden
        c = spec.head_channels
        self.head = nn.Sequential(
            nn.Conv2d(feat, c, 1),
            nn.ReLU(inplace=True),
            nn.Conv2d(c, c, 1),
            nn.ReLU(inplace=True),
            nn.Conv2d(c, 4 * spec.future_steps, 1),
        )

    def image(self, batch: dict) -> torch.Tensor:
        """The float32 network input for this model's kind (composing the compact form if that is given)."""
        if "image" in batch:
            img = batch["image"]
        else:
            img = self.composer(
                batch["map"], batch["label_blocks"], batch["label_block_numbers"], batch.get("box_vectors")
            )
        if img.dtype == torch.uint8:
            return img.to(torch.float32) * torch.tensor(_INV_255, device=img.device)
        return img.to(torch.float32)

    def agent_grid(self, batch: dict, s: int, device: torch.device) -> torch.Tensor:
        """(B, hidden, S, S): each cell-owning agent's LSTM embedding at its present cell, zero elsewhere."""
        states = batch["states"].to(device)
        b = states.shape[0]
        grid = torch.zeros((b, self.spec.lstm_hidden, s, s), dtype=torch.float32, device=device)
        owner = batch["agents_mask"].to(device) & (batch["agents_cell_rank"].to(device) == 0)
        if not bool(owner.any()):
            return grid
        avail = batch["states_avail"].to(device)
        x = torch.cat([states, avail.unsqueeze(-1).to(states.dtype)], dim=-1)[owner]  # (N, P, 6), k=0 present
        x = torch.flip(x, dims=[1])  # oldest first, the present last
        _, (h, _) = self.lstm(torch.tanh(self.state_in(x)))
        bi, ai = torch.nonzero(owner, as_tuple=True)
        cell = batch["agents_cell"].to(device)[bi, ai]
        grid[bi, :, cell[:, 0], cell[:, 1]] = h[-1]
        return grid

    def forward(self, batch: dict) -> torch.Tensor:
        x = self.image(batch)
        feats = self.backbone(x)
        s = self.spec.output_grid
        if feats.shape[-1] != s or feats.shape[-2] != s:
            feats = F.adaptive_avg_pool2d(feats, s) if feats.shape[-1] > s else F.interpolate(feats, size=(s, s))
        if self.lstm is not None:
            feats = torch.cat([feats, self.agent_grid(batch, s, feats.device)], dim=1)
        out = self.head(feats)
        return out.view(out.shape[0], self.spec.future_steps, 4, s, s)


def build_model(spec: ModelSpec | dict) -> MotionModel:
    if isinstance(spec, dict):
        spec = ModelSpec(**spec)
    return MotionModel(spec)


def gather_agents(grid: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
    """(B, F, 4, S, S) grid, (B, A, 2) (row, col) cells → (B, A, F, 4): each agent's cell's prediction."""
    b, f, c, s, _ = grid.shape
    flat = grid.reshape(b, f * c, s * s)
    idx = (cells[..., 0].clamp(0, s - 1) * s + cells[..., 1].clamp(0, s - 1)).to(torch.int64)  # (B, A)
    g = torch.gather(flat, 2, idx.unsqueeze(1).expand(b, f * c, idx.shape[1]))  # (B, F*4, A)
    return g.permute(0, 2, 1).reshape(b, idx.shape[1], f, c)


def to_device(batch: dict, device: torch.device | str) -> dict:
    return {k: v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}

"""The needle segmentation network: a small full-resolution U-Net with one output head per slice kind.

Input: ``(N, 1, H, W)`` float32, the slice normalised by :func:`tracker_core.segmentation.normalize.normalize_image`
(robust percentiles → roughly 0..1). Output: ``(N, 2, H, W)`` logits; channel 0 is the ``"axial"`` head (the
needle's cross-section), channel 1 the ``"refined"`` head (the whole needle as a line). H and W must be
multiples of ``2 ** (levels - 1)`` (the segmenter pads to that).

The first level works at full resolution with few channels so that 1–3 px wide artefacts survive (YOLO's
masks are at 1/4 resolution); the deeper levels carry the context.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

#: Output channel of each slice kind.
KIND_CHANNEL: dict[str, int] = {"axial": 0, "refined": 1}
KINDS: tuple[str, ...] = ("axial", "refined")


@dataclass(frozen=True)
class UNetConfig:
    """Architecture hyper-parameters; stored in the weight file so a mismatch is detected on load."""

    channels: tuple[int, ...] = (8, 16, 24, 32)
    """Feature channels per level, full resolution first; ``len(channels)`` levels."""
    in_channels: int = 1
    out_channels: int = 2

    def to_dict(self) -> dict[str, object]:
        d = asdict(self)
        d["channels"] = list(self.channels)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, object]) -> UNetConfig:
        ch = d.get("channels")
        if not isinstance(ch, (list, tuple)) or not ch or not all(isinstance(c, int) and c > 0 for c in ch):
            raise ValueError(f"config 'channels' must be a non-empty list of positive ints, got {ch!r}")
        in_ch, out_ch = d.get("in_channels", 1), d.get("out_channels", 2)
        if not isinstance(in_ch, int) or not isinstance(out_ch, int):
            raise ValueError(f"config in_channels/out_channels must be ints, got {in_ch!r}/{out_ch!r}")
        return cls(channels=tuple(int(c) for c in ch), in_channels=in_ch, out_channels=out_ch)

    @property
    def multiple(self) -> int:
        """Image sides must be a multiple of this."""
        return int(2 ** (len(self.channels) - 1))


def _block(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, padding=1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU(inplace=True),
        nn.Conv2d(c_out, c_out, 3, padding=1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU(inplace=True),
    )


class NeedleUNet(nn.Module):
    """U-Net: conv blocks, max-pool down, transposed-conv up, concatenated skips, 1×1 heads."""

    def __init__(self, config: UNetConfig | None = None) -> None:
        super().__init__()
        self.config = config or UNetConfig()
        ch = self.config.channels
        self.down = nn.ModuleList()
        c_prev = self.config.in_channels
        for c in ch:
            self.down.append(_block(c_prev, c))
            c_prev = c
        self.pool = nn.MaxPool2d(2)
        self.up = nn.ModuleList()
        self.dec = nn.ModuleList()
        for lvl in range(len(ch) - 1, 0, -1):
            self.up.append(nn.ConvTranspose2d(ch[lvl], ch[lvl - 1], 2, stride=2))
            self.dec.append(_block(2 * ch[lvl - 1], ch[lvl - 1]))
        self.head = nn.Conv2d(ch[0], self.config.out_channels, 1)

    def encode(self, x: torch.Tensor) -> list[torch.Tensor]:
        """The encoder's output at every level, full resolution first; the last is the bottom, which the first
        decoder block up-samples."""
        feats: list[torch.Tensor] = []
        for i, blk in enumerate(self.down):
            if i > 0:
                x = self.pool(x)
            x = blk(x)
            feats.append(x)
        return feats

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skips = self.encode(x)
        x = skips.pop()
        for up, dec in zip(self.up, self.dec, strict=True):
            x = up(x)
            x = dec(torch.cat([x, skips.pop()], dim=1))
        out: torch.Tensor = self.head(x)
        return out


def count_parameters(model: nn.Module) -> int:
    return int(sum(p.numel() for p in model.parameters()))

"""Grow a trained :class:`~tracker_core.segmentation.model.NeedleUNet` by one level at the bottom, keeping what it
computes.

A deeper level doubles the network's reach (the context a pixel's decision sees) at little cost: a fifth level
works at 1/16 of the slice's side, a 256th of its pixels. :func:`add_level` returns the grown network initialised
so that, in eval mode, it gives *the same output* as the network it grew from (Net2Net's "deeper" transform,
Chen et al., ICLR 2016):

* every existing layer keeps its weights (encoder levels, decoders, transposed convolutions, heads);
* the new encoder level and its transposed convolution start from torch's default initialisation;
* the new decoder block, which receives ``cat([up(new level), old bottom])``, starts as the identity on the old
  bottom's features and ignores the new level: its first convolution's weights on the up-sampled channels are
  zero (they get gradients from the first step, so the new level starts learning at once), its kernels on the
  old features are centred unit taps, and its BatchNorms are set from the old bottom's per-channel mean and
  variance over ``sample`` so that they pass those features through (exactly in eval mode, with their batch
  statistics close to it in training mode). The features are ReLU outputs (≥ 0), so the ReLUs pass them too.

Training then starts from the smaller network's accuracy instead of from scratch.
"""

from __future__ import annotations

import torch
from torch import nn

from .model import NeedleUNet, UNetConfig


def _identity_conv(conv: nn.Conv2d, offset: int, channels: int) -> None:
    """Zero ``conv`` and make output ``i`` copy input ``offset + i`` (a centred unit tap; exact at borders)."""
    with torch.no_grad():
        conv.weight.zero_()
        for i in range(channels):
            conv.weight[i, offset + i, conv.kernel_size[0] // 2, conv.kernel_size[1] // 2] = 1.0
        if conv.bias is not None:
            conv.bias.zero_()


def _pass_through_bn(bn: nn.BatchNorm2d, mean: torch.Tensor, var: torch.Tensor) -> None:
    """A BatchNorm that returns its input when the input has per-channel ``mean`` and ``var``."""
    with torch.no_grad():
        bn.running_mean.copy_(mean)  # type: ignore[union-attr]
        bn.running_var.copy_(var)  # type: ignore[union-attr]
        bn.weight.copy_(torch.sqrt(var + bn.eps))
        bn.bias.copy_(mean)


def add_level(model: NeedleUNet, channels: int, sample: torch.Tensor) -> NeedleUNet:
    """``model`` with one more level of ``channels`` at the bottom, computing the same (see module doc).

    ``sample``: ``(N, 1, H, W)`` normalised slices (H, W multiples of the grown network's ``config.multiple``)
    whose bottom-level statistics set the new decoder's BatchNorms. ``model`` is not modified.
    """
    if channels < 1:
        raise ValueError(f"the new level needs at least one channel, got {channels}")
    if sample.ndim != 4 or sample.shape[1] != model.config.in_channels or sample.shape[0] < 1:
        raise ValueError(f"sample must be (N ≥ 1, {model.config.in_channels}, H, W), got {tuple(sample.shape)}")
    old_ch = model.config.channels
    cfg = UNetConfig(channels=(*old_ch, int(channels)), in_channels=model.config.in_channels,
                     out_channels=model.config.out_channels)
    if sample.shape[2] % cfg.multiple or sample.shape[3] % cfg.multiple:
        raise ValueError(f"sample sides {tuple(sample.shape[2:])} must be multiples of {cfg.multiple}")
    grown = NeedleUNet(cfg)
    was_training = model.training
    model.eval()
    with torch.no_grad():
        feats = model.encode(sample.to(torch.float32))[-1]
    model.train(was_training)
    mean = feats.mean(dim=(0, 2, 3))
    var = feats.var(dim=(0, 2, 3), unbiased=False)

    for i, blk in enumerate(model.down):
        grown.down[i].load_state_dict(blk.state_dict())
    for j, (up, dec) in enumerate(zip(model.up, model.dec, strict=True)):
        grown.up[j + 1].load_state_dict(up.state_dict())
        grown.dec[j + 1].load_state_dict(dec.state_dict())
    grown.head.load_state_dict(model.head.state_dict())

    c = old_ch[-1]
    block = grown.dec[0]
    assert isinstance(block, nn.Sequential)
    conv1, bn1, conv2, bn2 = block[0], block[1], block[3], block[4]
    assert isinstance(conv1, nn.Conv2d) and isinstance(conv2, nn.Conv2d)
    assert isinstance(bn1, nn.BatchNorm2d) and isinstance(bn2, nn.BatchNorm2d)
    # forward() concatenates [up-sampled new level, old bottom]: the old bottom is inputs c .. 2c − 1.
    _identity_conv(conv1, offset=c, channels=c)
    _identity_conv(conv2, offset=0, channels=c)
    _pass_through_bn(bn1, mean, var)
    _pass_through_bn(bn2, mean, var)
    return grown.eval()


__all__ = ["add_level"]

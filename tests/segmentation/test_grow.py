"""Growing a trained U-Net by one level (tracker_core.segmentation.grow): the grown network computes what the
smaller one did, its new level learns, and bad requests are refused."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from console.cli import main as cli_main
from tracker_core.segmentation import NeedleUNet, UNetConfig, load_needle_segmenter
from tracker_core.segmentation.grow import add_level


def _trained_looking(channels: tuple[int, ...], seed: int = 0) -> NeedleUNet:
    """A network whose every weight, BatchNorm statistic and affine is non-trivial (as after training)."""
    torch.manual_seed(seed)
    net = NeedleUNet(UNetConfig(channels=channels))
    with torch.no_grad():
        for mod in net.modules():
            if isinstance(mod, torch.nn.BatchNorm2d):
                mod.running_mean.uniform_(-0.5, 0.5)  # type: ignore[union-attr]
                mod.running_var.uniform_(0.5, 2.0)  # type: ignore[union-attr]
                mod.weight.uniform_(0.5, 1.5)
                mod.bias.uniform_(-0.3, 0.3)
    return net.eval()


def test_a_grown_network_computes_what_it_grew_from() -> None:
    small = _trained_looking((4, 8, 8))
    before = {k: v.clone() for k, v in small.state_dict().items()}
    sample = torch.rand(6, 1, 32, 32)
    grown = add_level(small, 12, sample)
    assert grown.config.channels == (4, 8, 8, 12) and grown.config.multiple == 8
    x = torch.rand(3, 1, 48, 40)  # other slices than the sample, other sides (multiples of 8)
    with torch.no_grad():
        ref, out = small(x), grown.eval()(x)
    assert out.shape == ref.shape == (3, 2, 48, 40)
    assert torch.allclose(out, ref, atol=1e-5), float((out - ref).abs().max())
    # The network it grew from is left as it was (weights and mode).
    assert not small.training
    assert all(torch.equal(before[k], v) for k, v in small.state_dict().items())


def test_the_new_level_learns_from_the_first_steps() -> None:
    grown = add_level(_trained_looking((4, 8)), 8, torch.rand(4, 1, 32, 32)).train()
    x, target = torch.rand(4, 1, 32, 32), (torch.rand(4, 2, 32, 32) > 0.8).float()
    opt = torch.optim.SGD(grown.parameters(), lr=0.1)

    def step() -> None:
        opt.zero_grad()
        torch.nn.functional.binary_cross_entropy_with_logits(grown(x), target).backward()

    step()
    new_inputs = grown.dec[0][0].weight.grad
    assert new_inputs is not None and float(new_inputs[:, :8].abs().sum()) > 0  # the zeroed weights move
    opt.step()
    step()
    deep = grown.down[-1][0].weight.grad
    assert deep is not None and float(deep.abs().sum()) > 0  # and then the new level itself gets gradients


@pytest.mark.parametrize(("channels", "sample", "match"), [
    (0, torch.rand(2, 1, 32, 32), "at least one channel"),
    (8, torch.rand(2, 32, 32), r"sample must be \(N"),
    (8, torch.rand(0, 1, 32, 32), r"sample must be \(N"),
    (8, torch.rand(2, 1, 34, 32), "multiples of 4"),
])
def test_bad_growth_requests_are_refused(channels: int, sample: torch.Tensor, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        add_level(_trained_looking((4, 8)), channels, sample)


def test_train_segmenter_grows_a_trained_network_and_says_so(tmp_path: Path) -> None:
    common = ["--smoke", "--cache-dir", str(tmp_path / "cache"), "--workers", "1", "--threads", "1", "--no-progress"]
    with pytest.raises(SystemExit, match="--add-level grows a trained network: give it one with --init"):
        cli_main(["train-segmenter", *common, "--add-level", "8", "--out", str(tmp_path / "none")])
    assert not (tmp_path / "none").exists() and not (tmp_path / "cache").exists()  # refused before any work
    assert cli_main(["train-segmenter", *common, "--out", str(tmp_path / "small")]) == 0
    assert cli_main(["train-segmenter", *common, "--init", str(tmp_path / "small" / "needle_unet.pt"),
                     "--add-level", "8", "--out", str(tmp_path / "grown")]) == 0
    seg = load_needle_segmenter(tmp_path / "grown" / "needle_unet.pt", num_threads=None)
    assert seg.config.channels == (4, 8, 8)
    card = json.loads((tmp_path / "grown" / "model_card.json").read_text())
    assert card["channels"] == [4, 8, 8] and card["training"]["added_level"] == 8
    assert card["training"]["previous_training"]["added_level"] is None
    assert "grown by a level of 8 channels, 1 epochs" in (tmp_path / "grown" / "MODEL_CARD.md").read_text()

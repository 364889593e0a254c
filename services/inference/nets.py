"""The perception networks: a ResNet-18 encoder with U-Net decoders, written here (no torchvision).

The paper (Network Detail) uses three U-Net-like networks on a ResNet-18 backbone:

* ``KeypointNet`` -- needle tip and base, one decoder per keypoint, for the microscope image (3 channels)
  and for the B-scan (1 channel).  Output ``(B, 2, H, W)`` logits: channel 0 tip, channel 1 base; each
  channel is read as one spatial softmax over the image (plus a "no keypoint" bin, see ``NULL_LOGIT``).
* ``LayerNet`` -- ILM/RPE segmentation of the B-scan, one decoder with 3 classes
  (background, ILM, RPE), output ``(B, 3, H, W)`` logits.
* ``FusedBScanNet`` -- an option beside the paper: one encoder feeding both the keypoint decoders and the
  layer decoder, so a B-scan costs one encoder pass instead of two.

Outputs are at the input size.  Decoder widths are slimmer than a textbook U-Net (``DECODER_WIDTHS``) so that
all three nets' weights stay well under 100 MB in fp16; the encoder is the standard ResNet-18
(BasicBlock, [2, 2, 2, 2], 64-128-256-512 channels).

Each net comes in two sizes (``SIZES``): ``paper``, the networks above and the reference, and ``student``, the
same topology at a quarter of the channels everywhere (ResNet-18 layout at 16-32-64-128, about 1/16 of the
multiply-adds) for CPUs, where the paper's nets cannot keep up with the B-scan rate.  A student ships only
where its held-out errors stay within 10 % of its teacher's (``train.student_gate``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import cast

import torch
import torch.nn.functional as F
from torch import nn

# Logit of the extra "no keypoint" bin appended to each keypoint's spatial softmax.  Fixed, so the network
# must raise its peak above it to claim a keypoint and push the whole map below it when there is none.
NULL_LOGIT = 0.0

DECODER_WIDTHS: tuple[int, int, int, int] = (128, 64, 48, 32)
FINAL_WIDTH = 8  # channels at stride 1, where every channel costs most


@dataclass(frozen=True)
class NetSize:
    """Channel widths of one network size: the encoder's first stage, the decoder blocks, the stride-1 layer."""

    encoder_width: int
    decoder_widths: tuple[int, int, int, int]
    final_width: int

    @property
    def encoder_channels(self) -> tuple[int, int, int, int, int]:
        w = self.encoder_width
        return (w, w, 2 * w, 4 * w, 8 * w)


SIZES: dict[str, NetSize] = {
    "paper": NetSize(64, DECODER_WIDTHS, FINAL_WIDTH),
    "student": NetSize(16, (32, 16, 16, 8), 4),
}


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, in_ch: int, out_ch: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, out_ch, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(out_ch)
        self.conv2 = nn.Conv2d(out_ch, out_ch, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_ch)
        self.downsample: nn.Module | None = None
        if stride != 1 or in_ch != out_ch:
            self.downsample = nn.Sequential(nn.Conv2d(in_ch, out_ch, 1, stride, bias=False), nn.BatchNorm2d(out_ch))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = F.relu(self.bn1(self.conv1(x)), inplace=True)
        out = self.bn2(self.conv2(out))
        return F.relu(out + identity, inplace=True)


class ResNet18Encoder(nn.Module):
    """ResNet-18 without the classifier; returns the five feature maps a U-Net decoder needs.

    Features at strides 2, 4, 8, 16, 32 with 64, 64, 128, 256, 512 channels (``width`` 64; other widths scale
    all five).
    """

    channels: tuple[int, ...] = (64, 64, 128, 256, 512)

    def __init__(self, in_ch: int = 3, layers: Sequence[int] = (2, 2, 2, 2), width: int = 64) -> None:
        super().__init__()
        self.channels = (width, width, 2 * width, 4 * width, 8 * width)
        self.conv1 = nn.Conv2d(in_ch, width, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        widths = self.channels[1:]
        stages = []
        in_w = width
        for i, (w, n) in enumerate(zip(widths, layers)):
            blocks = [BasicBlock(in_w, w, 1 if i == 0 else 2)] + [BasicBlock(w, w) for _ in range(n - 1)]
            stages.append(nn.Sequential(*blocks))
            in_w = w
        self.layer1, self.layer2, self.layer3, self.layer4 = stages
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        for m in self.modules():
            if isinstance(m, BasicBlock):
                nn.init.zeros_(m.bn2.weight)  # each residual block starts as identity: faster early training

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        s2 = F.relu(self.bn1(self.conv1(x)), inplace=True)
        s4 = self.layer1(self.maxpool(s2))
        s8 = self.layer2(s4)
        s16 = self.layer3(s8)
        s32 = self.layer4(s16)
        return [s2, s4, s8, s16, s32]


def _conv_bn_relu(in_ch: int, out_ch: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(in_ch, out_ch, 3, 1, 1, bias=False), nn.BatchNorm2d(out_ch), nn.ReLU(inplace=True))


class UpBlock(nn.Module):
    def __init__(self, in_ch: int, skip_ch: int, out_ch: int) -> None:
        super().__init__()
        self.conv = nn.Sequential(_conv_bn_relu(in_ch + skip_ch, out_ch), _conv_bn_relu(out_ch, out_ch))

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
        return self.conv(torch.cat([x, skip], dim=1))


class UNetDecoder(nn.Module):
    """Decoder from the 5 encoder features (+ the input image as the stride-1 skip) to ``out_ch`` maps.

    Four upsampling blocks take it back to stride 2; the last step to stride 1 is a sub-pixel convolution
    (conv to ``4 * final_width`` channels, pixel shuffle) joined with the input image, because a full
    upsample-concat-conv block at stride 1 cost more than the whole encoder on the CPU (measured).
    """

    def __init__(
        self,
        in_ch: int,
        out_ch: int,
        widths: Sequence[int] = DECODER_WIDTHS,
        final_width: int = FINAL_WIDTH,
        enc_channels: Sequence[int] = ResNet18Encoder.channels,
    ) -> None:
        super().__init__()
        skips = list(enc_channels[:-1])[::-1]  # s16, s8, s4, s2
        blocks = []
        prev = enc_channels[-1]
        for skip_ch, w in zip(skips, widths):
            blocks.append(UpBlock(prev, skip_ch, w))
            prev = w
        self.blocks = nn.ModuleList(blocks)
        self.shuffle = nn.Conv2d(prev, 4 * final_width, 3, 1, 1)
        self.fuse = nn.Conv2d(final_width + in_ch, final_width, 3, 1, 1)
        self.head = nn.Conv2d(final_width, out_ch, 1)

    def forward(self, feats: list[torch.Tensor], image: torch.Tensor) -> torch.Tensor:
        x = feats[-1]
        for block, skip in zip(self.blocks, feats[:-1][::-1]):
            x = block(x, skip)
        x = F.pixel_shuffle(self.shuffle(x), 2)
        if x.shape[-2:] != image.shape[-2:]:  # odd input sizes
            x = F.interpolate(x, size=image.shape[-2:], mode="bilinear", align_corners=False)
        x = F.relu(self.fuse(torch.cat([x, image.to(x.dtype)], dim=1)), inplace=True)
        return self.head(x)


def _decoder(in_ch: int, out_ch: int, size: NetSize) -> UNetDecoder:
    return UNetDecoder(in_ch, out_ch, size.decoder_widths, size.final_width, size.encoder_channels)


class KeypointNet(nn.Module):
    """Needle tip and base: shared ResNet-18 encoder, ``n_decoders`` decoders with one logit map each."""

    def __init__(self, in_ch: int = 3, n_decoders: int = 2, size: NetSize = SIZES["paper"]) -> None:
        super().__init__()
        self.in_ch = in_ch
        self.encoder = ResNet18Encoder(in_ch, width=size.encoder_width)
        self.decoders = nn.ModuleList([_decoder(in_ch, 1, size) for _ in range(n_decoders)])
        for d in self.decoders:
            nn.init.constant_(
                cast(torch.Tensor, cast(UNetDecoder, d).head.bias), -8.0
            )  # start below NULL_LOGIT: "no keypoint" until evidence

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        feats = self.encoder(x)
        return torch.cat([d(feats, x) for d in self.decoders], dim=1)


class LayerNet(nn.Module):
    """ILM/RPE segmentation: ResNet-18 encoder, one decoder with ``n_classes`` logits (bg, ILM, RPE)."""

    def __init__(self, in_ch: int = 1, n_classes: int = 3, size: NetSize = SIZES["paper"]) -> None:
        super().__init__()
        self.in_ch = in_ch
        self.encoder = ResNet18Encoder(in_ch, width=size.encoder_width)
        self.decoder = _decoder(in_ch, n_classes, size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.decoder(self.encoder(x), x)


class FusedBScanNet(nn.Module):
    """Option beside the paper: one B-scan encoder, two keypoint decoders and one layer decoder.

    Returns ``(B, 5, H, W)``: channels 0-1 keypoint logits (tip, base), 2-4 layer logits (bg, ILM, RPE).
    """

    def __init__(self, in_ch: int = 1, size: NetSize = SIZES["paper"]) -> None:
        super().__init__()
        self.in_ch = in_ch
        self.encoder = ResNet18Encoder(in_ch, width=size.encoder_width)
        self.kp_decoders = nn.ModuleList([_decoder(in_ch, 1, size) for _ in range(2)])
        self.layer_decoder = _decoder(in_ch, 3, size)
        for d in self.kp_decoders:
            nn.init.constant_(cast(torch.Tensor, cast(UNetDecoder, d).head.bias), -8.0)  # the head Conv2d has a bias

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        feats = self.encoder(x)
        kp = [d(feats, x) for d in self.kp_decoders]
        return torch.cat(kp + [self.layer_decoder(feats, x)], dim=1)


NET_KINDS = ("microscope", "bscan", "layers", "fused")


def build_net(kind: str, size: str = "paper") -> nn.Module:
    """The network for one of ``NET_KINDS`` at one of ``SIZES``."""
    if size not in SIZES:
        raise ValueError(f"unknown network size {size!r}; expected one of {tuple(SIZES)}")
    sz = SIZES[size]
    if kind == "microscope":
        return KeypointNet(in_ch=3, size=sz)
    if kind == "bscan":
        return KeypointNet(in_ch=1, size=sz)
    if kind == "layers":
        return LayerNet(in_ch=1, size=sz)
    if kind == "fused":
        return FusedBScanNet(in_ch=1, size=sz)
    raise ValueError(f"unknown network {kind!r}; expected one of {NET_KINDS}")


def model_name(kind: str, size: str = "paper") -> str:
    """The file stem under ``models/`` of network ``kind`` at ``size``: ``bscan``, ``bscan-student``."""
    return kind if size == "paper" else f"{kind}-{size}"


MODEL_NAMES = tuple(model_name(k, s) for s in SIZES for k in NET_KINDS)


def count_params(net: nn.Module) -> int:
    return sum(p.numel() for p in net.parameters())

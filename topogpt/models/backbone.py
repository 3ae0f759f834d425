"""The image backbone of the fine-tuning stage: a torchvision ResNet cut after layer3 with Simple-BEV's
`Encoder_res50` fusion (`ImageBackbone`), and how its weights are named (`resolve_weights`: None, a torchvision
weights name, or a local state-dict file; nothing is downloaded or read to resolve them).
"""

from __future__ import annotations

import os
from functools import partial
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F
import torchvision
from torch.utils.checkpoint import checkpoint as activation_checkpoint
from torchvision.models import WeightsEnum, get_model_weights, get_weight

#: (layer2, layer3) output channels per supported ResNet depth.
RESNET_CHANNELS: dict[int, tuple[int, int]] = {18: (128, 256), 34: (128, 256), 50: (512, 1024)}
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
_WEIGHT_FILE_SUFFIXES = (".pth", ".pt", ".ckpt", ".bin")
_KEPT = ("conv1.", "bn1.", "layer1.", "layer2.", "layer3.")  # the torchvision ResNet parts ImageBackbone keeps


# ------------------------------------------------------------------------------------------- backbone
def resolve_weights(depth: int, weights: str | os.PathLike | None) -> WeightsEnum | Path | None:
    """What `ImageBackbone(weights=...)` loads, resolved without downloading or reading anything.

    Args:
        depth: ResNet depth (18, 34 or 50).
        weights: None (random init); a torchvision weights name, short ("IMAGENET1K_V1", "DEFAULT") or full
            ("ResNet50_Weights.IMAGENET1K_V2"); "none" / "null" (a command line's None); or the path of a local
            state_dict file of the torchvision ResNet
            (a path-like, a string with a path separator, a .pth/.pt/.ckpt/.bin name, or an existing file).

    Returns:
        None, the torchvision `WeightsEnum` member, or the file's `Path`.
    """
    if depth not in RESNET_CHANNELS:
        raise ValueError(f"ImageBackbone: depth must be one of {sorted(RESNET_CHANNELS)}, got {depth}")
    if weights is None or (isinstance(weights, str) and weights.strip().lower() in ("", "none", "null")):
        return None  # "null" / "None" on a command line arrives as a string for a `str | None` option
    name = os.fspath(weights)
    path = Path(name).expanduser()
    if (
        isinstance(weights, os.PathLike)
        or "/" in name
        or os.sep in name
        or path.suffix.lower() in _WEIGHT_FILE_SUFFIXES
        or path.is_file()
    ):
        return path
    enum = get_model_weights(f"resnet{depth}")
    try:
        member = get_weight(name) if "." in name else enum[name]
    except (KeyError, ValueError, AttributeError):
        member = None
    if member is None or type(member) is not enum:
        raise ValueError(
            f"ImageBackbone: weights {name!r} are not resnet{depth} weights (choose from "
            f"{[f'{enum.__name__}.{m}' for m in enum.__members__]}, a short name, or a local .pth file)"
        )
    return member


def _load_state_dict(net: nn.Module, path: Path) -> None:
    """Load a torchvision ResNet state_dict file into `net`; layer4 / fc may be absent (ImageBackbone drops them)."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # pickle / zip errors of every kind: say which file
        raise ValueError(f"ImageBackbone: cannot read weights file {str(path)!r}: {e}") from e
    if not isinstance(state, dict):
        raise ValueError(f"ImageBackbone: weights file {str(path)!r} holds a {type(state).__name__}, not a state_dict")
    try:
        missing, unexpected = net.load_state_dict(state, strict=False)
    except RuntimeError as e:  # shape mismatches
        raise ValueError(f"ImageBackbone: weights file {str(path)!r} does not fit the ResNet: {e}") from e
    missing = [k for k in missing if k.startswith(_KEPT)]
    if missing or unexpected:
        raise ValueError(
            f"ImageBackbone: weights file {str(path)!r} is not a state_dict of this torchvision ResNet: "
            f"missing keys {missing[:5]}{'...' if len(missing) > 5 else ''}, "
            f"unexpected keys {list(unexpected)[:5]}{'...' if len(unexpected) > 5 else ''}"
        )


class ImageBackbone(nn.Module):
    """torchvision ResNet + Simple-BEV `Encoder_res50` fusion: (N, 3, Hi, Wi) images -> (N, C, Hi/8, Wi/8).

    layer2 (stride 8) and layer3 (stride 16, bilinearly upsampled to layer2's size) are concatenated, fused by two
    3x3 conv + InstanceNorm + ReLU (to layer3's channels / 2: 512 for ResNet-50, as Simple-BEV) and mapped to
    `out_channels` by a 1x1 conv. layer4 and fc are dropped. Output size: ceil(Hi / 8) x ceil(Wi / 8).

    Args:
        depth: ResNet depth, 18, 34 or 50.
        weights: see `resolve_weights` (None: random init; a torchvision name downloads once, when online).
        out_channels: C.
        frozen_bn: keep the ResNet's BatchNorm layers in eval mode (running statistics frozen) also in training,
            as small per-GPU batches would ruin them; their affine parameters still train (through the convs they
            are folded into, `forward`).
        checkpoint: activation checkpointing of layer1..layer3 in training (recomputed in backward; with
            `frozen_bn=False` the recomputation updates BatchNorm's running statistics twice).
    """

    def __init__(
        self,
        depth: int = 50,
        weights: str | os.PathLike | None = None,
        out_channels: int = 128,
        frozen_bn: bool = True,
        checkpoint: bool = False,
    ) -> None:
        super().__init__()
        resolved = resolve_weights(depth, weights)
        if isinstance(resolved, Path) and not resolved.is_file():
            raise FileNotFoundError(f"ImageBackbone: weights file {str(resolved)!r} does not exist")
        net = getattr(torchvision.models, f"resnet{depth}")(
            weights=resolved if isinstance(resolved, WeightsEnum) else None
        )
        if isinstance(resolved, Path):
            _load_state_dict(net, resolved)
        self.depth, self.frozen_bn, self.checkpoint = depth, frozen_bn, checkpoint
        self.conv1, self.bn1, self.relu, self.maxpool = net.conv1, net.bn1, net.relu, net.maxpool
        self.layer1, self.layer2, self.layer3 = net.layer1, net.layer2, net.layer3
        c2, c3 = RESNET_CHANNELS[depth]
        mid = c3 // 2
        self.fuse = nn.Sequential(
            nn.Conv2d(c2 + c3, mid, 3, padding=1, bias=False),
            nn.InstanceNorm2d(mid),
            nn.ReLU(inplace=True),
            nn.Conv2d(mid, mid, 3, padding=1, bias=False),
            nn.InstanceNorm2d(mid),
            nn.ReLU(inplace=True),
        )
        self.head = nn.Conv2d(mid, out_channels, 1)
        self.out_channels = out_channels
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        if frozen_bn:
            self.train(self.training)

    def train(self, mode: bool = True) -> ImageBackbone:
        super().train(mode)
        if self.frozen_bn:
            for m in self.modules():
                if isinstance(m, nn.modules.batchnorm._BatchNorm):
                    m.eval()
        return self

    def _layer(self, layer: nn.Module, x: torch.Tensor) -> torch.Tensor:
        run = partial(_folded_layer, layer) if self._fold_bn() else layer
        if self.checkpoint and self.training and torch.is_grad_enabled():
            return activation_checkpoint(run, x, use_reentrant=False)
        return run(x)

    def _fold_bn(self) -> bool:
        """BatchNorm in eval mode (frozen, or the module in eval) is an affine map: folded into the convs."""
        return not self.bn1.training

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """Encode views.

        Runs channels-last (NHWC activations; the weights keep their layout): the fast layout of oneDNN on CPUs and
        of cuDNN's tensor cores. With BatchNorm in eval mode (`frozen_bn`, or the module in eval) each conv + BN pair
        is one conv whose weight and bias carry the BN (`_conv_bn`: the same map, its affine parameters still
        trained through it; it rounds differently from conv-then-BN, at float32's 1e-7 relative).

        Args:
            images: (N, 3, Hi, Wi) float RGB in [0, 1] (or uint8, divided by 255 here); ImageNet mean / std are
                applied here. N = B * S.

        Returns:
            (N, C, ceil(Hi / 8), ceil(Wi / 8)) features (contiguous).
        """
        # N views, C channels, Hi/Wi image pixels
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"ImageBackbone: images must be (N, 3, Hi, Wi), got {tuple(images.shape)}")
        x = images.contiguous(memory_format=torch.channels_last)
        x = x.float() / 255.0 if x.dtype == torch.uint8 else x
        x = (x - self.mean) / self.std
        stem = _conv_bn(self.conv1, self.bn1, x) if self._fold_bn() else self.bn1(self.conv1(x))
        x = self.maxpool(self.relu(stem))  # (N, 3, Hi, Wi) -> (N, 64, Hi/4, Wi/4)
        x = self._layer(self.layer1, x)  # (N, 64, Hi/4, Wi/4) -> (N, C1, Hi/4, Wi/4)
        x2 = self._layer(self.layer2, x)  # -> (N, C2, Hi/8, Wi/8)
        x3 = self._layer(self.layer3, x2)  # -> (N, C3, Hi/16, Wi/16)
        x3 = F.interpolate(x3, size=x2.shape[-2:], mode="bilinear", align_corners=False)  # -> (N, C3, Hi/8, Wi/8)
        x = self.fuse(torch.cat([x2, x3], dim=1))  # (N, C2 + C3, Hi/8, Wi/8) -> (N, C3/2, Hi/8, Wi/8)
        return self.head(x).contiguous()  # (N, C3/2, Hi/8, Wi/8) -> (N, C, Hi/8, Wi/8)


def _conv_bn(conv: nn.Conv2d, bn: nn.modules.batchnorm._BatchNorm, x: torch.Tensor) -> torch.Tensor:
    """bn(conv(x)) for an eval-mode `bn`, as one conv: weight W * s, bias (b - mean) * s + beta, s = gamma / std.

    Differentiable in W, gamma and beta (they train through the folded weight); the running statistics are buffers.
    """
    scale = bn.weight * torch.rsqrt(bn.running_var + bn.eps)  # (Co,)
    bias = bn.bias - bn.running_mean * scale
    if conv.bias is not None:
        bias = bias + conv.bias * scale
    weight = conv.weight * scale.reshape(-1, 1, 1, 1)  # (Co, Ci, k, k)
    return F.conv2d(x, weight, bias, conv.stride, conv.padding, conv.dilation, conv.groups)


def _folded_layer(layer: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    """A ResNet layer (BasicBlock or Bottleneck blocks) with every eval-mode BatchNorm folded into its conv."""
    for block in layer:
        identity = x if block.downsample is None else _conv_bn(block.downsample[0], block.downsample[1], x)
        out = F.relu(_conv_bn(block.conv1, block.bn1, x), inplace=True)
        if hasattr(block, "conv3"):  # Bottleneck
            out = F.relu(_conv_bn(block.conv2, block.bn2, out), inplace=True)
            out = _conv_bn(block.conv3, block.bn3, out)
        else:  # BasicBlock
            out = _conv_bn(block.conv2, block.bn2, out)
        x = F.relu(out.add_(identity), inplace=True)
    return x

"""Backbones from segmentation-models-pytorch: the fixed-angle scorer ``g`` inside the rotation wrapper.

Always one input channel (depth), one output channel (a score per pixel) and no pretrained weights
(nothing can be downloaded on these machines; ``encoder_weights=None``).
"""

from __future__ import annotations

import warnings

import segmentation_models_pytorch as smp
from torch import nn

from grasping.learning.config import NetConfig


def _unet_channels(widest: int, depth: int) -> tuple[int, ...]:
    return tuple(max(8, widest // 2**i) for i in range(depth))


def build_backbone(config: NetConfig) -> nn.Module:
    """An smp FPN or U-Net that maps (N, 1, S, S) to (N, 1, S, S) for S a multiple of 32."""
    with warnings.catch_warnings():
        # timm warns about test-model names and smp about unused defaults; neither matters here.
        warnings.simplefilter("ignore")
        if config.architecture == "fpn":
            return smp.FPN(
                encoder_name=config.encoder_name,
                encoder_depth=config.encoder_depth,
                encoder_weights=None,
                in_channels=1,
                classes=1,
                decoder_pyramid_channels=config.decoder_channels,
                decoder_segmentation_channels=max(32, config.decoder_channels // 2),
                # smp's FPN head sits at stride 2**(depth-3); its fixed upsampling=4 only fits depth 5.
                upsampling=2 ** (config.encoder_depth - 3),
            )
        return smp.Unet(
            encoder_name=config.encoder_name,
            encoder_depth=config.encoder_depth,
            encoder_weights=None,
            in_channels=1,
            classes=1,
            decoder_channels=_unet_channels(config.decoder_channels, config.encoder_depth),
        )


def count_parameters(module: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)

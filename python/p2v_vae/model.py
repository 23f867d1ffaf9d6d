"""The Pyramid VAE network (paper §3.3, appendix D, tables 7 and 8).

Input: a batch of block tensors ``[N, 4, R, R, R]`` (see :mod:`p2v_vae.blocks`) of one stage
``R`` in {32, 16, 8, 4}. Encoder: the input branch of stage ``R`` (a 3x3x3 convolution), then the
encoder stages from that resolution down to 4^3 (two ResBlock3D and a strided Down each), the
middle (two ResBlock3D) and the posterior head, giving the mean and log-variance of a
``[N, C_z, 4, 4, 4]`` Gaussian latent. Decoder: latent input convolution, middle, then the
decoder stages up to resolution ``R`` (Up = nearest x2 resize + 3x3x3 convolution, two ResBlock3D)
and the output head of stage ``R``: ``[N, 6, R, R, R]``, channels 0-2 the pivot offset inside
its voxel (voxel units) and 3-5 the logits of the sign classes (-1, 0, +1), 0 meaning empty.

Every ResBlock3D is ``x + conv(silu(ln(conv(silu(ln(x))))))`` with LayerNorm over the channels
of each voxel. Widths: encoder ``[32, 64, 128, 256]`` and decoder ``[512, 256, 128, 64]`` in the
paper (the defaults); any others may be given, e.g. small ones for a CPU.

Cost per block is dominated by the finest stage: about ``2 * 27 * w^2 * R^3`` FLOPs per 3x3x3
convolution of width ``w`` at resolution ``R``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

#: Paper table 9: encoder channel widths, finest stage first.
PAPER_ENCODER_WIDTHS = (32, 64, 128, 256)
#: Paper table 9: decoder channel widths, coarsest (4^3) stage first.
PAPER_DECODER_WIDTHS = (512, 256, 128, 64)
#: Latent channels C_z (table 9) and latent grid side (tables 7-8).
LATENT_CHANNELS = 16
LATENT_RES = 4
#: Block resolutions, finest first, and the encoder/decoder stage each maps to.
STAGE_RESOLUTIONS = (32, 16, 8, 4)
#: Output channels per voxel: 3 offsets + 3 sign logits.
OUT_CHANNELS = 6
#: Input channels per voxel: 3 offsets + sign.
IN_CHANNELS = 4


def derived_decoder_widths(encoder_widths: tuple[int, ...]) -> tuple[int, ...]:
    """The decoder widths the paper pairs with ``encoder_widths``: [2 w4, w4, w3, w2]."""
    e = encoder_widths
    return (2 * e[3], e[3], e[2], e[1])


@dataclass
class ModelConfig:
    """The network's shape; stored in checkpoints and in the exported ``model.json``."""

    encoder_widths: tuple[int, ...] = PAPER_ENCODER_WIDTHS
    decoder_widths: tuple[int, ...] = PAPER_DECODER_WIDTHS
    latent_channels: int = LATENT_CHANNELS
    #: LayerNorm epsilon.
    norm_eps: float = 1e-6

    def __post_init__(self):
        self.encoder_widths = tuple(int(w) for w in self.encoder_widths)
        self.decoder_widths = tuple(int(w) for w in self.decoder_widths)
        if len(self.encoder_widths) != 4 or len(self.decoder_widths) != 4:
            raise ValueError("encoder and decoder need 4 widths each")
        if min(self.encoder_widths + self.decoder_widths) < 1 or self.latent_channels < 1:
            raise ValueError("widths and latent channels must be positive")

    def to_dict(self) -> dict:
        """Plain JSON-able form."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


class ChannelLayerNorm(nn.Module):
    """LayerNorm over the channels of each voxel of a ``[N, C, D, H, W]`` tensor."""

    def __init__(self, channels: int, eps: float):
        super().__init__()
        self.norm = nn.LayerNorm(channels, eps=eps)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.norm(x.permute(0, 2, 3, 4, 1)).permute(0, 4, 1, 2, 3)


def conv3(c_in: int, c_out: int, stride: int = 1) -> nn.Conv3d:
    """A 3x3x3 convolution with 'same' padding (halving the side at stride 2)."""
    return nn.Conv3d(c_in, c_out, kernel_size=3, stride=stride, padding=1)


class ResBlock3D(nn.Module):
    """Pre-activation residual block: two (LayerNorm, SiLU, 3x3x3 conv) and a skip."""

    def __init__(self, channels: int, eps: float):
        super().__init__()
        self.norm1 = ChannelLayerNorm(channels, eps)
        self.conv1 = conv3(channels, channels)
        self.norm2 = ChannelLayerNorm(channels, eps)
        self.conv2 = conv3(channels, channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.conv1(F.silu(self.norm1(x)))
        return x + self.conv2(F.silu(self.norm2(h)))


class Up(nn.Module):
    """Nearest-neighbour x2 resize (ONNX ``Resize``) then a 3x3x3 convolution."""

    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.conv = conv3(c_in, c_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(F.interpolate(x, scale_factor=2.0, mode="nearest"))


def head(channels: int, out: int, eps: float) -> nn.Sequential:
    """LayerNorm, SiLU, 3x3x3 convolution to ``out`` channels (posterior and output heads)."""
    return nn.Sequential(ChannelLayerNorm(channels, eps), nn.SiLU(), conv3(channels, out))


def res_pair(channels: int, eps: float) -> nn.Sequential:
    """Two ResBlock3D."""
    return nn.Sequential(ResBlock3D(channels, eps), ResBlock3D(channels, eps))


class Encoder(nn.Module):
    """Table 7: stage ``R`` block tensor -> posterior mean and log-variance at 4^3."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        w, eps = cfg.encoder_widths, cfg.norm_eps
        # Input-32/16/8/4: one branch per stage, entering the trunk at that resolution.
        self.inputs = nn.ModuleDict({str(r): conv3(IN_CHANNELS, w[i]) for i, r in enumerate(STAGE_RESOLUTIONS)})
        # E1..E3 end with Down (stride-2 conv) to the next width; E4 stays at 4^3.
        self.stages = nn.ModuleList(
            [nn.Sequential(res_pair(w[i], eps), conv3(w[i], w[i + 1], stride=2)) for i in range(3)]
            + [res_pair(w[3], eps)]
        )
        self.middle = res_pair(w[3], eps)
        self.posterior = head(w[3], 2 * cfg.latent_channels, eps)
        self.latent_channels = cfg.latent_channels

    def forward(self, x: torch.Tensor, res: int) -> tuple[torch.Tensor, torch.Tensor]:
        first = STAGE_RESOLUTIONS.index(res)
        h = self.inputs[str(res)](x)
        for stage in self.stages[first:]:
            h = stage(h)
        mean, logvar = self.posterior(self.middle(h)).chunk(2, dim=1)
        return mean, logvar


class Decoder(nn.Module):
    """Table 8: latent at 4^3 -> the 6-channel prediction of stage ``R``."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        w, eps = cfg.decoder_widths, cfg.norm_eps
        self.latent_in = conv3(cfg.latent_channels, w[0])
        self.middle = res_pair(w[0], eps)
        # D4 at 4^3, then D3, D2, D1 each Up to the next width and resolution.
        self.stages = nn.ModuleList(
            [res_pair(w[0], eps)]
            + [nn.Sequential(Up(w[i - 1], w[i]), res_pair(w[i], eps)) for i in range(1, 4)]
        )
        self.heads = nn.ModuleDict(
            {str(r): head(w[i], OUT_CHANNELS, eps) for i, r in enumerate(reversed(STAGE_RESOLUTIONS))}
        )

    def forward(self, z: torch.Tensor, res: int) -> torch.Tensor:
        last = tuple(reversed(STAGE_RESOLUTIONS)).index(res)
        h = self.middle(self.latent_in(z))
        for stage in self.stages[: last + 1]:
            h = stage(h)
        return self.heads[str(res)](h)


class PyramidVAE(nn.Module):
    """Encoder + reparameterization + decoder, one stage per call."""

    #: Log-variance clamp: keeps exp(logvar) finite early in training.
    LOGVAR_RANGE = (-30.0, 20.0)

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.encoder = Encoder(cfg)
        self.decoder = Decoder(cfg)

    def encode(self, x: torch.Tensor, res: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Posterior mean and (clamped) log-variance, ``[N, C_z, 4, 4, 4]`` each."""
        mean, logvar = self.encoder(x, res)
        return mean, logvar.clamp(*self.LOGVAR_RANGE)

    def decode(self, z: torch.Tensor, res: int) -> torch.Tensor:
        """The ``[N, 6, R, R, R]`` prediction of stage ``res``."""
        return self.decoder(z, res)

    def forward(self, x: torch.Tensor, res: int, sample: bool = True):
        """Returns ``(prediction, mean, logvar)``; ``sample=False`` decodes the mean."""
        mean, logvar = self.encode(x, res)
        z = mean + torch.randn_like(mean) * torch.exp(0.5 * logvar) if sample else mean
        return self.decode(z, res), mean, logvar


def parameter_count(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)

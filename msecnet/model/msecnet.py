"""MSECNet (Xiu et al., ACM MM 2023): a backbone plus the multi-scale edge conditioning stream.

Defaults are the authors' configuration (MSECNET.md §2-3); every ablation of the paper's Table 2
and the supplement's DGCNN backbone are options of `MSECNetConfig`.

The DGCNN backbone is not specified in the paper beyond "the output of each EdgeConv is a scale,
no interpolation". Assumed here (DGCNN's segmentation layout): 4 EdgeConvs of 64, 64, 128, 256
channels over k=20 feature-space neighbours (the first over 3-D neighbours of the coordinates),
LeakyReLU(0.2); their concatenation (512) -> Linear+BN+LeakyReLU to 1024, max-pooled over the
patch into a global feature; [local 512, global 1024] -> LBR(1536->256) -> LBR(256->128) = f^b.
"""
import dataclasses
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from msecnet import ops
from msecnet.ops._checks import is_integer, is_real
from .layers import (LBR, AdaptiveLaplacian, Downsample, EdgeConditioning, EdgeConv,
                     MultiScaleFusion, PNConv, RawLaplacian, ResidualBlock, Upsample,
                     drop_eval_weights, feature_knn_rows, global_rows, interpolation, knn_rows, lbr_eval,
                     max_over_neighbours, neighbourhood)

ENCODER_CHANNELS = (64, 128, 256, 512)  # f^1..f^4 of the PointNet++-style backbone
DGCNN_CHANNELS = (64, 64, 128, 256)     # the 4 EdgeConv outputs of the DGCNN backbone
D_OUT = 128                             # backbone output f^b
DECODER_CHANNELS = (256, 128, D_OUT)    # upsampling outputs at levels 2, 1, 0 (0 = input points)
_CHOICES = {
    "backbone": ("pointnet2", "dgcnn"),
    "interpolation": ("direct", "gradual"),
    "transform": ("space+channel", "space", "channel"),
    "fusion_residual": ("separate", "fused"),
    "laplacian": ("adaptive", "raw"),
    "conditioning": ("full", "no_condition", "edge_only"),
}


@dataclass(frozen=True)
class MSECNetConfig:
    """Architecture of one MSECNet; stored in checkpoints through to_dict/from_dict.

    d_fused: width of the MSEC stream (Table 2b: 256, 512, 1024).
    num_scales: S, how many backbone scales enter the stream, f^1 always (Table 2a).
    interpolation: "direct" carries f^2..f^S straight to the dense points; "gradual" (Table 2c)
        takes the decoder's features of those levels instead (same widths), f^4 being the
        decoder's input.
    transform: α and β, α only, or β only (Table 2d).
    fusion_residual: "separate" LBR of the concatenation (implementation) or φ's output (paper).
    laplacian: "adaptive" or "raw" (Table 2e, w/o adaptability: no θ, no φ).
    conditioning: "full", "no_condition" (f^b dropped inside γ) or "edge_only" (Table 2f; f^b is
        unused, so the model has no decoder).
    msec_stream: False = the backbone and head alone (Table 2a, w/o MSEC stream).
    backbone: "pointnet2" (default) or "dgcnn" (supplement).
    """
    d_fused: int = 1024
    num_scales: int = 4
    interpolation: str = "direct"
    transform: str = "space+channel"
    fusion_residual: str = "separate"
    laplacian: str = "adaptive"
    conditioning: str = "full"
    msec_stream: bool = True
    backbone: str = "pointnet2"
    backbone_k: int = 16
    msec_k: int = 9
    bottleneck_ratio: int = 4
    dgcnn_k: int = 20
    dropout: float = 0.5

    def __post_init__(self):
        for name, allowed in _CHOICES.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"MSECNet option {name}={getattr(self, name)!r} is not one of {allowed}")
        # numpy integers and bools are fine, stored as Python's: a weights file holds plain types only
        for name in ("d_fused", "num_scales", "backbone_k", "msec_k", "bottleneck_ratio", "dgcnn_k"):
            value = getattr(self, name)
            if not is_integer(value) or value < 1:
                raise ValueError(f"MSECNet option {name} must be a positive integer, got {value!r}")
            object.__setattr__(self, name, int(value))
        if self.msec_stream not in (True, False):
            raise ValueError(f"MSECNet option msec_stream must be True or False, got {self.msec_stream!r}")
        object.__setattr__(self, "msec_stream", bool(self.msec_stream))
        if not 1 <= self.num_scales <= 4:
            raise ValueError(f"num_scales must be 1..4, got {self.num_scales}")
        if self.interpolation == "gradual" and self.conditioning == "edge_only":
            raise ValueError("conditioning='edge_only' drops f^b, so the decoder would only feed the stream "
                             "partially; combine it with interpolation='direct'")
        if self.backbone == "dgcnn" and self.interpolation == "gradual":
            raise ValueError("interpolation='gradual' needs the pointnet2 backbone: DGCNN keeps one resolution")
        if not is_real(self.dropout) or not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be a number in [0, 1), got {self.dropout!r}")
        object.__setattr__(self, "dropout", float(self.dropout))

    def to_dict(self):
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d):
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown MSECNet config keys {unknown}; known keys: {sorted(known)}")
        return cls(**d)


class PointNet2Encoder(nn.Module):
    """Residual encoder: simple + residual block at full resolution, then 3 x (downsample to half
    by FPS, 2 residual blocks). Returns f^1..f^4 as flat (B*N_l, C_l) rows."""

    def __init__(self, k, bottleneck_ratio):
        super().__init__()
        c1 = ENCODER_CHANNELS[0]
        self.simple = PNConv(0, c1)
        self.first = ResidualBlock(c1, bottleneck_ratio)
        self.down = nn.ModuleList(Downsample(a, b) for a, b in zip(ENCODER_CHANNELS, ENCODER_CHANNELS[1:]))
        self.stages = nn.ModuleList(
            nn.ModuleList([ResidualBlock(c, bottleneck_ratio), ResidualBlock(c, bottleneck_ratio)])
            for c in ENCODER_CHANNELS[1:])

    def forward(self, geo):
        x = self.first(self.simple(None, geo.local[0]), geo.local[0])
        feats = [x]
        for level, (down, blocks) in enumerate(zip(self.down, self.stages), start=1):
            x = down(x, geo.pooling[level - 1])
            for block in blocks:
                x = block(x, geo.local[level])
            feats.append(x)
        return feats


class PointNet2Decoder(nn.Module):
    """3 U-Net upsampling steps, level 3 -> 2 -> 1 -> 0; returns their outputs (the last is f^b)."""

    def __init__(self):
        super().__init__()
        coarse = (ENCODER_CHANNELS[3],) + DECODER_CHANNELS[:-1]
        skips = ENCODER_CHANNELS[2::-1]
        self.up = nn.ModuleList(Upsample(c, s, o) for c, s, o in zip(coarse, skips, DECODER_CHANNELS))

    def forward(self, feats, geo):
        x = feats[3]
        out = []
        for step, up in enumerate(self.up):
            level = 2 - step
            x = up(x, feats[level], geo.upsample[level])
            out.append(x)
        return out


class _Hierarchy:
    """Index structures of the PointNet++ backbone for one batch, computed once per forward;
    level 0 = the input points, level l+1 = FPS to half of level l starting at point 0.
    local[l]: backbone_k neighbourhood at level l; pooling[l]: neighbours of level l+1 among level l;
    upsample[l]: 3-NN interpolation level l+1 -> level l; to_dense[l]: level l -> level 0;
    msec: the stream's msec_k neighbourhood at level 0 (None for msec_k = 0)."""

    def __init__(self, xyz, backbone_k, msec_k):
        self.xyz, samples = [xyz], []
        for _ in range(len(ENCODER_CHANNELS) - 1):
            prev = self.xyz[-1]
            sample = ops.fps_dense(prev, prev.shape[1] // 2, start=0)
            samples.append(global_rows(sample.unsqueeze(-1), prev.shape[1]).view(-1))
            self.xyz.append(torch.gather(prev, 1, sample.unsqueeze(-1).expand(-1, -1, 3)))
        rows0, _ = knn_rows(xyz, xyz, max(backbone_k, msec_k))
        local = [rows0[:, :min(backbone_k, rows0.shape[1])].contiguous()]
        local += [knn_rows(coarse, coarse, backbone_k)[0] for coarse in self.xyz[1:]]
        self.local = [neighbourhood(level, level, rows) for level, rows in zip(self.xyz, local)]
        self.msec = neighbourhood(xyz, xyz, rows0[:, :min(msec_k, rows0.shape[1])].contiguous()) if msec_k else None
        # A sampled point is one of the dense points, so its neighbours among them are its row of the
        # dense level's neighbourhood: gathered, not searched again (same rows, ties included).
        self.pooling = [neighbourhood(coarse, dense, rows[sample])
                        for dense, coarse, rows, sample in zip(self.xyz, self.xyz[1:], local, samples)]
        self.upsample = [interpolation(dense, coarse) for dense, coarse in zip(self.xyz, self.xyz[1:])]
        self.to_dense = [None, self.upsample[0]] + [interpolation(xyz, c) for c in self.xyz[2:]]


class DGCNNEncoder(nn.Module):
    """EdgeConv stack; each output is one scale (B*N, C), all at the input resolution."""

    def __init__(self, k):
        super().__init__()
        self.k = k
        widths = (3,) + DGCNN_CHANNELS
        self.edge_convs = nn.ModuleList(EdgeConv(a, b) for a, b in zip(widths, widths[1:]))

    def forward(self, xyz):
        batch, n, _ = xyz.shape
        x = xyz.reshape(batch * n, 3)
        rows, _ = knn_rows(xyz, xyz, self.k)
        scales = []
        for conv in self.edge_convs:
            if scales:  # dynamic graph: neighbours in the previous layer's feature space
                rows = feature_knn_rows(x, batch, self.k)
            x = conv(x, rows)
            scales.append(x)
        return scales


class DGCNNDecoder(nn.Module):
    """[local scales, patch-global max of LBR(local -> 1024)] -> LBR(-> 256) -> LBR(-> 128) = f^b."""

    def __init__(self):
        super().__init__()
        local = sum(DGCNN_CHANNELS)
        self.global_lbr = LBR(local, 1024, negative_slope=0.2)
        self.out = nn.Sequential(LBR(local + 1024, 256, negative_slope=0.2), LBR(256, D_OUT, negative_slope=0.2))

    def forward(self, scales, batch):
        local = torch.cat(scales, dim=1)
        n = local.shape[0] // batch
        glob = max_over_neighbours(self.global_lbr(local).view(batch, n, -1)).unsqueeze(1).expand(-1, n, -1)
        return self.out(torch.cat([local, glob.reshape(batch * n, -1).to(local.dtype)], dim=1))


class MSECNet(nn.Module):
    """forward(xyz (B, N, 3) normalised, PCA-rotated patches) -> raw normals (B, N, 3).

    Parts (for parameter accounting): encoder, decoder, fusion, laplacian, conditioning, head;
    the stream's parts are None when msec_stream is off, the decoder when conditioning is
    "edge_only". N must be at least 8 (three halvings)."""

    def __init__(self, d_fused=1024, **options):
        super().__init__()
        cfg = MSECNetConfig(d_fused=d_fused, **options)
        self.config = cfg
        pointnet2 = cfg.backbone == "pointnet2"
        self.encoder = PointNet2Encoder(cfg.backbone_k, cfg.bottleneck_ratio) if pointnet2 else DGCNNEncoder(cfg.dgcnn_k)
        self.decoder = None
        if not (cfg.msec_stream and cfg.conditioning == "edge_only"):
            self.decoder = PointNet2Decoder() if pointnet2 else DGCNNDecoder()
        scale_channels = ENCODER_CHANNELS if pointnet2 else DGCNN_CHANNELS
        self.fusion = self.laplacian = self.conditioning = None
        if cfg.msec_stream:
            d = cfg.d_fused
            self.fusion = MultiScaleFusion(scale_channels[:cfg.num_scales], d,
                                           space=cfg.transform != "channel", channel=cfg.transform != "space",
                                           residual=cfg.fusion_residual)
            self.laplacian = AdaptiveLaplacian(d) if cfg.laplacian == "adaptive" else RawLaplacian()
            self.conditioning = EdgeConditioning(D_OUT, d, cfg.conditioning)
        self.head = nn.Sequential(nn.Linear(D_OUT, D_OUT), nn.BatchNorm1d(D_OUT), nn.ReLU(),
                                  nn.Dropout(cfg.dropout), nn.Linear(D_OUT, 3))

    def _apply(self, fn, *args, **kwargs):
        """Behind .to(), .cuda(), .half() and the like: the kept eval weights (layers.eval_weights) hold
        the old parameters, so they are dropped rather than left pinning memory on the old device."""
        drop_eval_weights(self)
        return super()._apply(fn, *args, **kwargs)

    @classmethod
    def from_config(cls, config):
        """Build from an MSECNetConfig or its to_dict() (as stored in a checkpoint)."""
        if isinstance(config, dict):
            config = MSECNetConfig.from_dict(config)
        return cls(**config.to_dict())

    @staticmethod
    def _check_input(xyz):
        if not isinstance(xyz, torch.Tensor) or xyz.dim() != 3 or xyz.shape[-1] != 3:
            shape = tuple(xyz.shape) if isinstance(xyz, torch.Tensor) else type(xyz).__name__
            raise ValueError(f"MSECNet expects patches of shape (B, N, 3), got {shape}")
        if xyz.shape[0] < 1 or xyz.shape[1] < 8:
            raise ValueError(f"MSECNet needs at least one patch of at least 8 points, got {tuple(xyz.shape)}")
        if not xyz.is_floating_point():
            raise TypeError(f"xyz must be a floating-point tensor, got {xyz.dtype}")

    def forward(self, xyz):
        self._check_input(xyz)
        batch, n, _ = xyz.shape
        coarsest = batch * (n >> (len(ENCODER_CHANNELS) - 1))
        if self.training and self.config.backbone == "pointnet2" and coarsest < 2:  # BatchNorm's batch statistics
            raise ValueError(f"in training MSECNet needs at least 2 points at the coarsest level (N // 8 per patch) "
                             f"for its BatchNorms, got {tuple(xyz.shape)}; train on 2 or more patches or on patches "
                             "of at least 16 points")
        xyz = xyz.to(self.head[0].weight.dtype)  # coordinates stay full precision under autocast
        fb, scales, msec_nb = self._backbone(xyz)
        if self.fusion is not None:
            f_ms = self.fusion(scales, msec_nb)
            fb = self.conditioning(fb, self.laplacian(f_ms, msec_nb.idx))
        return self._head(fb).view(batch, n, 3)

    def _head(self, fb):
        if self.training:
            return self.head(fb)
        linear, bn, _, _, out = self.head  # eval: Linear+BN folded, ReLU in the product, no dropout
        h = lbr_eval(self.head, fb, linear, bn)
        # The normal itself in the parameters' dtype: bf16 would round each component to 8 bits, which
        # costs 0.03 degrees RMSE after the merge (genuine PCPNet bunny, 30 000 points).
        with torch.autocast(h.device.type, enabled=False):
            return F.linear(h.to(out.weight.dtype), out.weight, out.bias)

    def _backbone(self, xyz):
        """f^b (None without a decoder), the stream's S scales as (features, Interpolation onto the
        dense points or None where they are dense; MultiScaleFusion's input) and the stream's
        neighbourhood (both None without the stream)."""
        cfg = self.config
        stream = cfg.msec_stream
        if cfg.backbone == "dgcnn":
            scales = self.encoder(xyz)
            fb = self.decoder(scales, xyz.shape[0]) if self.decoder is not None else None
            if not stream:
                return fb, None, None
            msec = neighbourhood(xyz, xyz, knn_rows(xyz, xyz, cfg.msec_k)[0])
            return fb, [(s, None) for s in scales[:cfg.num_scales]], msec
        geo = _Hierarchy(xyz, cfg.backbone_k, cfg.msec_k if stream else 0)
        feats = self.encoder(geo)
        decoded = self.decoder(feats, geo) if self.decoder is not None else [None]  # levels 2, 1, 0
        if not stream:
            return decoded[-1], None, None
        # "gradual": the decoder's features of levels 1, 2 and its input f^4 replace f^2..f^4
        coarse = feats[1:] if cfg.interpolation == "direct" else [decoded[1], decoded[0], feats[3]]
        scales = [(feats[0], None)]
        scales += [(f, geo.to_dense[level]) for level, f in enumerate(coarse[:cfg.num_scales - 1], start=1)]
        return decoded[-1], scales, geo.msec

"""The perception networks of section 2.1 of the paper, small enough for one CPU core per camera.

DNN1 (`DetectionNet`): a small depthwise-separable CNN backbone (strides 4, 8, 16, 32, merged
top-down back to stride 4) and an anchor-free centre-point head (CenterNet style): per class a
heatmap of vehicle centres, plus the box size (log pixels) and the sub-cell offset of the centre,
and the feature map F that DNN2 reads. Boxes come from the heatmap's local maxima (3 x 3
max-pool, no NMS), class from the heatmap channel, score from the peak value.

DNN2 (`EmbeddingNet`): RoI Align of F under each box (written here on grid_sample: torchvision
is not a dependency), two convolutions and a fully connected layer giving an L2-normalised
identity embedding per box; the tracker associates boxes across frames by cosine similarity of
these embeddings (Hungarian assignment, not here).

`PerceptionModel` holds both and runs the whole chain on one image tensor (scriptable, so the
exported TorchScript file is the same computation); `Detector` wraps it for numpy BGR frames.

Pixel convention: services/perception/camera.py (pixel centres, (0, 0) is the top-left pixel);
a feature cell j of stride s covers image pixels [j s - 0.5, (j + 1) s - 0.5], its centre is
pixel (j + 0.5) s - 0.5.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812 - the usual alias
from torch import nn

__all__ = [
    "CLASSES",
    "Detections",
    "Detector",
    "DetectionNet",
    "EmbeddingNet",
    "ModelConfig",
    "PerceptionModel",
    "SCORE_THRESHOLD",
    "decode_peaks",
    "load_model",
    "roi_align",
]

CLASSES: tuple[str, ...] = ("car",)  # heatmap channel k is CLASSES[k]; more classes append here

# The image is padded at the bottom and right to a multiple of this (three stride-2 merges back
# up must land on whole cells).
SIZE_MULTIPLE_PX = 16
# Focal-loss prior: the heatmap starts out predicting this probability everywhere, so the first
# steps are not swamped by the background (Lin et al., RetinaNet).
HEATMAP_PRIOR = 0.01
# Sizes are regressed as log pixels around this value (the middle of the boxes the site sees).
SIZE_PRIOR_PX = 8.0
# Default minimum peak score of a detection: on the held-out seed of training.json, 0.3 gave
# precision 0.90 / recall 0.86, 0.4 gave 0.95 / 0.86, 0.5 gave 0.97 / 0.83.
SCORE_THRESHOLD = 0.4


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Widths and sizes of both networks; stored with the weights."""

    num_classes: int = len(CLASSES)
    stem_channels: int = 16
    s4_channels: int = 24
    s8_channels: int = 48
    s16_channels: int = 96
    s32_channels: int = 128
    # A stride-64 stage merged into the stride-32 one, for vehicles that fill much of a frame
    # (a lorry near a low pole, 200-300 px tall at 640 wide): 0 for none (the committed
    # weights), else its channels.
    s64_channels: int = 0
    neck_channels: int = 32
    feature_channels: int = 32      # channels of F, the map DNN2 reads
    roi_size: int = 7               # RoI Align output bins per side
    roi_sampling: int = 2           # bilinear samples per bin and side
    embedding_dim: int = 64
    embed_channels: int = 48
    stride: int = 4                 # output stride of the heatmap and of F

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> ModelConfig:
        return cls(**values)


# -- building blocks ------------------------------------------------------------------------------


class ConvBN(nn.Sequential):
    """Convolution, batch norm, ReLU (fuse_conv_bn folds the norm into the convolution)."""

    def __init__(self, c_in: int, c_out: int, kernel: int = 3, stride: int = 1,
                 groups: int = 1, act: bool = True) -> None:
        super().__init__(
            nn.Conv2d(c_in, c_out, kernel, stride, kernel // 2, groups=groups, bias=False),
            nn.BatchNorm2d(c_out),
            nn.ReLU(inplace=True) if act else nn.Identity())


class SeparableBlock(nn.Module):
    """Depthwise 3 x 3 then pointwise 1 x 1 (MobileNet), residual when the shape allows."""

    def __init__(self, c_in: int, c_out: int, stride: int = 1) -> None:
        super().__init__()
        self.dw = ConvBN(c_in, c_in, 3, stride, groups=c_in, act=False)
        self.pw = ConvBN(c_in, c_out, 1)
        self.residual = stride == 1 and c_in == c_out

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.pw(self.dw(x))
        return x + y if self.residual else y


def fuse_conv_bn(module: nn.Module) -> nn.Module:
    """Fold every eval-mode BatchNorm that follows a convolution in a ConvBN into the
    convolution (inference only: saves one pass over every feature map)."""
    for child in module.modules():
        if isinstance(child, ConvBN) and isinstance(child[1], nn.BatchNorm2d):
            conv, bn = child[0], child[1]
            scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
            fused = nn.Conv2d(conv.in_channels, conv.out_channels, conv.kernel_size,
                              conv.stride, conv.padding, groups=conv.groups, bias=True)
            with torch.no_grad():
                fused.weight.copy_(conv.weight * scale.reshape(-1, 1, 1, 1))
                fused.bias.copy_(bn.bias - bn.running_mean * scale)
            child[0] = fused
            child[1] = nn.Identity()
    return module


# -- DNN1 -----------------------------------------------------------------------------------------


class DetectionNet(nn.Module):
    """Backbone + centre-point head. forward(image) with image (B, 3, H, W) BGR in [0, 1], H and W
    multiples of SIZE_MULTIPLE_PX, returns heatmap logits (B, K, H/4, W/4), log box size in pixels
    (B, 2, ...: width, height), centre offset in cells (B, 2, ...: x, y, in [0, 1) when trained)
    and the feature map F (B, feature_channels, ...)."""

    __constants__ = ["context"]  # to TorchScript: without the stage its code is left out

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        c = cfg
        self.stem = nn.Sequential(ConvBN(3, c.stem_channels, 3, 2),
                                  ConvBN(c.stem_channels, c.s4_channels, 3, 2),
                                  SeparableBlock(c.s4_channels, c.s4_channels))
        self.down8 = nn.Sequential(SeparableBlock(c.s4_channels, c.s8_channels, 2),
                                   SeparableBlock(c.s8_channels, c.s8_channels),
                                   SeparableBlock(c.s8_channels, c.s8_channels))
        self.down16 = nn.Sequential(SeparableBlock(c.s8_channels, c.s16_channels, 2),
                                    SeparableBlock(c.s16_channels, c.s16_channels),
                                    SeparableBlock(c.s16_channels, c.s16_channels))
        # A stride-32 stage costs little (20 x 12 cells) and gives the centre cell of a near
        # car, 70 px wide, context from all of it.
        self.down32 = nn.Sequential(SeparableBlock(c.s16_channels, c.s32_channels, 2),
                                    SeparableBlock(c.s32_channels, c.s32_channels))
        # The stride-64 stage (s64_channels > 0): its centre cell's view spans about twice
        # the stride-32 stage's, the whole of a vehicle 300 px tall.
        self.context = c.s64_channels > 0
        if self.context:
            self.down64 = nn.Sequential(SeparableBlock(c.s32_channels, c.s64_channels, 2),
                                        SeparableBlock(c.s64_channels, c.s64_channels))
            self.lat64 = ConvBN(c.s64_channels, c.s32_channels, 1)
            self.merge32 = SeparableBlock(c.s32_channels, c.s32_channels)
        self.lat32 = ConvBN(c.s32_channels, c.s16_channels, 1)
        self.merge16 = SeparableBlock(c.s16_channels, c.s16_channels)
        self.lat16 = ConvBN(c.s16_channels, c.s8_channels, 1)
        self.merge8 = SeparableBlock(c.s8_channels, c.s8_channels)
        self.lat8 = ConvBN(c.s8_channels, c.neck_channels, 1)
        self.lat4 = ConvBN(c.s4_channels, c.neck_channels, 1)
        self.merge4 = SeparableBlock(c.neck_channels, c.neck_channels)
        n = c.neck_channels
        self.num_classes = c.num_classes
        # One shared block for heatmap and box outputs: the stride-4 maps are the most
        # expensive ones, and separate towers bought no accuracy worth their time.
        self.head = nn.Sequential(SeparableBlock(n, n), nn.Conv2d(n, c.num_classes + 4, 1))
        self.feature = ConvBN(n, c.feature_channels, 1)
        # BGR means and spreads of the rendered scenes (asphalt, grass, sky), so the first layer
        # sees centred inputs; part of the model, so every caller normalises the same way.
        self.register_buffer("mean", torch.tensor([0.55, 0.55, 0.50]).reshape(1, 3, 1, 1))
        self.register_buffer("inv_std", 1.0 / torch.tensor([0.22, 0.22, 0.22]).reshape(1, 3, 1, 1))
        with torch.no_grad():
            bias = self.head[-1].bias
            bias[:c.num_classes] = -math.log((1 - HEATMAP_PRIOR) / HEATMAP_PRIOR)
            bias[c.num_classes:c.num_classes + 2] = math.log(SIZE_PRIOR_PX)
            bias[c.num_classes + 2:] = 0.5

    def forward(self, image: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        x = (image - self.mean) * self.inv_std
        c4 = self.stem(x)
        c8 = self.down8(c4)
        c16 = self.down16(c8)
        c32 = self.down32(c16)
        if self.context:
            c32 = self.merge32(c32 + _upsample_to(self.lat64(self.down64(c32)), c32))
        p16 = self.merge16(c16 + _upsample_to(self.lat32(c32), c16))
        p8 = self.merge8(c8 + _upsample_to(self.lat16(p16), c8))
        p4 = self.merge4(self.lat4(c4) + _upsample_to(self.lat8(p8), c4))
        out = self.head(p4)
        k = self.num_classes
        return out[:, :k], out[:, k:k + 2], out[:, k + 2:], self.feature(p4)


def _upsample_to(x: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """Nearest upsampling of x to the cells of like (the stride-32 map of a 368-row image has
    12 rows, the stride-16 map 23, so the factor is not always 2)."""
    return F.interpolate(x, size=(like.shape[2], like.shape[3]), mode="nearest")


# -- RoI Align ------------------------------------------------------------------------------------


def roi_grid(boxes_px: torch.Tensor, feature_hw: tuple[int, int], stride: int, out_size: int,
             sampling: int) -> torch.Tensor:
    """grid_sample coordinates (N, out_size * sampling, out_size * sampling, 2) of the bilinear
    sample points of RoI Align (bins of equal size, `sampling` evenly spaced points per bin and
    side, at the centres of a sampling x sampling subdivision of the bin), normalised for
    align_corners=False on a feature map of feature_hw cells of `stride` pixels.

    Image pixel u lies at continuous feature coordinate (u + 0.5) / stride (pixel centres at
    integers, cell j spanning [j, j + 1]); grid_sample's normalised -1..1 spans [0, W]."""
    h, w = feature_hw
    n_pts = out_size * sampling
    # Positions of the sample points inside the box, as shares of its width: (k + 0.5) / n.
    share = (torch.arange(n_pts, dtype=boxes_px.dtype, device=boxes_px.device) + 0.5) / n_pts
    x1 = (boxes_px[:, 0:1] + 0.5) / stride
    y1 = (boxes_px[:, 1:2] + 0.5) / stride
    x2 = (boxes_px[:, 2:3] + 0.5) / stride
    y2 = (boxes_px[:, 3:4] + 0.5) / stride
    xs = x1 + (x2 - x1) * share  # (N, n_pts)
    ys = y1 + (y2 - y1) * share
    gx = xs * (2.0 / w) - 1.0
    gy = ys * (2.0 / h) - 1.0
    n = boxes_px.shape[0]
    grid_x = gx[:, None, :].expand(n, n_pts, n_pts)
    grid_y = gy[:, :, None].expand(n, n_pts, n_pts)
    return torch.stack([grid_x, grid_y], dim=-1)


def roi_align(features: torch.Tensor, boxes_px: torch.Tensor, batch_index: torch.Tensor,
              stride: int, out_size: int = 7, sampling: int = 2) -> torch.Tensor:
    """RoI Align (He et al., Mask R-CNN; the 'aligned' variant, no half-pixel shift) on
    grid_sample: (N, C, out_size, out_size) from features (B, C, H, W) under boxes_px (N, 4:
    x1, y1, x2, y2 in image pixels) of images batch_index (N,). Each bin is the mean of
    sampling x sampling bilinear samples. Points outside the map take the nearest edge value
    (padding 'border'): boxes are clipped to the image, so this only matters at its edge."""
    n = boxes_px.shape[0]
    c = features.shape[1]
    if n == 0:
        return features.new_zeros((0, c, out_size, out_size))
    grid = roi_grid(boxes_px.to(features.dtype), (features.shape[2], features.shape[3]), stride,
                    out_size, sampling)
    n_pts = out_size * sampling
    outs = []
    for b in range(features.shape[0]):
        sel = batch_index == b
        # One grid_sample per image over all its boxes stacked along the grid's height: the
        # feature map is read in place instead of being copied once per box.
        g = grid[sel].reshape(1, -1, n_pts, 2)
        s = F.grid_sample(features[b:b + 1], g, mode="bilinear", padding_mode="border",
                          align_corners=False)
        outs.append(s.reshape(c, -1, n_pts, n_pts).transpose(0, 1))
    sampled = torch.cat(outs, dim=0)
    # Restore the boxes' original order (they were grouped by image).
    order = torch.cat([torch.nonzero(batch_index == b).flatten()
                       for b in range(features.shape[0])])
    inverse = torch.empty_like(order)
    inverse[order] = torch.arange(n, device=order.device)
    sampled = sampled[inverse]
    if sampling == 1:
        return sampled
    return F.avg_pool2d(sampled, sampling)


# -- DNN2 -----------------------------------------------------------------------------------------


class EmbeddingNet(nn.Module):
    """RoI Align on F, two convolutions, a fully connected layer: an L2-normalised identity
    embedding (N, embedding_dim) per box."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.stride = cfg.stride
        self.roi_size = cfg.roi_size
        self.roi_sampling = cfg.roi_sampling
        e = cfg.embed_channels
        self.convs = nn.Sequential(ConvBN(cfg.feature_channels, e, 3),
                                   ConvBN(e, e, 3, 2))
        cells = (cfg.roi_size + 1) // 2
        self.fc = nn.Linear(e * cells * cells, cfg.embedding_dim)

    def forward(self, features: torch.Tensor, boxes_px: torch.Tensor,
                batch_index: torch.Tensor) -> torch.Tensor:
        rois = roi_align(features, boxes_px, batch_index, self.stride, self.roi_size,
                         self.roi_sampling)
        z = self.fc(self.convs(rois).flatten(1))
        return F.normalize(z, dim=1, eps=1e-6)


# -- decoding -------------------------------------------------------------------------------------


def decode_peaks(heat_logits: torch.Tensor, log_size: torch.Tensor, offset: torch.Tensor,
                 stride: int, score_threshold: float, max_detections: int,
                 image_hw: tuple[int, int]
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Boxes (N, 4: x1, y1, x2, y2 px, clipped to image_hw), scores (N,) and classes (N,) of one
    image (batch of 1): the heatmap's local maxima (3 x 3 max-pool, which stands in for NMS) at
    or above score_threshold, best first, at most max_detections."""
    heat = torch.sigmoid(heat_logits[0])  # (K, H, W)
    k, h, w = heat.shape
    peaks = heat * (F.max_pool2d(heat[None], 3, 1, 1)[0] == heat).to(heat.dtype)
    flat = peaks.reshape(-1)
    scores, idx = torch.topk(flat, min(max_detections, flat.numel()))
    keep = scores >= score_threshold
    scores, idx = scores[keep], idx[keep]
    classes = torch.div(idx, h * w, rounding_mode="floor")
    cell = idx - classes * (h * w)
    row = torch.div(cell, w, rounding_mode="floor")
    col = cell - row * w
    off = offset[0][:, row, col]
    size = torch.exp(log_size[0][:, row, col].clamp(max=8.0))
    cx = (col.to(off.dtype) + off[0]) * stride - 0.5
    cy = (row.to(off.dtype) + off[1]) * stride - 0.5
    img_h, img_w = image_hw
    x1 = (cx - size[0] / 2).clamp(-0.5, img_w - 0.5)
    x2 = (cx + size[0] / 2).clamp(-0.5, img_w - 0.5)
    y1 = (cy - size[1] / 2).clamp(-0.5, img_h - 0.5)
    y2 = (cy + size[1] / 2).clamp(-0.5, img_h - 0.5)
    return torch.stack([x1, y1, x2, y2], dim=1), scores, classes


# -- both -----------------------------------------------------------------------------------------


class PerceptionModel(nn.Module):
    """DNN1 then DNN2 on one frame. forward(image_bgr_u8, score_threshold) with a (H, W, 3)
    uint8 BGR tensor returns boxes (N, 4) px, scores (N,), classes (N,) int64 and embeddings
    (N, D) of the peaks scoring at least score_threshold."""

    def __init__(self, cfg: ModelConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg or ModelConfig()
        self.stride = self.cfg.stride
        self.dnn1 = DetectionNet(self.cfg)
        self.dnn2 = EmbeddingNet(self.cfg)
        self.max_detections = 128
        self.size_multiple = SIZE_MULTIPLE_PX

    def prepare(self, image_bgr_u8: torch.Tensor) -> torch.Tensor:
        """(H, W, 3) uint8 -> (1, 3, H', W') float in [0, 1], padded at the bottom and right to
        multiples of SIZE_MULTIPLE_PX by repeating the last row and column (boxes stay in the
        original pixel frame). Black padding looked like a car's shadow to the detector; the
        training crops are padded the same way."""
        h, w = image_bgr_u8.shape[0], image_bgr_u8.shape[1]
        x = image_bgr_u8.permute(2, 0, 1).unsqueeze(0).to(torch.float32) * (1.0 / 255.0)
        m = self.size_multiple
        pad_h = (m - h % m) % m
        pad_w = (m - w % m) % m
        if pad_h > 0 or pad_w > 0:
            x = F.pad(x, (0, pad_w, 0, pad_h), mode="replicate")
        return x

    def forward(self, image_bgr_u8: torch.Tensor, score_threshold: float = SCORE_THRESHOLD
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        h, w = image_bgr_u8.shape[0], image_bgr_u8.shape[1]
        heat, log_size, offset, features = self.dnn1(self.prepare(image_bgr_u8))
        boxes, scores, classes = decode_peaks(heat.float(), log_size.float(), offset.float(),
                                              self.stride, score_threshold,
                                              self.max_detections, (h, w))
        batch_index = torch.zeros(boxes.shape[0], dtype=torch.long)
        embeddings = self.dnn2(features, boxes.to(features.dtype), batch_index)
        return boxes, scores, classes, embeddings.float()


# -- inference wrapper ----------------------------------------------------------------------------


@dataclasses.dataclass
class Detections:
    """What DNN1 and DNN2 give for one frame: boxes (N, 4) x1, y1, x2, y2 in pixels (camera.py
    convention), scores (N,) in [0, 1], classes (N,) indices into CLASSES, embeddings (N, D)
    float32 of unit length."""

    boxes: np.ndarray
    scores: np.ndarray
    classes: np.ndarray
    embeddings: np.ndarray

    def __len__(self) -> int:
        return len(self.scores)

    @property
    def class_names(self) -> list[str]:
        return [CLASSES[int(k)] for k in self.classes]


WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
WEIGHTS_FILE = "perception.pt"
TORCHSCRIPT_FILE = "perception.ts"


def load_model(path: Path | str | None = None) -> PerceptionModel:
    """The eager model from a weights file written by train.py (state dict and config)."""
    path = Path(path) if path is not None else WEIGHTS_DIR / WEIGHTS_FILE
    blob = torch.load(path, map_location="cpu", weights_only=True)
    model = PerceptionModel(ModelConfig.from_dict(json.loads(blob["config"])))
    model.load_state_dict(blob["state_dict"])
    return model.eval()


def save_model(model: PerceptionModel, path: Path | str) -> None:
    """State dict in float32 plus the config as JSON (loadable with weights_only=True)."""
    state = {k: v.detach().clone() for k, v in model.state_dict().items()}
    torch.save({"config": json.dumps(model.cfg.to_dict()), "state_dict": state}, path)


def export_torchscript(model: PerceptionModel, path: Path | str) -> torch.jit.ScriptModule:
    """The whole chain (prepare, DNN1, decoding, DNN2) scripted and frozen (batch norm folded,
    weights inlined); the score threshold stays an argument of forward."""
    model = model.eval()
    scripted = torch.jit.script(model)
    frozen = torch.jit.freeze(scripted)
    frozen.save(str(path))
    return frozen


class Detector:
    """Detection and identity embedding of numpy BGR frames on the CPU.

    backend: 'eager' (fp32 PyTorch, batch norm folded), 'torchscript' (the exported file, or the
    model scripted and frozen here), with channels_last and bf16 autocast as options of eager.
    score_threshold: minimum peak score of a detection."""

    def __init__(self, weights: Path | str | None = None, *,
                 score_threshold: float = SCORE_THRESHOLD, max_detections: int = 128,
                 backend: str = "eager", channels_last: bool = False, bf16: bool = False,
                 torchscript_file: Path | str | None = None) -> None:
        if backend not in ("eager", "torchscript"):
            raise ValueError(f"unknown backend {backend!r} (eager or torchscript)")
        self.backend = backend
        self.bf16 = bf16
        if backend == "torchscript" and torchscript_file is not None:
            self.model: Any = torch.jit.load(str(torchscript_file), map_location="cpu")
            self.score_threshold = score_threshold
            return
        model = load_model(weights)
        model.max_detections = max_detections
        fuse_conv_bn(model)
        if channels_last:
            model = model.to(memory_format=torch.channels_last)
        self.score_threshold = score_threshold
        if backend == "torchscript":
            self.model = torch.jit.freeze(torch.jit.script(model.eval()))
        else:
            self.model = model.eval()

    @torch.inference_mode()
    def detect(self, frame_bgr: np.ndarray) -> Detections:
        if frame_bgr.ndim != 3 or frame_bgr.shape[2] != 3 or frame_bgr.dtype != np.uint8:
            raise ValueError(f"frame must be H x W x 3 uint8 BGR, not {frame_bgr.shape} "
                             f"{frame_bgr.dtype}")
        image = torch.from_numpy(np.ascontiguousarray(frame_bgr))
        if self.bf16:
            with torch.autocast("cpu", dtype=torch.bfloat16):
                boxes, scores, classes, emb = self.model(image, self.score_threshold)
        else:
            boxes, scores, classes, emb = self.model(image, self.score_threshold)
        return Detections(boxes.float().numpy(), scores.float().numpy(),
                          classes.numpy().astype(np.int64),
                          emb.float().numpy().astype(np.float32))


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())

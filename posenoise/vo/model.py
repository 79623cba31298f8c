"""The learned VO model: a ResNet-18 regressing the SE(2) delta of an RGB-D observation pair.

The recipe is PointNav-VO's (Zhao et al., ICCV 2021) in EMQA's stripped-down
variant (RGB + depth only, no depth bins, no top-down projection):

    x (B, 8, H, W) = [rgb_t / 255 (3), depth_t / 10 m (1), rgb_t+1 / 255 (3), depth_t+1 / 10 m (1)]
      -> RunningNormalizer (per-channel running mean/variance, saved in the state_dict)
      -> ResNet-18 backbone (7x7/2 conv with 8 input channels, 3x3/2 max-pool, 4 stages of 2
         BasicBlocks at widths w, 2w, 4w, 8w; GroupNorm(16); w = 32 "half width" by default)
         -> (B, 8w, h, w') with h = ceil(H / 32), w' = ceil(W / 32)
      -> compression: 3x3 conv 8w -> C, GroupNorm(1, C), ReLU -> (B, C, h, w')
      -> head: Flatten, Dropout(0.2), Linear(C h w' -> 512), ReLU, Dropout(0.2), Linear(512 -> 3)
      -> delta (B, 3) = (dx, dz, dyaw) of frame t+1 in frame t: metres, metres, radians.

With ``predict_logvar=True`` the last Linear has 6 outputs: the delta and a per-axis log-variance
(a heteroscedastic Gaussian head, trained with :func:`posenoise.vo.losses.gaussian_nll_loss`);
this head is ours, not PointNav-VO's.

Compression channels (PointNav-VO's ``ResNetEncoder``: ``after_compression_flat_size = 2048``):

    C = max(1, round(2048 / (h * w'))),   h = ceil(H / 32),   w' = ceil(W / 32)

so the flattened feature ``C * h * w'`` is 2048 up to rounding (64x64: h w' = 4, C = 512;
96x72: 9, C = 228, 2052; 320x240: 80, C = 26, 2080). Above about 4096 output cells (inputs over
~2000 px a side) C stays 1 and the flat size grows as h w'.

Convention (see :mod:`posenoise.geometry`): Habitat frame, x right, the agent looks along -z;
``dyaw > 0`` is a left turn. Input layout as ``(B, C, H, W)`` with ``H`` rows and ``W`` columns;
``input_hw`` arguments are ``(H, W)``.
"""

from __future__ import annotations

from typing import Callable, NamedTuple, Sequence

import numpy as np
import torch
from torch import Tensor, nn

from posenoise.datasets.vo_pairs import DEPTH_NORM_M
from posenoise.errors import PosenoiseError
from posenoise.seeding import Dropout, init_parameters, isolated

__all__ = [
    "VOError",
    "IN_CHANNELS",
    "MAX_DEPTH_M",
    "OUTPUT_GAIN",
    "AFTER_COMPRESSION_FLAT_SIZE",
    "make_input",
    "group_norm",
    "RunningNormalizer",
    "ResNetBackbone",
    "backbone_output_hw",
    "check_input_hw",
    "compression_channels",
    "VOOutput",
    "VOModel",
    "ActionBound",
    "NUM_ACTION_IDS",
    "vo_resnet18_half",
    "vo_resnet18_full",
]

IN_CHANNELS = 8  # [rgb_t (3), depth_t (1), rgb_t+1 (3), depth_t+1 (1)]
NUM_ACTION_IDS = 4  # Habitat's ids 0 stop, 1 move_forward, 2 turn_left, 3 turn_right (an embedding row each)
MAX_DEPTH_M = DEPTH_NORM_M  # depth is scaled to [0, 1] over 0-10 m: one place, the pair datasets
AFTER_COMPRESSION_FLAT_SIZE = 2048  # PointNav-VO's flattened feature size
TOTAL_STRIDE = 32  # conv1 (2) x max-pool (2) x layer2-4 (2 each)
# Gain of the output layer's orthogonal init (PointNav-VO: 1). Measured on the quick profile under
# ILQR 1x noise (forward pairs, 64x64): with gain 1 the first outputs are ~10x the targets and the
# model sat on a constant predictor for all of 1,250 Adam steps (val MAE = the targets' spread); with
# 0.01 (and the bias at the targets' mean) it measured the motion from the first epoch.
OUTPUT_GAIN = 0.01


class VOError(PosenoiseError, ValueError):
    """A VO model input or configuration that cannot work: wrong shape, image too small, bad width."""


# --------------------------------------------------------------------------------------------
# Input
# --------------------------------------------------------------------------------------------


def _as_tensor(a: "np.ndarray | Tensor") -> Tensor:
    return a if isinstance(a, Tensor) else torch.from_numpy(np.ascontiguousarray(a))


def make_input(
    rgb_t: "np.ndarray | Tensor",
    depth_t: "np.ndarray | Tensor",
    rgb_tp1: "np.ndarray | Tensor",
    depth_tp1: "np.ndarray | Tensor",
    *,
    max_depth_m: float = MAX_DEPTH_M,
) -> Tensor:
    """Stack an observation pair into the model input.

    Args:
        rgb_t, rgb_tp1: ``(B, H, W, 3)`` uint8 RGB of the frames before and after the action
            (numpy arrays or tensors).
        depth_t, depth_tp1: ``(B, H, W)`` float depth, metres; 0 (or non-finite) = invalid.
        max_depth_m: depth that maps to 1; farther depth is clipped to 1.

    Returns:
        ``(B, 8, H, W)`` float32 tensor ``[rgb_t / 255, depth_t / max_depth_m, rgb_tp1 / 255,
        depth_tp1 / max_depth_m]``, every value in ``[0, 1]`` (invalid depth -> 0), on the device
        of ``rgb_t``.

    Raises:
        VOError: shapes that disagree or are not ``(B, H, W, 3)`` / ``(B, H, W)``, or a
            non-positive ``max_depth_m``.
    """
    if not max_depth_m > 0:
        raise VOError(f"max_depth_m must be > 0 metres. Got {max_depth_m}")
    rgbs = [_as_tensor(rgb_t), _as_tensor(rgb_tp1)]
    depths = [_as_tensor(depth_t), _as_tensor(depth_tp1)]
    shape = tuple(rgbs[0].shape)
    if len(shape) != 4 or shape[-1] != 3:
        raise VOError(f"rgb_t must have shape (B, H, W, 3) uint8. Got shape {shape}")
    for name, rgb in zip(("rgb_t", "rgb_tp1"), rgbs):
        if tuple(rgb.shape) != shape:
            raise VOError(f"{name} must have shape {shape} like rgb_t. Got shape {tuple(rgb.shape)}")
        if rgb.dtype != torch.uint8:
            raise VOError(f"{name} must be uint8 RGB in 0-255. Got dtype {rgb.dtype}")
    for name, depth in zip(("depth_t", "depth_tp1"), depths):
        if tuple(depth.shape) != shape[:3]:
            raise VOError(f"{name} must have shape {shape[:3]} (B, H, W) metres. Got shape {tuple(depth.shape)}")
    device = rgbs[0].device
    channels = []
    for rgb, depth in zip(rgbs, depths):
        # the same float32 arithmetic as posenoise.datasets.vo_pairs.pair_input (bit-identical inputs)
        channels.append(rgb.to(device).permute(0, 3, 1, 2).to(torch.float32) * np.float32(1.0 / 255.0))
        d = depth.to(device=device, dtype=torch.float32)
        d = torch.nan_to_num(d, nan=0.0, posinf=0.0, neginf=0.0)
        channels.append((d * np.float32(1.0 / float(max_depth_m))).clamp(0.0, 1.0).unsqueeze(1))
    return torch.cat(channels, dim=1).contiguous()


def _check_input(x: Tensor, input_hw: tuple[int, int] | None = None) -> None:
    if x.ndim != 4 or x.shape[1] != IN_CHANNELS:
        raise VOError(
            f"VO input must have shape (B, {IN_CHANNELS}, H, W) = [rgb_t, depth_t, rgb_t+1, depth_t+1]. "
            f"Got shape {tuple(x.shape)}; build it with make_input"
        )
    if not x.is_floating_point():
        raise VOError(f"VO input must be floating point (RGB / 255, depth / 10 m). Got dtype {x.dtype}")
    if input_hw is not None and tuple(x.shape[-2:]) != input_hw:
        raise VOError(
            f"this model was built for (H, W) = {input_hw}; got an input of (H, W) = {tuple(x.shape[-2:])}. "
            "Resize the observations or build a model for that size"
        )


# --------------------------------------------------------------------------------------------
# Layers
# --------------------------------------------------------------------------------------------


def group_norm(num_channels: int, *, num_groups: int = 16) -> nn.GroupNorm:
    """GroupNorm with ``num_groups`` groups where ``num_channels`` allows, else the largest divisor.

    PointNav-VO uses ``ngroups = baseplanes // 2`` = 16 groups for the half-width ResNet; the
    groups must divide the channels, so e.g. 8 channels get 8 groups.
    """
    groups = max(g for g in range(1, num_groups + 1) if num_channels % g == 0)
    return nn.GroupNorm(groups, num_channels)


class RunningNormalizer(nn.Module):
    """Per-channel running mean/variance normaliser: ``(x - mean) / sqrt(var + eps)``.

    The statistics are over every pixel of every sample seen in training mode, merged batch by
    batch with Chan et al.'s parallel update (exact: equal to the population mean/variance of
    all the data seen). They are float64 buffers ``mean (C,)``, ``var (C,)`` and ``count ()``,
    so they live in the ``state_dict`` (PointNav-VO's ``RunningMeanAndVar``). In eval mode they
    are frozen. Before any update, ``mean = 0`` and ``var = 1``: the identity up to ``eps``.

    Shapes: ``(B, C, H, W)`` -> ``(B, C, H, W)``, same dtype.
    """

    def __init__(self, num_channels: int, *, eps: float = 1e-5) -> None:
        super().__init__()
        if num_channels < 1:
            raise VOError(f"num_channels must be >= 1. Got {num_channels}")
        self.num_channels = num_channels
        self.eps = eps
        self.register_buffer("mean", torch.zeros(num_channels, dtype=torch.float64))
        self.register_buffer("var", torch.ones(num_channels, dtype=torch.float64))
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))
        # data-parallel training sets this to posenoise.distributed.DataParallel.moments: x's share of a
        # global batch -> (count, mean, m2) of the whole batch, so every process merges the same statistics
        self.reduce: Callable[[Tensor], tuple[float, Tensor, Tensor]] | None = None

    @torch.no_grad()
    def update(self, x: Tensor) -> None:
        """Merge the statistics of ``x (B, C, H, W)`` into the running ones (Chan's update)."""
        if self.reduce is not None:  # data-parallel: the global batch's statistics (collective: every rank calls)
            n_b, mean_b, m2_b = self.reduce(x)
            if n_b == 0:
                return
        else:  # one float64 copy of x, reduced over (B, H, W) in place (no transposed copy, no squares tensor)
            xs = x.detach().to(torch.float64, copy=True)
            n_b = float(xs.numel() // self.num_channels)
            if n_b == 0:
                return
            mean_b = xs.mean(dim=(0, 2, 3))
            xs -= mean_b[None, :, None, None]
            m2_b = xs.mul_(xs).sum(dim=(0, 2, 3))
        n_a = self.count
        n = n_a + n_b
        delta = mean_b - self.mean
        m2 = self.var * n_a + m2_b + delta**2 * n_a * n_b / n
        self.mean += delta * (n_b / n)
        self.var.copy_(m2 / n)
        self.count.copy_(n)

    def forward(self, x: Tensor) -> Tensor:
        if x.ndim != 4 or x.shape[1] != self.num_channels:
            raise VOError(f"RunningNormalizer expects (B, {self.num_channels}, H, W). Got shape {tuple(x.shape)}")
        if self.training:
            self.update(x)
        mean = self.mean.to(x.dtype)[None, :, None, None]
        inv_std = torch.rsqrt(self.var + self.eps).to(x.dtype)[None, :, None, None]
        return (x - mean) * inv_std

    def extra_repr(self) -> str:
        return f"{self.num_channels}, eps={self.eps}"


class BasicBlock(nn.Module):
    """ResNet's basic residual block: ``relu(norm2(conv2(relu(norm1(conv1(x))))) + shortcut(x))``, two
    3x3 convolutions (the first with ``stride``) without bias, the shortcut ``downsample`` or the identity.

    Written here rather than imported from torchvision (importing torchvision costs each process
    about 1.5 s, most of it torch._dynamo pulled in by torchvision.ops); it is the same block as
    torchvision's ``BasicBlock``: the same submodule names and order (``conv1, bn1, relu, conv2, bn2,
    downsample``), so the state dicts, the order of the initialisation's draws and the sums match.
    """

    expansion = 1

    def __init__(self, inplanes: int, planes: int, stride: int = 1, downsample: nn.Module | None = None, *,
                 norm_layer: Callable[[int], nn.Module]) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, kernel_size=3, stride=stride, padding=1, bias=False)
        self.bn1 = norm_layer(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(planes, planes, kernel_size=3, stride=1, padding=1, bias=False)
        self.bn2 = norm_layer(planes)
        self.downsample = downsample
        self.stride = stride

    def forward(self, x: Tensor) -> Tensor:
        out = self.bn2(self.conv2(self.relu(self.bn1(self.conv1(x)))))
        out += x if self.downsample is None else self.downsample(x)
        return self.relu(out)


class ResNetBackbone(nn.Module):
    """ResNet-18 trunk (no pooling head) built from :class:`BasicBlock`.

    ``conv1`` 7x7 stride 2 from ``in_channels``, norm, ReLU, 3x3/2 max-pool, then four stages of
    ``layers[i]`` blocks at widths ``base_width * (1, 2, 4, 8)`` with strides ``(1, 2, 2, 2)``.

    Departures from torchvision's ``resnet18``: ``in_channels`` (8) instead of 3, a ``base_width``
    (32 in PointNav-VO's habitat-baselines variant, 64 in torchvision), GroupNorm instead of
    BatchNorm, no average pool / fc. Departure from habitat-baselines' ResNet: the blocks are
    torchvision's (:class:`BasicBlock`: same conv/norm/ReLU order, the downsample norm is ``norm_layer``).

    Shapes: ``(B, in_channels, H, W)`` -> ``(B, 8 * base_width, ceil(H / 32), ceil(W / 32))``.
    """

    def __init__(
        self,
        *,
        in_channels: int = IN_CHANNELS,
        base_width: int = 32,
        layers: Sequence[int] = (2, 2, 2, 2),
        norm_layer: Callable[[int], nn.Module] = group_norm,
    ) -> None:
        super().__init__()
        if base_width < 1 or len(layers) != 4 or min(layers) < 1:
            raise VOError(f"base_width must be >= 1 and layers 4 positive counts. Got {base_width}, {tuple(layers)}")
        self.norm_layer = norm_layer
        self.inplanes = base_width
        self.conv1 = nn.Conv2d(in_channels, base_width, kernel_size=7, stride=2, padding=3, bias=False)
        self.norm1 = norm_layer(base_width)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        self.layer1 = self._make_layer(base_width, layers[0], stride=1)
        self.layer2 = self._make_layer(base_width * 2, layers[1], stride=2)
        self.layer3 = self._make_layer(base_width * 4, layers[2], stride=2)
        self.layer4 = self._make_layer(base_width * 8, layers[3], stride=2)
        self.out_channels = base_width * 8 * BasicBlock.expansion
        self.init_weights(None)

    @torch.no_grad()
    def init_weights(self, generator: torch.Generator | None) -> None:
        """torchvision's initialisation: convolutions ``kaiming_normal_`` (fan out, ReLU), norms ones
        and zeros; drawn from ``generator`` (None: torch's global generator)."""
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu", generator=generator)
            elif isinstance(m, (nn.GroupNorm, nn.BatchNorm2d)) and m.affine:
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def _make_layer(self, planes: int, blocks: int, *, stride: int) -> nn.Sequential:
        downsample = None
        if stride != 1 or self.inplanes != planes * BasicBlock.expansion:
            downsample = nn.Sequential(
                nn.Conv2d(self.inplanes, planes * BasicBlock.expansion, kernel_size=1, stride=stride, bias=False),
                self.norm_layer(planes * BasicBlock.expansion),
            )
        out = [BasicBlock(self.inplanes, planes, stride, downsample, norm_layer=self.norm_layer)]
        self.inplanes = planes * BasicBlock.expansion
        out += [BasicBlock(self.inplanes, planes, norm_layer=self.norm_layer) for _ in range(1, blocks)]
        return nn.Sequential(*out)

    def forward(self, x: Tensor) -> Tensor:
        x = self.maxpool(self.relu(self.norm1(self.conv1(x))))
        return self.layer4(self.layer3(self.layer2(self.layer1(x))))


def backbone_output_hw(input_hw: tuple[int, int]) -> tuple[int, int]:
    """Spatial size ``(h, w)`` of the backbone output for an ``(H, W)`` input.

    Each of the five stride-2 layers (7x7 conv pad 3, 3x3 max-pool pad 1, three 3x3 convs pad 1)
    maps ``n -> floor((n - 1) / 2) + 1 = ceil(n / 2)``, so ``h = ceil(H / 32)``, ``w = ceil(W / 32)``
    (PointNav-VO: ``ceil(size * final_spatial_compress)`` with ``1 / 2**5``).
    """
    h, w = input_hw
    for _ in range(5):
        h, w = (h - 1) // 2 + 1, (w - 1) // 2 + 1
    return h, w


def compression_channels(input_hw: tuple[int, int], *, flat_size: int = AFTER_COMPRESSION_FLAT_SIZE) -> int:
    """``C = max(1, round(flat_size / (h * w)))`` with ``(h, w) = backbone_output_hw(input_hw)``."""
    h, w = backbone_output_hw(input_hw)
    return max(1, int(round(flat_size / (h * w))))


# --------------------------------------------------------------------------------------------
# Model
# --------------------------------------------------------------------------------------------


class VOOutput(NamedTuple):
    """The VO prediction for a batch of observation pairs.

    Attributes:
        delta: ``(B, 3)`` ``(dx, dz, dyaw)`` of frame t+1 in frame t: metres, metres, radians.
        logvar: ``(B, 3)`` log-variances of the three axes (log m^2, log m^2, log rad^2), or
            ``None`` for a model built without ``predict_logvar``.
    """

    delta: Tensor
    logvar: Tensor | None = None


def check_input_hw(input_hw: Sequence[int]) -> tuple[int, int]:
    """``(H, W)`` of an input size the model can take (at least its total stride a side), else VOError."""
    try:
        h, w = (int(v) for v in input_hw)
    except (TypeError, ValueError):
        raise VOError(f"input_hw must be (H, W), two integers. Got {input_hw!r}") from None
    if h < TOTAL_STRIDE or w < TOTAL_STRIDE:
        raise VOError(
            f"input (H, W) = ({h}, {w}) is too small for the ResNet-18 backbone (total stride {TOTAL_STRIDE}): "
            f"use images of at least {TOTAL_STRIDE}x{TOTAL_STRIDE} pixels"
        )
    return h, w


class VOModel(nn.Module):
    """PointNav-VO's regression network for one action (see the module docstring).

    Args:
        input_hw: ``(H, W)`` of the input images, pixels (each >= 32); fixes the head's size.
        base_width: width of the first ResNet stage (32 = half width, PointNav-VO; 64 = torchvision).
        layers: BasicBlocks per stage ((2, 2, 2, 2) = ResNet-18).
        norm_layer: ``callable(num_channels) -> nn.Module`` used throughout the backbone.
        hidden_size: width of the hidden Linear layer (512).
        dropout_p: dropout before each Linear layer (0.2).
        flat_size: target flattened feature size after the compression (2048).
        predict_logvar: also predict per-axis log-variances (6 outputs instead of 3).
        normalize_inputs: apply the :class:`RunningNormalizer` (PointNav-VO's
            ``normalize_visual_inputs``; the normaliser is always present in the state_dict).
        output_gain: gain of the output layer's orthogonal init (:data:`OUTPUT_GAIN` = 0.01;
            PointNav-VO's is 1). Start the bias at the targets' mean with :meth:`set_output_bias`.
        generator: draw every initial weight from this generator (None: torch's global one, as
            ``nn`` layers do). The dropout masks come from the generator set with
            :func:`posenoise.seeding.use_generator`.
        action_embedding: 0 (default): a model for one action, PointNav-VO's. ``E > 0``: one model
            for every action, the action an input (ours; Partsey et al. condition one network on
            the action likewise): a learned ``E``-vector per Habitat action id (:data:`ACTION_IDS`)
            is appended to the flattened features before the hidden layer, and a learned per-action
            offset (``action_bias``, the trainer starts it at each action's target mean) is added
            to the delta, so the shared output layer learns only what varies within an action.

    Shapes: ``forward((B, 8, H, W) float[, action (B,) int]) -> VOOutput(delta (B, 3), logvar (B, 3) | None)``;
    ``action`` is required with an action embedding and ignored without one.
    """

    def __init__(
        self,
        input_hw: Sequence[int],
        *,
        base_width: int = 32,
        layers: Sequence[int] = (2, 2, 2, 2),
        norm_layer: Callable[[int], nn.Module] = group_norm,
        hidden_size: int = 512,
        dropout_p: float = 0.2,
        flat_size: int = AFTER_COMPRESSION_FLAT_SIZE,
        predict_logvar: bool = False,
        normalize_inputs: bool = True,
        output_gain: float = OUTPUT_GAIN,
        generator: torch.Generator | None = None,
        action_embedding: int = 0,
    ) -> None:
        super().__init__()
        with isolated(generator is not None):  # the layers' default draws leave torch's global stream as it was
            self.input_hw = check_input_hw(input_hw)
            if not 0.0 <= dropout_p < 1.0:
                raise VOError(f"dropout_p must be in [0, 1). Got {dropout_p}")
            if hidden_size < 1 or flat_size < 1:
                raise VOError(f"hidden_size and flat_size must be >= 1. Got {hidden_size}, {flat_size}")
            self.predict_logvar = bool(predict_logvar)
            self.normalize_inputs = bool(normalize_inputs)

            self.normalizer = RunningNormalizer(IN_CHANNELS)
            self.backbone = ResNetBackbone(
                in_channels=IN_CHANNELS, base_width=base_width, layers=layers, norm_layer=norm_layer
            )
            self.feature_hw = backbone_output_hw(self.input_hw)
            c = compression_channels(self.input_hw, flat_size=flat_size)
            self.compression = nn.Sequential(
                nn.Conv2d(self.backbone.out_channels, c, kernel_size=3, padding=1, bias=False),
                nn.GroupNorm(1, c),
                nn.ReLU(inplace=True),
            )
            self.flat_size = c * self.feature_hw[0] * self.feature_hw[1]
            n_out = 6 if self.predict_logvar else 3
            if isinstance(action_embedding, bool) or not isinstance(action_embedding, int) or action_embedding < 0:
                raise VOError(f"action_embedding must be an integer >= 0. Got {action_embedding!r}")
            self.action_embedding = int(action_embedding)
            if self.action_embedding:
                self.action_embed = nn.Embedding(NUM_ACTION_IDS, self.action_embedding)
                self.action_bias = nn.Embedding(NUM_ACTION_IDS, 3)
            self.head = nn.Sequential(
                nn.Flatten(),
                Dropout(dropout_p),
                nn.Linear(self.flat_size + self.action_embedding, hidden_size),
                nn.ReLU(inplace=True),
                Dropout(dropout_p),
                nn.Linear(hidden_size, n_out),
            )
            # PointNav-VO initialises the output layer orthogonally (gain 1) with zero bias; we scale
            # it down (OUTPUT_GAIN, see there) and the trainer sets the bias to the targets' mean.
            if not output_gain > 0:
                raise VOError(f"output_gain must be > 0. Got {output_gain}")
            self.output_gain = float(output_gain)
            self.init_weights(generator)
        # the convolutions in channels-last layout (NHWC; their input is made so in features()): oneDNN's
        # faster kernels on the CPU, and CUDA's tensor cores under autocast. The values are the same
        # (converted after they are drawn), the layout only changes the order of the float sums
        self.backbone.to(memory_format=torch.channels_last)
        self.compression.to(memory_format=torch.channels_last)

    @torch.no_grad()
    def init_weights(self, generator: torch.Generator | None) -> None:
        """Every initial weight, drawn from ``generator`` (None: torch's global generator): PyTorch's
        defaults for the Linear layers, torchvision's for the backbone and the compression conv, and
        the output layer orthogonal with :attr:`output_gain` and a zero bias."""
        if generator is not None:  # (the backbone drew its own from the global generator when it was built)
            init_parameters(self, generator)
            self.backbone.init_weights(generator)
        nn.init.kaiming_normal_(self.compression[0].weight, mode="fan_out", nonlinearity="relu", generator=generator)
        nn.init.orthogonal_(self.head[-1].weight, gain=self.output_gain, generator=generator)
        nn.init.zeros_(self.head[-1].bias)
        if self.action_embedding:
            nn.init.zeros_(self.action_bias.weight)

    def output_offset(self, action: int | None = None) -> Tensor:
        """The ``(3,)`` parameter view the delta's constant offset lives in (the output bias, or with an
        action embedding ``action``'s row of ``action_bias``): what bias calibration shifts."""
        if self.action_embedding:
            if action is None:
                raise VOError("a model with an action embedding has one offset per action: pass the action")
            return self.action_bias.weight[int(action)]
        return self.head[-1].bias[:3]

    @torch.no_grad()
    def set_output_bias(self, delta: "Sequence[float] | Tensor") -> None:
        """Set the bias of the delta outputs to ``delta (3,)`` (the trainer: the training targets' mean)."""
        d = torch.as_tensor(delta, dtype=self.head[-1].bias.dtype).reshape(-1)
        if d.numel() != 3 or not torch.isfinite(d).all():
            raise VOError(f"the output bias is a finite (dx, dz, dyaw) triple. Got {d.tolist()}")
        self.head[-1].bias[:3] = d

    @torch.no_grad()
    def set_action_offsets(self, deltas: dict[int, "Sequence[float]"]) -> None:
        """Start ``action_bias`` at ``{action id: (dx, dz, dyaw)}`` (the trainer: each action's target mean)."""
        for a, d in deltas.items():
            self.output_offset(a).copy_(torch.as_tensor(d, dtype=self.action_bias.weight.dtype))

    def features(self, x: Tensor) -> Tensor:
        """``(B, 8, H, W)`` -> compressed features ``(B, C, h, w)``."""
        _check_input(x, self.input_hw)
        if self.normalize_inputs:
            x = self.normalizer(x)
        return self.compression(self.backbone(x.contiguous(memory_format=torch.channels_last)))

    def forward(self, x: Tensor, action: Tensor | None = None) -> VOOutput:
        """Predict the delta of each pair.

        Args:
            x: ``(B, 8, H, W)`` float input from :func:`make_input` with ``(H, W) == input_hw``.
            action: ``(B,)`` Habitat action ids; required with an action embedding.

        Returns:
            :class:`VOOutput` with ``delta (B, 3)`` ``(dx m, dz m, dyaw rad)`` and ``logvar (B, 3)``
            (or ``None`` without ``predict_logvar``).
        """
        if self.action_embedding and (action is None or action.shape != (x.shape[0],) or action.is_floating_point()):
            raise VOError(f"a model with an action embedding needs the (B,) action ids of its {x.shape[0]} pairs")
        feats = self.features(x).float()
        # the head in float32 whatever the autocast around it: its output bias holds each action's mean
        # motion, and bfloat16 would round a 0.25 m step to about 0.5 mm (a no-op on the CPU, float32 already)
        with torch.autocast(device_type=x.device.type, enabled=False):
            if not self.action_embedding:
                out = self.head(feats)
            else:
                a = action.to(torch.int64)
                f = torch.cat([self.head[0](feats), self.action_embed(a)], dim=1)
                out = self.head[1:](f)
                out = torch.cat([out[:, :3] + self.action_bias(a), out[:, 3:]], dim=1)
        if self.predict_logvar:
            return VOOutput(out[:, :3], out[:, 3:])
        return VOOutput(out, None)


def vo_resnet18_half(
    input_hw: Sequence[int],
    *,
    predict_logvar: bool = False,
    norm_layer: Callable[[int], nn.Module] = group_norm,
    dropout_p: float = 0.2,
    normalize_inputs: bool = True,
) -> VOModel:
    """PointNav-VO's model: ResNet-18 at half width (32-64-128-256), GroupNorm(16), not pretrained.

    Arguments as :class:`VOModel`; use :class:`VOModel` itself for other widths or depths.
    """
    return VOModel(
        input_hw,
        base_width=32,
        norm_layer=norm_layer,
        dropout_p=dropout_p,
        predict_logvar=predict_logvar,
        normalize_inputs=normalize_inputs,
    )


def vo_resnet18_full(
    input_hw: Sequence[int],
    *,
    predict_logvar: bool = False,
    norm_layer: Callable[[int], nn.Module] = group_norm,
    dropout_p: float = 0.2,
    normalize_inputs: bool = True,
) -> VOModel:
    """Full-width ResNet-18 (64-128-256-512, torchvision's widths), GroupNorm(16), not pretrained.

    About 2.5x slower than the half-width model on CPU (measured on 2 cores). Arguments as :class:`VOModel`.
    """
    return VOModel(
        input_hw,
        base_width=64,
        norm_layer=norm_layer,
        dropout_p=dropout_p,
        predict_logvar=predict_logvar,
        normalize_inputs=normalize_inputs,
    )


class ActionBound(nn.Module):
    """A model with an action embedding, bound to one action: ``forward(x)`` predicts every pair as
    that action, so it stands where a per-action model stands (prediction, TTA, evaluation)."""

    def __init__(self, model: VOModel, action: int) -> None:
        super().__init__()
        if not model.action_embedding:
            raise VOError("ActionBound binds a model with an action embedding")
        self.model, self.action = model, int(action)

    @property
    def input_hw(self) -> tuple[int, int]:
        return self.model.input_hw

    def output_offset(self) -> Tensor:
        return self.model.output_offset(self.action)

    def forward(self, x: Tensor) -> VOOutput:
        return self.model(x, torch.full((x.shape[0],), self.action, dtype=torch.int64, device=x.device))

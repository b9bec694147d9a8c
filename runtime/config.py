"""The network's configuration: one dataclass, three presets, and the ablation switches.

``ModelConfig`` is plain data (no torch) so that the ONNX runtime can rebuild it from the
model file's metadata alone (``to_json`` / ``from_json``). Sizes of every layer follow
from it; nothing in the network is tied to one input size.

Presets:
- ``paper``: as published (ResNet-101 dilated + ASPP, 704x256 input, 0.15 m, 600x200 BEV).
- ``small``: the bundled CPU model (ResNet-18-style trunk at reduced width, 352x128 input,
  0.5 m, 180x60 BEV).
- ``long``: the CPU study preset for long range: the ``small`` network on a horizon band
  of the image (rows 44.5-87.5 % of a 1600x900 CAM_FRONT, i.e. from ~4 deg above the horizon
  down to the ground ~6.6 m ahead) at 352x224, so that the 30-90 m road spans ~24 input rows
  and 3 feature rows (small: ~6.5 rows, under one feature row), with image tokens at
  stride 16 (14x22 instead of 4x11).
- ``tiny``: for tests (a training step well under a second).

Variants (baselines and the paper's Table IV ablations), applied with ``with_variant``:
``superfusion`` (everything on), ``camera_only`` (LSS), ``lidar_only`` (PointPillars),
``concat`` (LSS + PointPillars concatenated: no depth prior, no depth supervision, no
LiDAR prediction, no alignment), ``hdmapnet_fusion`` (HDMapNet's fusion: its MLP view
transformer for the camera instead of LSS, concatenated with PointPillars),
``bevfusion`` (BEVFusion-MIT: LSS without depth supervision, a conv fuser over the
concatenation), ``no_depth_supervision``,
``no_depth_prior``, ``no_lidar_prediction``, ``no_cross_attention``, ``no_bev_alignment``;
and the paper's Table V module alternatives, each SuperFusion with one module swapped:
``align_conv`` (BEVFusion-MIT's ConvAlign: a conv fuser over the concatenation instead of
the flow warp), ``align_dynamic`` (BEVFusion-PKU's DynamicAlign: that conv fuser followed by
a channel gate from the global average), ``depth_channel_bin`` (the depth channel holds the
centre of each return's depth bin instead of its depth), ``depth_encoder`` (RGB and sparse
depth each through a small conv encoder, the two feature maps concatenated as the trunk's
input, instead of a 4th input channel) and ``depth_encoder_bin`` (both).
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field

from .errors import ConfigError
from .grid import DEFAULT_LINE_WIDTH_M, X_RANGE, Y_RANGE, BEVGrid
from .types import CLASSES, EMBEDDING_DIM, NUM_DIRECTIONS

CONFIG_VERSION = 1

#: ONNX metadata key holding ``ModelConfig.to_json()`` (see ``ModelConfig.from_metadata``).
METADATA_KEY = "superfusion.config"
#: metadata key of a non-default pooling (absent: "segment-sum", the files exported before it)
POOLING_KEY = "superfusion.pooling"
#: metadata key an int8 export carries (its quantisation settings)
QUANT_KEY = "superfusion.quantization"

#: Columns of the per-point LiDAR features built by ``runtime.pillars`` (15).
POINT_FEATURES = (
    "x", "y", "z", "intensity", "dt", "count",
    "dx_mean", "dy_mean", "dz_mean", "x_mean", "y_mean", "z_mean",
    "dx_centre", "dy_centre", "dz_centre",
)

VARIANTS = (
    "superfusion", "camera_only", "lidar_only", "concat", "hdmapnet_fusion", "bevfusion", "no_depth_supervision",
    "no_depth_prior", "no_lidar_prediction", "no_cross_attention", "no_bev_alignment",
    "align_conv", "align_dynamic", "depth_channel_bin", "depth_encoder", "depth_encoder_bin", "public",
)
CAMERA_VIEWS = ("lss", "mlp")
FUSERS = ("concat", "conv", "dynamic")
DEPTH_PRIOR_VALUES = ("raw", "bin")
DEPTH_PRIOR_INPUTS = ("channel", "encoder")
#: ``architecture``: this project's modules, or the authors' released network (export/public.py)
ARCHITECTURES = ("project", "public")
#: ``preprocessing``: this project's input conventions, or the authors' (docs/public-model.md)
PREPROCESSINGS = ("project", "public")

_BACKBONES = {"resnet18", "resnet34", "resnet50", "resnet101", "efficientnet-lite0"}
#: presets that may use the EfficientNet-Lite0 trunk (ImageNet weights, the ``imagenet`` extra)
_LITE_PRESETS = ("small", "long", "tiny")


@dataclass
class ModelConfig:
    """Everything that fixes the network's shapes and behaviour.

    Units: metres for the grid and depths, pixels for image sizes. ``image_size`` is
    (width, height) of the network input; the camera features are at ``feature_stride``.
    """

    preset: str = "small"
    variant: str = "superfusion"
    # BEV grid (ego frame, docs/design.md): x forward, y left, one z bin over z_range
    resolution: float = 0.5
    x_range: tuple[float, float] = X_RANGE
    y_range: tuple[float, float] = Y_RANGE
    z_range: tuple[float, float] = (-10.0, 10.0)
    # camera branch
    image_size: tuple[int, int] = (352, 128)
    # rows kept of the source image before the resize, as fractions of its height (top,
    # bottom); (0, 1) = the whole image (the paper: no crop)
    image_crop: tuple[float, float] = (0.0, 1.0)
    # Gaussian sigma (network-input pixels) of a blur over the image rows above the ground
    # x_range[1] ahead (sky, buildings, far traffic: runtime.preprocess.blur_above_ground_row),
    # in training and inference alike; 0 = off. Keeps the camera branch from reading ground
    # classes off the view above the road (docs/realism.md, "What the camera reads as crossings")
    horizon_blur: float = 0.0
    feature_stride: int = 8
    token_stride: int = 32  # image tokens (attention K/V) from the trunk stage at this stride
    camera_backbone: str = "resnet18"
    camera_width: int = 32  # channels of the trunk's first stage (64 in a standard ResNet)
    camera_dilated: bool = False  # dilate the last two stages (output stride 8, DeepLabV3)
    depth_head: str = "conv"  # "aspp" (DeepLabV3 head) or "conv"
    aspp_channels: int = 128
    context_channels: int = 64
    depth_min: float = 2.0
    depth_max: float = 90.0
    depth_step: float = 1.0
    depth_prior_scale: float = 90.0  # 4th image channel = clip(depth_m / scale, 0, 1); 0 = no return
    depth_prior_values: str = "raw"  # raw: each return's depth | bin: the centre of its depth bin
    depth_prior_input: str = "channel"  # channel: a 4th input channel | encoder: a conv encoder per input
    depth_encoder_channels: int = 8  # channels of each of the two encoders (depth_prior_input "encoder")
    # LiDAR branch
    lidar_sweeps: int = 3
    lidar_min_distance: float = 2.2  # points closer than this (xy, ego) are dropped
    pillar_channels: int = 64
    lidar_channels: tuple[int, int, int] = (32, 64, 128)
    lidar_out_channels: int = 64
    # image-guided BEV prediction module
    pred_channels: int = 128
    attention_heads: int = 4
    pred_full_resolution: bool = False  # first / last conv at full BEV size (paper) or at 1/2 (cheaper)
    # BEV decoder (ResNet-18-style trunk) and heads
    decoder_channels: tuple[int, int, int] = (32, 64, 128)
    decoder_stem_kernel: int = 3
    head_up_channels: int = 64  # each head's first up-block (1/2 resolution)
    head_channels: int = 32  # each head's second up-block (full resolution)
    # head sizes: tied to the class table and the conventions (runtime.types); validate()
    # refuses others, since the GT rasters, the losses and the vectoriser assume them
    line_width_m: float = DEFAULT_LINE_WIDTH_M  # GT raster line width in training (drawn odd px wide)
    num_classes: int = len(CLASSES)
    embedding_dim: int = EMBEDDING_DIM
    direction_bins: int = NUM_DIRECTIONS + 1
    # switches
    camera_view: str = "lss"  # lss (lift-splat with depth) | mlp (HDMapNet's view transformer, no depth)
    mlp_view_size: tuple[int, int] = (8, 22)  # (h, w) the front view is pooled to before the MLP
    fuser: str = "concat"  # concat | conv (BEVFusion's 3x3 conv + BN + ReLU over the concatenation)
    #        | dynamic (BEVFusion-PKU: that conv, then a channel gate from the global average)
    use_camera: bool = True
    use_lidar: bool = True
    depth_prior: bool = True
    depth_supervision: bool = True
    lidar_prediction: bool = True
    cross_attention: bool = True
    bev_alignment: bool = True
    # the authors' released network and their input conventions (variant "public"):
    # architecture "public" builds export/public.py's modules; preprocessing "public" makes
    # the runtime resize, project, lift and pillarise as their code does (runtime.public)
    architecture: str = "project"
    preprocessing: str = "project"
    max_points: int = 0  # LiDAR points kept, in arrival order (0 = all; the authors: 81,920)
    config_version: int = CONFIG_VERSION
    extra: dict = field(default_factory=dict)  # free-form provenance (training data, commit, ...)

    # ---- derived sizes -------------------------------------------------------------
    @property
    def grid(self) -> BEVGrid:
        return BEVGrid(self.resolution, self.x_range[0], self.x_range[1], self.y_range[0], self.y_range[1])

    @property
    def bev_shape(self) -> tuple[int, int]:
        """(H, W) of the BEV rasters: H along y, W along x."""
        return self.grid.shape

    @property
    def n_depth_bins(self) -> int:
        """Depth bins [depth_min + k step, depth_min + (k+1) step); class n_depth_bins = invalid."""
        return int(round((self.depth_max - self.depth_min) / self.depth_step))

    @property
    def depth_classes(self) -> int:
        return self.n_depth_bins + 1

    @property
    def feature_size(self) -> tuple[int, int]:
        """(h_f, w_f) of the camera context / depth maps."""
        w, h = self.image_size
        return h // self.feature_stride, w // self.feature_stride

    @property
    def trunk_stride(self) -> int:
        """Output stride of the camera trunk's last stage."""
        return 8 if self.camera_dilated else 32

    @property
    def token_size(self) -> tuple[int, int]:
        """(h, w) of the image token map (the trunk stage at ``token_stride``; the last stage
        when that is coarser than the trunk's output stride) used as attention K/V."""
        w, h = self.image_size
        s = min(self.token_stride, self.trunk_stride)
        return -(-h // s), -(-w // s)

    @property
    def point_features(self) -> int:
        """Feature columns the network's point encoder reads (15)."""
        return len(POINT_FEATURES)

    @property
    def point_columns(self) -> int:
        """Columns of the ``point_features`` input: the 15 features, plus with the public
        preprocessing a 16th, the point's mask (0 = a padded or out-of-grid point that the
        authors' code keeps in pillar (0, 0), where it counts in the mean but adds zero)."""
        return len(POINT_FEATURES) + (self.preprocessing == "public")

    # ---- checks and (de)serialisation -----------------------------------------------
    def validate(self) -> "ModelConfig":
        """Raise ``ConfigError`` naming the first inconsistent field."""
        if self.variant not in VARIANTS:
            raise ConfigError(f"variant: expected one of {VARIANTS}, got {self.variant!r}")
        for name, choices in (("camera_view", CAMERA_VIEWS), ("fuser", FUSERS),
                              ("depth_prior_values", DEPTH_PRIOR_VALUES), ("depth_prior_input", DEPTH_PRIOR_INPUTS),
                              ("architecture", ARCHITECTURES), ("preprocessing", PREPROCESSINGS)):
            if getattr(self, name) not in choices:
                raise ConfigError(f"{name}: expected one of {choices}, got {getattr(self, name)!r}")
        if self.max_points < 0:
            raise ConfigError(f"max_points: expected >= 0 (0 = no cap), got {self.max_points}")
        if self.architecture == "public":
            need = dict(use_camera=True, use_lidar=True, depth_prior=True, lidar_prediction=True,
                        cross_attention=True, bev_alignment=True, camera_view="lss", fuser="concat",
                        depth_prior_values="raw", depth_prior_input="channel", camera_dilated=True,
                        feature_stride=4, depth_head="aspp")
            for name, want in need.items():
                if getattr(self, name) != want:
                    raise ConfigError(f"{name}: the public architecture (the authors' network) needs {want!r}, "
                                      f"got {getattr(self, name)!r}")
            if self.camera_backbone not in ("resnet50", "resnet101"):
                raise ConfigError(f"camera_backbone: the public architecture needs a bottleneck ResNet "
                                  f"(resnet50 / resnet101), got {self.camera_backbone!r}")
        if self.preprocessing == "public" and tuple(self.image_crop) != (0.0, 1.0):
            raise ConfigError(f"image_crop: the public preprocessing resizes the whole image, expected (0, 1), "
                              f"got {self.image_crop}")
        if self.depth_encoder_channels < 1:
            raise ConfigError(f"depth_encoder_channels: expected >= 1, got {self.depth_encoder_channels}")
        if self.camera_view == "mlp" and (self.depth_supervision or self.depth_prior or self.bev_alignment
                                          or self.lidar_prediction):
            raise ConfigError("camera_view: 'mlp' has no depth and no camera BEV geometry to align; use it "
                              "without depth_supervision, depth_prior, bev_alignment and lidar_prediction")
        if self.camera_backbone not in _BACKBONES:
            raise ConfigError(f"camera_backbone: expected one of {sorted(_BACKBONES)}, got {self.camera_backbone!r}")
        if self.camera_backbone == "efficientnet-lite0":
            if self.preset not in _LITE_PRESETS:
                raise ConfigError(f"camera_backbone: 'efficientnet-lite0' is a trunk of the CPU presets "
                                  f"{_LITE_PRESETS}, got preset {self.preset!r}")
            if self.camera_dilated:
                raise ConfigError("camera_dilated: the 'efficientnet-lite0' trunk has no dilated form, expected False")
            if self.depth_prior and self.depth_prior_input != "channel":
                raise ConfigError(f"depth_prior_input: the 'efficientnet-lite0' trunk's pretrained stem reads the RGB "
                                  f"image (+ the depth channel), expected 'channel', got {self.depth_prior_input!r}")
        if self.depth_head not in ("aspp", "conv"):
            raise ConfigError(f"depth_head: expected 'aspp' or 'conv', got {self.depth_head!r}")
        if self.feature_stride not in (4, 8, 16):
            raise ConfigError(f"feature_stride: expected 4, 8 or 16, got {self.feature_stride}")
        for name, want in (("num_classes", len(CLASSES)), ("embedding_dim", EMBEDDING_DIM),
                           ("direction_bins", NUM_DIRECTIONS + 1)):
            if getattr(self, name) != want:
                raise ConfigError(f"{name}: expected {want} (runtime.types), got {getattr(self, name)}")
        if self.token_stride not in (8, 16, 32):
            raise ConfigError(f"token_stride: expected 8, 16 or 32, got {self.token_stride}")
        if not (self.horizon_blur >= 0.0):
            raise ConfigError(f"horizon_blur: expected a blur sigma >= 0 pixels (0: off), got {self.horizon_blur}")
        if self.preprocessing == "public" and self.horizon_blur:
            raise ConfigError(f"horizon_blur: the public preprocessing has none, expected 0, got {self.horizon_blur}")
        top, bottom = self.image_crop
        if not (0.0 <= top < bottom <= 1.0):
            raise ConfigError(f"image_crop: expected (top, bottom) fractions with 0 <= top < bottom <= 1, "
                              f"got {self.image_crop}")
        w, h = self.image_size
        s = max(self.feature_stride, self.trunk_stride)
        if w <= 0 or h <= 0 or w % s or h % s:
            raise ConfigError(f"image_size: expected (width, height) divisible by {s}, got {self.image_size}")
        H, W = self.bev_shape
        if H < 8 or W < 8 or abs(H * self.resolution - (self.y_range[1] - self.y_range[0])) > 1e-6 \
                or abs(W * self.resolution - (self.x_range[1] - self.x_range[0])) > 1e-6:
            raise ConfigError(f"resolution: expected a divisor of the grid extent giving >= 8x8 cells, got {self.resolution}")
        if self.n_depth_bins < 1 or self.depth_min <= 0:
            raise ConfigError(f"depth bins: expected 0 < depth_min < depth_max, got {self.depth_min}..{self.depth_max}")
        if not (self.use_camera or self.use_lidar):
            raise ConfigError("use_camera / use_lidar: expected at least one sensor")
        both = self.use_camera and self.use_lidar
        for name in ("depth_prior", "lidar_prediction", "bev_alignment"):
            if getattr(self, name) and not both:
                raise ConfigError(f"{name}: needs both use_camera and use_lidar")
        if self.depth_supervision and not self.use_camera:
            raise ConfigError("depth_supervision: needs use_camera")
        if self.pred_channels % self.attention_heads or self.pred_channels % 4:
            raise ConfigError(f"pred_channels: expected a multiple of 4 and of attention_heads, got {self.pred_channels}")
        return self

    def with_variant(self, variant: str) -> "ModelConfig":
        """A copy with the switches of one baseline / ablation (see module docstring)."""
        if variant not in VARIANTS:
            raise ConfigError(f"variant: expected one of {VARIANTS}, got {variant!r}")
        on = dict(use_camera=True, use_lidar=True, depth_prior=True, depth_supervision=True,
                  lidar_prediction=True, cross_attention=True, bev_alignment=True, camera_view="lss", fuser="concat",
                  depth_prior_values="raw", depth_prior_input="channel", architecture="project",
                  preprocessing="project", max_points=0)
        if variant == "public" and self.camera_backbone not in ("resnet50", "resnet101"):
            on.update(camera_backbone="resnet101")  # their trunk is a bottleneck ResNet (tiny: at tiny width)
        off = {
            "superfusion": {},
            "camera_only": dict(use_lidar=False, depth_prior=False, depth_supervision=False,
                                lidar_prediction=False, bev_alignment=False, cross_attention=False),
            "lidar_only": dict(use_camera=False, depth_prior=False, depth_supervision=False,
                               lidar_prediction=False, bev_alignment=False, cross_attention=False),
            "concat": dict(depth_prior=False, depth_supervision=False, lidar_prediction=False,
                           bev_alignment=False, cross_attention=False),
            "hdmapnet_fusion": dict(camera_view="mlp", depth_prior=False, depth_supervision=False,
                                    lidar_prediction=False, bev_alignment=False, cross_attention=False),
            "bevfusion": dict(fuser="conv", depth_prior=False, depth_supervision=False, lidar_prediction=False,
                              bev_alignment=False, cross_attention=False),
            "no_depth_supervision": dict(depth_supervision=False),
            "no_depth_prior": dict(depth_prior=False),
            "no_lidar_prediction": dict(lidar_prediction=False, cross_attention=False),
            "no_cross_attention": dict(cross_attention=False),
            "no_bev_alignment": dict(bev_alignment=False),
            "align_conv": dict(bev_alignment=False, fuser="conv"),
            "align_dynamic": dict(bev_alignment=False, fuser="dynamic"),
            "depth_channel_bin": dict(depth_prior_values="bin"),
            "depth_encoder": dict(depth_prior_input="encoder"),
            "depth_encoder_bin": dict(depth_prior_input="encoder", depth_prior_values="bin"),
            "public": dict(architecture="public", preprocessing="public", max_points=81920,
                           camera_dilated=True, feature_stride=4, depth_head="aspp", image_crop=(0.0, 1.0)),
        }[variant]
        on.update(off)
        return dataclasses.replace(self, variant=variant, **on).validate()

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        names = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - set(names))
        if unknown:
            raise ConfigError(f"model config: unknown field(s) {unknown}")
        if int(d.get("config_version", CONFIG_VERSION)) > CONFIG_VERSION:
            raise ConfigError(f"config_version: expected <= {CONFIG_VERSION}, got {d['config_version']}")
        kw = {}
        for k, v in d.items():
            default = getattr(cls, k, None) if k != "extra" else None
            kw[k] = tuple(v) if isinstance(default, tuple) and isinstance(v, (list, tuple)) else v
        return cls(**kw).validate()

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_metadata(cls, metadata: dict[str, str]) -> "ModelConfig":
        """The config stored in an ONNX model's metadata, e.g. onnxruntime's
        ``session.get_modelmeta().custom_metadata_map`` (no torch, no onnx needed)."""
        if METADATA_KEY not in metadata:
            raise ConfigError(f"model metadata: expected a {METADATA_KEY!r} entry, found {sorted(metadata)}")
        return cls.from_json(metadata[METADATA_KEY])

    @classmethod
    def from_json(cls, text: str) -> "ModelConfig":
        try:
            d = json.loads(text)
        except json.JSONDecodeError as e:
            raise ConfigError(f"model config: expected JSON, got {e}") from None
        if not isinstance(d, dict):
            raise ConfigError("model config: expected a JSON object")
        return cls.from_dict(d)


PRESETS = ("paper", "small", "long", "tiny", "public")


def preset(name: str, variant: str = "superfusion", **overrides) -> ModelConfig:
    """The named preset (``PRESETS``), with a variant and field overrides."""
    if name == "paper":
        cfg = ModelConfig(
            preset="paper", resolution=0.15, image_size=(704, 256), feature_stride=4,
            camera_backbone="resnet101", camera_width=64, camera_dilated=True, depth_head="aspp", aspp_channels=256,
            context_channels=64, pillar_channels=64, lidar_channels=(64, 128, 256),
            lidar_out_channels=128, pred_channels=256, pred_full_resolution=True, decoder_channels=(64, 128, 256),
            decoder_stem_kernel=7, head_up_channels=256, head_channels=128,
        )
    elif name == "small":
        cfg = ModelConfig(preset="small")
    elif name == "long":
        cfg = ModelConfig(preset="long", image_size=(352, 224), image_crop=(0.445, 0.875), token_stride=16)
    elif name == "public":  # the authors' released network: the paper's sizes, their modules
        if variant not in ("superfusion", "public"):
            raise ConfigError(f"variant: the public preset is the authors' network (variant 'public'), got {variant!r}")
        variant = "public"
        cfg = dataclasses.replace(preset("paper"), preset="public")
    elif name == "tiny":
        cfg = ModelConfig(
            preset="tiny", resolution=1.0, image_size=(128, 64), feature_stride=8,
            camera_backbone="resnet18", camera_width=8, depth_head="conv", aspp_channels=32,
            context_channels=16, pillar_channels=16, lidar_channels=(16, 16, 32),
            lidar_out_channels=16, pred_channels=32, decoder_channels=(16, 32, 32),
            decoder_stem_kernel=3, head_up_channels=16, head_channels=16,
        )
    else:
        raise ConfigError(f"preset: expected one of {PRESETS}, got {name!r}")
    cfg = cfg.with_variant(variant)
    if overrides:
        cfg = ModelConfig.from_dict({**cfg.to_dict(), **overrides})
    return cfg

"""Model configs: one dataclass per tower, with a comment on every field, and presets.

``tiny`` (unit tests), ``classroom`` (the default, a CPU-sized network) and
``paper`` (PaliGemma 3B + a 300M Predictor, built on the meta device only).
A run preset such as ``smoke`` maps to the architecture it uses
(:data:`RUN_TO_MODEL`). The two towers of the Mixture of Transformers must share
depth, heads and head dimension (:func:`check_towers`).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

IO_KINDS = ("points", "actions", "tracks2d")  # interchangeable encoder/decoder sets


@dataclass
class VisionConfig:
    image_size: int = 96     # side of the square image the ViT sees (renders are resized to it)
    patch_size: int = 12     # side of one square patch; (image_size // patch_size)**2 image tokens
    width: int = 64          # ViT width
    depth: int = 2           # number of ViT blocks
    n_heads: int = 4         # ViT attention heads
    mlp_dim: int = 256       # ViT MLP hidden width (GELU)
    stem: str = "patch"      # "patch": linear patch embedding (SigLIP; tiny, paper); "resnet": residual conv stem
                             # (classroom; docs/deviations.md, "Residual convolutional stem")
    pos_init: str = "random"  # start of the learned positions: "random" N(0, 0.02) (SigLIP); "sincos" 2D sinusoids
    aux_cells: int = 3       # the per-patch segmentation head splits each patch into aux_cells x aux_cells cells
    aux_classes: int = 0     # classes of that head (objects + background; stage 0 sets it); 0 = no head

    @property
    def n_patches(self) -> int:
        return (self.image_size // self.patch_size) ** 2


@dataclass
class VLMConfig:
    vision: VisionConfig = field(default_factory=VisionConfig)  # the SigLIP-like encoder
    vocab_size: int = 256    # tokenizer size (set from the tokenizer when building)
    width: int = 128         # decoder width (Gemma 2B: 2048)
    depth: int = 4           # decoder layers (shared with the Predictor)
    n_heads: int = 4         # query heads (shared with the Predictor)
    n_kv_heads: int = 1      # key/value heads; 1 = multi-query as in Gemma 2B (shared)
    head_dim: int = 32       # per-head dimension (shared with the Predictor)
    mlp_dim: int = 256       # gated-GELU hidden width
    rope_base: float = 10_000.0  # rotary wavelength base
    norm_eps: float = 1e-6   # RMSNorm epsilon


@dataclass
class PredictorConfig:
    width: int = 64          # predictor width (paper: 1024)
    depth: int = 4           # must equal the VLM decoder depth
    n_heads: int = 4         # must equal the VLM's
    n_kv_heads: int = 1      # must equal the VLM's
    head_dim: int = 32       # must equal the VLM's
    mlp_dim: int = 256       # gated-GELU hidden width (paper: 4096)
    chunk: int = 4           # c, chunk length (future point clouds or actions)
    n_points: int = 200      # n, points per cloud ('points' and 'tracks2d' sets)
    point_extra: int = 0     # numbers beside every point's state ('points', 'tracks2d'; stage 1 with boxes: 4,
                             # the box centres, datasets/stage1.py "Boxes")
    proprio_dim: int = 7     # q = (x, y, z, roll, pitch, yaw, gripper)
    action_dim: int = 7      # delta xyz, delta rpy, gripper closedness
    tau_max_freq: float = 100.0   # sinusoidal embedding of tau: frequencies 1..tau_max_freq (flow.py)
    action_head: str = "linear"   # actions decoder: "linear" (pi0: Linear of each noise token) or "mlp" (predictor.py)
    head_width: int = 256         # hidden width of the "mlp" action head (the privileged policy's width)
    norm_eps: float = 1e-6   # RMSNorm epsilon


@dataclass
class ModelConfig:
    vlm: VLMConfig = field(default_factory=VLMConfig)                    # the backbone
    predictor: PredictorConfig = field(default_factory=PredictorConfig)  # the MoT tower

    def to_dict(self) -> dict:
        """Plain nested dicts (safe for ``torch.load(weights_only=True)``)."""
        return asdict(self)

    @staticmethod
    def from_dict(d: dict) -> ModelConfig:
        vlm = dict(d["vlm"])
        vlm["vision"] = VisionConfig(**vlm["vision"])
        return ModelConfig(vlm=VLMConfig(**vlm), predictor=PredictorConfig(**d["predictor"]))


def _tiny() -> ModelConfig:
    vis = VisionConfig(image_size=32, patch_size=8, width=32, depth=1, n_heads=2, mlp_dim=64)
    vlm = VLMConfig(vision=vis, width=48, depth=2, n_heads=2, n_kv_heads=1, head_dim=16, mlp_dim=96)
    pred = PredictorConfig(width=32, depth=2, n_heads=2, n_kv_heads=1, head_dim=16, mlp_dim=64,
                           chunk=4, n_points=16)
    return ModelConfig(vlm, pred)


def _classroom() -> ModelConfig:
    # a small residual conv stem and an 8x8 token grid (patch 12); it learns to see only together with
    # stage 0's per-patch segmentation loss (without it the VLM stayed at blind accuracy whatever the stem)
    # the positions start as 2D sinusoids so that a token's place in the image is readable from the first step
    return ModelConfig(VLMConfig(vision=VisionConfig(patch_size=12, stem="resnet", pos_init="sincos")),
                       PredictorConfig())


def _paper() -> ModelConfig:
    # SigLIP So400m/14 at 224 px; Gemma 2B (multi-query); the pi0-style 300M predictor.
    vis = VisionConfig(image_size=224, patch_size=14, width=1152, depth=27, n_heads=16, mlp_dim=4304)
    vlm = VLMConfig(vision=vis, vocab_size=257_152, width=2048, depth=18, n_heads=8, n_kv_heads=1,
                    head_dim=256, mlp_dim=16_384)
    pred = PredictorConfig(width=1024, depth=18, n_heads=8, n_kv_heads=1, head_dim=256, mlp_dim=4096,
                           chunk=4, n_points=200)
    return ModelConfig(vlm, pred)


MODEL_PRESETS = {"tiny": _tiny, "classroom": _classroom, "paper": _paper}
RUN_TO_MODEL = {"tiny": "tiny", "smoke": "classroom", "classroom": "classroom",  # smoke: same net, fewer steps
                "long": "classroom", "frozen": "classroom",     # long, frozen: same net, other stage 2
                "transfer": "classroom"}                        # transfer: same net, more videos


def model_config(preset: str, vocab_size: int | None = None) -> ModelConfig:
    """Config of a model preset (``tiny``, ``classroom``, ``paper``; a run preset
    such as ``smoke`` maps to the architecture it uses)."""
    name = RUN_TO_MODEL.get(preset, preset)
    if name not in MODEL_PRESETS:
        raise ValueError(f"unknown model preset {preset!r}; expected one of "
                         f"{', '.join([*MODEL_PRESETS, *RUN_TO_MODEL])}")
    cfg = MODEL_PRESETS[name]()
    if vocab_size is not None:
        cfg.vlm = replace(cfg.vlm, vocab_size=int(vocab_size))
    return cfg


def check_towers(vlm: VLMConfig, pred: PredictorConfig) -> None:
    """A Mixture of Transformers needs the same depth, heads and head dimension."""
    for name in ("depth", "n_heads", "n_kv_heads", "head_dim"):
        a, b = getattr(vlm, name), getattr(pred, name)
        if a != b:
            raise ValueError(f"VLM and Predictor must share {name} (joint attention at every layer): "
                             f"VLM has {a}, Predictor has {b}")
    if vlm.n_heads % vlm.n_kv_heads:
        raise ValueError(f"n_heads ({vlm.n_heads}) must be a multiple of n_kv_heads ({vlm.n_kv_heads})")


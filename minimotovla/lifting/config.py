"""The settings of lifting (one dataclass, a comment on every field) and its error type."""
from __future__ import annotations

from dataclasses import asdict, dataclass

SAMPLINGS = ("mask", "grid")
MASK_SOURCES = ("render", "color")
DEPTH_SOURCES = ("metric", "mono")
ALIGNMENTS = ("points", "table", "none")
MAX_QUERIES = 16  # query frames per episode (LiftConfig.n_queries)
MAX_POINTS = 10_000  # points per cloud: 50x the paper's 200 (and the memory estimate of lifting/cli.py still applies)


# LiftConfig.n_queries per preset when none is given (lift CLI, ensure_lifted, data-report). The classroom
# lifts 4 query frames per episode: with the paper's one, fewer than half of the point-steps inside the
# stage-1 targets were valid (docs/deviations.md, "Query frame", has the measured yields)
PRESET_QUERIES = {"tiny": 1, "smoke": 1, "classroom": 4}


def preset_config(preset: str, **fields) -> LiftConfig:
    """The LiftConfig a preset lifts with by default (``PRESET_QUERIES``), other fields as given."""
    from ..presets import BASE

    return LiftConfig(**{"n_queries": PRESET_QUERIES.get(BASE.get(preset, preset), 1), **fields}).validate()


class LiftingError(ValueError):
    """Bad input to a lifting step, or an episode that cannot be lifted (reason in the message)."""


@dataclass
class LiftConfig:
    n_points: int = 200              # n points per cloud (paper: 200; the "32 points" ablation uses 32)
    sampling: str = "mask"           # "mask": uniform inside the hand/gripper mask; "grid": grid over the image (ablation)
    mask_source: str = "render"      # "render": simulator segmentation (for Grounding DINO + SAM 2); "color": RGB detector
    depth_source: str = "metric"     # "metric": rendered z-depth; "mono": affine-ambiguous estimate (for MoGe), aligned
    align: str = "points"            # mono only: "points" (least squares on a few metric pixels), "table" (plane), "none"
    n_align_points: int = 10         # "points" alignment: number of pixels of the query frame whose metric depth is known
    lk_window: int = 9               # Lucas-Kanade window side in pixels (measured choice, docs/toy-world.md: 9x9)
    lk_levels: int = 2               # pyramid levels above full resolution (docs/toy-world.md: 2)
    fb_threshold: float = 0.5        # px; a forward-backward error above this ends the track (inf disables the check)
    min_valid_fraction: float = 0.1  # drop an episode whose mean valid fraction (frames other than t) is below this
    query_draws: int = 10            # draws of t until the mask at t holds >= n_points pixels; else the episode is dropped
    mono_scale: tuple = (0.5, 2.0)   # range of the unknown per-video scale s in  d_mono = s d + b + noise
    mono_shift: tuple = (-0.3, 0.3)  # range of the unknown per-video shift b (metres)
    mono_noise: float = 0.01         # std of the per-pixel noise of d_mono, as a fraction of the true depth
    query_std: float = 0.4           # std of the query frame as a fraction of T (paper: t ~ N(T/2, 0.4 T))
    n_queries: int = 1               # query frames per episode (paper: 1); k > 1: one per k-th of the video, n points
    #                                  each, stacked to (T, k n) clouds (docs/deviations.md; stage 1 reads each block
    #                                  near its own query frame, where tracks are good)
    seed: int = 0                    # base seed; each episode mixes it with its own seed

    def validate(self) -> LiftConfig:
        choices = {"sampling": SAMPLINGS, "mask_source": MASK_SOURCES,
                   "depth_source": DEPTH_SOURCES, "align": ALIGNMENTS}
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise LiftingError(f"LiftConfig.{name} must be one of {allowed}, got {getattr(self, name)!r}")
        if not 1 <= self.n_points <= MAX_POINTS:
            raise LiftingError(f"n_points must be in 1..{MAX_POINTS:,} (LiftConfig.n_points), got {self.n_points}")
        if self.n_points < 1 or self.n_align_points < 2 or self.query_draws < 1:
            raise LiftingError(f"LiftConfig needs n_points >= 1, n_align_points >= 2 and query_draws >= 1, got "
                               f"{self.n_points}, {self.n_align_points}, {self.query_draws}")
        if not 1 <= self.n_queries <= MAX_QUERIES:
            raise LiftingError(f"n_queries must be in 1..{MAX_QUERIES} (LiftConfig.n_queries), got {self.n_queries}")
        if self.lk_window < 3 or self.lk_levels < 0 or not self.fb_threshold > 0:
            raise LiftingError("LiftConfig needs lk_window >= 3, lk_levels >= 0 and fb_threshold > 0")
        return self

    def variant(self) -> str:
        """Folder name of this setting, e.g. ``mask-render-metric-n200``; any other field that
        differs from its default is appended (``...-n200-fb_threshold_inf``)."""
        depth = self.depth_source if self.depth_source == "metric" else f"mono_{self.align}"
        name = f"{self.sampling}-{self.mask_source}-{depth}-n{self.n_points}"
        named = {"sampling", "mask_source", "depth_source", "n_points"} | ({"align"} if depth != "metric" else set())
        default = LiftConfig().to_dict()
        for key, value in self.to_dict().items():
            if key not in named and value != default[key] and not (key == "align" and depth == "metric"):
                name += f"-{key}_{value}".replace(" ", "").replace("[", "").replace("]", "").replace(",", "_")
        return name

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

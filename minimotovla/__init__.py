"""minimotovla: a small, readable reference implementation of MotoVLA
(Spiridonov et al., CoRL 2025), taught through notebooks.

Data flows one way: sim -> episodes -> lifting -> datasets -> train ->
checkpoints -> evaluate / viewer. See README.md for the map.
"""
from .presets import current_preset, is_smoke
from .utils import get_device, set_seed

__version__ = "0.1.0"
__all__ = ["current_preset", "is_smoke", "get_device", "set_seed", "__version__"]

"""Hybrid-depth: self-supervised monocular depth with CLIP + DINOv2 features and language guidance."""

from hybriddepth.errors import ConfigError, DataError, HybridDepthError

__version__ = "0.1.0"

__all__ = [
    "ConfigError",
    "DataError",
    "DepthPredictor",
    "DepthResult",
    "HybridDepthError",
    "__version__",
]


def __getattr__(name: str):
    # The predictor pulls in torch and the networks: imported on first use, not with the package.
    if name in ("DepthPredictor", "DepthResult"):
        from hybriddepth.inference import predictor

        return getattr(predictor, name)
    raise AttributeError(f"module 'hybriddepth' has no attribute {name!r}")

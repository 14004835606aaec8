"""Hybrid-depth: self-supervised monocular depth with CLIP + DINOv2 features and language guidance."""

from hybriddepth.errors import ConfigError, DataError, HybridDepthError

__version__ = "0.1.0"

__all__ = ["ConfigError", "DataError", "HybridDepthError", "__version__"]

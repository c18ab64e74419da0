"""camless: monocular depth, pose, uncertainty and intrinsics learned from videos in the wild."""

__version__ = "0.1.0"

from camless_wild.errors import CamlessError

__all__ = ["CamlessError", "__version__"]

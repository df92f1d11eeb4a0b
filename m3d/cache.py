"""Where m3d keeps what it can rebuild: `$M3D_CACHE`, else `$XDG_CACHE_HOME/m3d`, else
~/.cache/m3d. Each user of it has its own subfolder (kernels, prompts, pools)."""

import os
from pathlib import Path


def cache_folder(name: str) -> Path:
    """The cache subfolder `name` (not created here)."""
    if os.environ.get("M3D_CACHE"):
        return Path(os.environ["M3D_CACHE"]) / name
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "m3d" / name

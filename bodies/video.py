"""Writing episode frames to a video file (GIF through Pillow; MP4 through imageio-ffmpeg when installed)."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np


def save_video(frames: Sequence[np.ndarray], out: str | Path, fps: int = 50) -> Path:
    """Write RGB frames (H x W x 3 uint8) to `out`; the suffix (.gif or .mp4) picks the format."""
    out = Path(out)
    if not frames:
        raise ValueError("no frames to write")
    out.parent.mkdir(parents=True, exist_ok=True)
    suffix = out.suffix.lower()
    if suffix == ".gif":
        from PIL import Image

        images = [Image.fromarray(np.asarray(f, dtype=np.uint8)) for f in frames]
        images[0].save(out, save_all=True, append_images=images[1:], duration=round(1000 / fps), loop=0)
    elif suffix == ".mp4":
        try:
            import imageio.v2 as imageio
        except ImportError as exc:
            raise ValueError("writing .mp4 needs imageio and imageio-ffmpeg; write a .gif instead") from exc
        with imageio.get_writer(out, fps=fps, macro_block_size=8) as writer:
            for f in frames:
                writer.append_data(np.asarray(f, dtype=np.uint8))
    else:
        raise ValueError(f"{out}: unknown video format '{suffix}' (use .gif or .mp4)")
    return out

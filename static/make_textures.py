"""Regenerate the wood texture(s) in this folder: ``python static/make_textures.py``.

Procedural (no downloads): long wavy grain lines with fine noise, in walnut tones,
for the table top the tower stands on.
"""

from pathlib import Path

import numpy as np
from PIL import Image


def wood(width: int = 1024, height: int = 512, seed: int = 3) -> Image.Image:
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:height, 0:width].astype(float)
    plank = (y // (height / 4)).astype(int)
    phase = rng.uniform(0, 200, 4)[plank]
    # Gentle low-frequency warp so the grain lines wander like real planks.
    warp = sum(np.sin(x / width * f * 2 * np.pi + rng.uniform(0, 6.3)) * rng.uniform(0.5, 2.0) / f
               for f in (1, 2, 3, 7))
    fine = np.cumsum(rng.standard_normal(width)) / 40.0
    rings = np.sin((y + phase + warp * 3 + fine[None, :]) / height * 2 * np.pi * 34)
    grain = 0.5 + 0.5 * np.sign(rings) * np.abs(rings) ** 0.6
    streaks = rng.standard_normal((height, 1)) * 0.07 + rng.standard_normal((height, width)) * 0.03
    planks = rng.uniform(-0.06, 0.06, 4)[plank]
    t = np.clip(0.35 * grain + 0.35 + streaks + planks, 0, 1)[..., None]
    dark = np.array([105, 66, 38], dtype=float)
    light = np.array([160, 108, 64], dtype=float)
    img = dark + (light - dark) * t
    # Board seams.
    seams = (np.abs((y % (height / 4))) < 1.5)[..., None]
    img = np.where(seams, img * 0.7, img)
    return Image.fromarray(np.clip(img, 0, 255).astype(np.uint8))


if __name__ == "__main__":
    out = Path(__file__).resolve().parent / "table_wood.png"
    wood().save(out, optimize=True)
    print(f"wrote {out}")

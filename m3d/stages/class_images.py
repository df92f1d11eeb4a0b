"""The class images of a personalize run (DreamBooth's prior preservation): samples the base
prior draws of "a WORD" from each view in turn before it is changed, kept in the cache
(`class-images/`) under a key of the prior's weights and the request."""

import hashlib
import json

import torch

from m3d.cache import cache_folder
from m3d.formats.cached import read_cached, write_cached
from m3d.priors.sample import sample
from m3d.stages.progress import Progress, ProgressEvent
from m3d.world.captions import VIEWS, article, with_view

SAMPLE_STEPS = 50
"""DDIM steps of each class image."""


def class_prompts(class_word: str, count: int) -> list[str]:
    """The prompts of the class images: 'a WORD' from each view in turn."""
    text = f"{article(class_word)} {class_word}"
    return [with_view(text, VIEWS[i % len(VIEWS)]) for i in range(count)]


def class_images(
    base, ref: dict, class_word: str, count: int, seed: int, progress: Progress | None
) -> torch.Tensor:
    """`count` samples of the class prompts by the base prior, (N, 3, H, W) uint8, kept in the
    cache (`class-images/`) under a key of the prior's weights and the request."""
    if count == 0:
        return torch.zeros(0, 3, base.image_size, base.image_size, dtype=torch.uint8)
    prompts = class_prompts(class_word, count)
    key = json.dumps([ref, prompts, seed, SAMPLE_STEPS, base.sample_guidance_scale], sort_keys=True)
    file = (
        cache_folder("class-images")
        / f"{hashlib.sha256(key.encode()).hexdigest()[:32]}.safetensors"
    )
    kept = read_cached(file)
    if kept is not None and "images" in kept and len(kept["images"]) == count:
        return kept["images"]
    generator = torch.Generator().manual_seed(seed)
    chunks, chunk = [], 16
    for start in range(0, count, chunk):
        pixels = sample(base, prompts[start : start + chunk], generator, steps=SAMPLE_STEPS)
        chunks.append((pixels * 255).round().to(torch.uint8))
        if progress is not None:
            progress(ProgressEvent(min(start + chunk, count), count))
    images = torch.cat(chunks)
    write_cached(file, {"images": images})
    return images

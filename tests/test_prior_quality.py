"""The judge of prior samples, tried on ground-truth renders, wrong captions and empty images."""

import torch

from m3d.render.cameras import COARSE_CAMERAS, sample_cameras
from m3d.world.appearance import COLORS
from m3d.world.captions import parse
from m3d.world.render import render
from training.quality import ground_truth_patterns, judge, judge_pattern, object_mask


def _renders(prompt, count=8, seed=0):
    generator = torch.Generator().manual_seed(seed)
    cameras = sample_cameras(count, COARSE_CAMERAS, generator)
    return render(parse(prompt), cameras, 32, generator, "diffuse"), cameras.view_labels()


def test_ground_truth_renders_are_judged_right():
    right, good = [], []
    for prompt in ("a red cube", "a mushroom", "a black sphere"):
        images, views = _renders(prompt)
        for image, view in zip(images.images, views, strict=True):
            quality = judge(image, parse(prompt), view)
            right.append(quality.color_right), good.append(quality.silhouette_iou >= 0.5)
    assert sum(right) / len(right) >= 0.9 and sum(good) / len(good) >= 0.85


def test_wrong_colour_and_wrong_shape_are_judged_wrong():
    images, views = _renders("a red cube")
    colours = [
        judge(i, parse("a blue cube"), v).color_right
        for i, v in zip(images.images, views, strict=True)
    ]
    assert not any(colours)
    tori, views = _renders("a blue torus", seed=3)
    shapes = [
        judge(i, parse("a blue cylinder"), v).silhouette_iou
        for i, v in zip(tori.images, views, strict=True)
    ]
    own = [
        judge(i, parse("a blue torus"), v).silhouette_iou
        for i, v in zip(tori.images, views, strict=True)
    ]
    assert sum(own) > sum(shapes)


def test_an_empty_background_has_no_object():
    background = torch.linspace(0, 1, 32)[:, None, None].expand(32, 32, 3).contiguous()
    assert not object_mask(background).any()
    quality = judge(background, parse("a red cube"), "front")
    assert not quality.color_right and quality.silhouette_iou == 0.0


def test_prompt_use_is_zero_for_a_prior_that_ignores_its_prompt_and_high_for_the_shipped_one():
    import random

    from m3d.priors.load import load_prior
    from m3d.world.captions import all_descriptions
    from training.pools import split
    from training.quality import prompt_use

    heldout = [d for d in all_descriptions() if split(d) == "heldout"]
    chosen = random.Random(0).sample(heldout, 4)
    prior, _ = load_prior("builtin:pixel", "pixel")
    used = prompt_use(prior, chosen)
    assert used["error_right"] < used["error_wrong"] and used["gain"] > 0.2

    denoise = prior.predict_noise
    prior.predict_noise = lambda noisy, t, embedding, camera=None: denoise(noisy, t, embedding * 0)
    blind = prompt_use(prior, chosen)
    assert blind["gain"] == 0.0 and blind["error_right"] == blind["error_wrong"]


def test_view_use_compares_front_and_back_views_and_is_zero_for_a_prior_blind_to_the_view():
    from m3d.priors.load import load_prior
    from training.quality import view_use

    prior, _ = load_prior("builtin:pixel", "pixel")
    encode, seen = prior.encode_prompts, []

    def without_view(prompts, negatives):
        seen.extend(prompts)
        return encode([p.rsplit(",", 1)[0] for p in prompts], negatives)

    prior.encode_prompts = without_view
    blind = view_use(prior, [parse("a mug"), parse("a house")], views=16)
    assert blind["views"] > 0 and blind["gain"] == 0.0
    assert blind["error_right"] == blind["error_opposite"]
    views = {p.rsplit(",", 1)[1] for p in seen}
    assert views == {" front view", " back view"}
    half = len(seen) // 2  # each view's own word, then the opposite one
    assert all(a != b for a, b in zip(seen[:half], seen[half:], strict=True))


def test_the_pattern_judge_finds_ground_truth_patterns_and_never_plain_or_two_tone_ones():
    patterned = [
        parse(p)
        for p in (
            "a red cube with white stripes",
            "a green cylinder with black checks",
            "a blue torus with yellow checks",
            "a white sphere with red stripes",
        )
    ]
    truth = ground_truth_patterns(patterned, views=4)
    assert truth["samples"] == 16
    assert truth["pattern_shown"] >= 0.75 and truth["plain_shown"] == 0.0
    # A two-tone object is not a pattern: a square half red, half white, on a blue background.
    red, white = torch.tensor(COLORS["red"]), torch.tensor(COLORS["white"])
    image = torch.zeros(64, 64, 3) + torch.tensor(COLORS["blue"])
    image[16:48, 16:32], image[16:48, 32:48] = white, red
    assert not judge_pattern(image, patterned[0]).shown
    # The same square in red with white bands one pixel in four: stripes.
    image[16:48, 16:48] = red
    image[16:48:4, 16:48] = white
    assert judge_pattern(image, patterned[0]).shown

"""The builtin world: closed canonical objects, a bijective grammar, reproducible renders."""

import numpy as np
import pytest
import torch
import trimesh

from m3d.errors import InputError
from m3d.render.cameras import COARSE_CAMERAS, orbit_cameras, sample_cameras
from m3d.world.appearance import COLORS, PATTERNS, pattern_mask
from m3d.world.captions import all_descriptions, caption, parse, with_view
from m3d.world.objects import OBJECTS, PRIMITIVES, object_mesh
from m3d.world.render import SHADINGS, render


@pytest.mark.parametrize("name", sorted(OBJECTS))
def test_objects_are_closed_canonical_meshes(name):
    mesh = object_mesh(name)
    radius = np.linalg.norm(mesh.vertices, axis=1).max()
    assert 0.5 <= radius <= 0.8
    assert np.abs(mesh.vertices.max(0) + mesh.vertices.min(0)).max() < 0.35  # roughly centred
    for index in range(len(mesh.parts)):
        part = trimesh.Trimesh(mesh.vertices, mesh.faces[mesh.face_part == index])
        assert part.is_watertight and part.volume > 0, (name, mesh.parts[index])
    whole = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    edges = np.sort(whole.edges, axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert (counts == 2).all(), "every edge is shared by exactly two faces"


def test_the_world_has_the_required_vocabulary():
    assert set(PRIMITIVES) == {"cube", "sphere", "cylinder", "cone", "torus"}
    assert len(OBJECTS) - len(PRIMITIVES) >= 5
    assert sum(spec.front is not None for spec in OBJECTS.values()) >= 2
    assert len(COLORS) >= 10 and set(PATTERNS) == {"plain", "stripes", "dots", "checks"}


def test_every_caption_parses_and_regenerates():
    descriptions = all_descriptions()
    captions = [caption(d) for d in descriptions]
    assert len(set(captions)) == len(captions) == len(set(descriptions))
    for d, text in zip(descriptions, captions, strict=True):
        assert parse(text) == d, text
    assert parse("an orange cube") == parse("An orange cube.")
    assert parse(with_view("a mushroom with a blue cap", "front")) == parse(
        "a mushroom with a blue cap"
    )


@pytest.mark.parametrize(
    ("prompt", "message"),
    [
        ("a red dragon", "'dragon' not in the builtin world's vocabulary"),
        ("a cube red", "is not a builtin-world caption"),
        ("a red cube with red stripes", "is not a builtin-world caption"),
        ("a mushroom with a red cap", "is not a builtin-world caption"),  # red is its default
    ],
)
def test_prompts_outside_the_world_are_errors(prompt, message):
    with pytest.raises(InputError, match=message) as caught:
        parse(prompt)
    assert caught.value.exit_code == 2


@pytest.mark.parametrize(
    "prompt",
    [
        " ".join(f"word{i}" for i in range(20_000)),  # 20,000 unknown words
        "a cube " * 30_000,  # known words, not a caption
    ],
)
def test_a_long_prompt_outside_the_world_is_refused_in_a_short_line(prompt):
    """The message quotes the prompt's start and names at most five unknown words."""
    with pytest.raises(InputError) as caught:
        parse(prompt)
    message = str(caught.value)
    assert len(message) < 600 and "\n" not in message, len(message)
    assert message.startswith(f"prompt {prompt[:80]!r}…")
    if "word0" in prompt:
        assert "'word0', 'word1', 'word2', 'word3', 'word4' and 19995 more not in" in message


def test_patterns_are_functions_of_the_surface_point():
    points = torch.rand(2000, 3, generator=torch.Generator().manual_seed(0)) - 0.5
    for pattern in PATTERNS[1:]:
        mask = pattern_mask(pattern, points)
        assert 0.05 < mask.float().mean() < 0.7, pattern
        assert torch.equal(mask, pattern_mask(pattern, points.clone())), "no hidden state"


def test_renders_are_reproducible_for_a_seed():
    cams = sample_cameras(3, COARSE_CAMERAS, torch.Generator().manual_seed(4))
    scene = parse("a green torus with black checks")
    a = render(scene, cams, 32, torch.Generator().manual_seed(7))
    b = render(scene, cams, 32, torch.Generator().manual_seed(7))
    c = render(scene, cams, 32, torch.Generator().manual_seed(8))
    assert torch.equal(a.images, b.images) and a.shadings == b.shadings
    assert a.prompts == tuple(
        f"a green torus with black checks, {v} view" for v in cams.view_labels()
    )
    assert not torch.equal(a.images, c.images)
    assert a.images.shape == (3, 32, 32, 3) and a.images.min() >= 0 and a.images.max() <= 1
    assert (a.masks.flatten(1).mean(1) > 0.05).all(), "the object is in view"


def test_patterns_show_at_128_and_not_at_32():
    cams = sample_cameras(8, COARSE_CAMERAS, torch.Generator().manual_seed(1))

    def spread(resolution):
        image = render(
            parse("a red cube with white stripes"),
            cams,
            resolution,
            torch.Generator().manual_seed(0),
            shading="albedo",
        )
        inner = image.masks > 0.999
        return image.images[inner].std(0).mean().item()

    assert spread(128) > 0.15 and spread(32) < 0.07


def test_shadings_and_part_colours():
    cams = orbit_cameras(1, elevation=20.0)
    scene = parse("a house with a blue door")
    for shading in SHADINGS:
        image = render(scene, cams, 64, torch.Generator().manual_seed(0), shading=shading)
        assert image.shadings == (shading,)
    albedo = render(scene, cams, 64, torch.Generator().manual_seed(0), shading="albedo").images[0]
    blue = torch.tensor(COLORS["blue"])
    assert ((albedo - blue).abs().amax(-1) < 0.02).sum() > 20, "the door faces the front camera"
    textureless = render(scene, cams, 64, torch.Generator().manual_seed(0), shading="textureless")
    grey = textureless.images[0][textureless.masks[0] > 0.999]
    assert (grey.amax(-1) - grey.amin(-1)).max() < 1e-5, "textureless is colourless"


def test_front_features_face_where_the_caption_says():
    front = orbit_cameras(1, elevation=0.0, distance=2.0)
    mug = render(
        parse("a mug with a red handle"),
        front,
        64,
        torch.Generator().manual_seed(0),
        shading="albedo",
    )
    red = (mug.images[0] - torch.tensor(COLORS["red"])).abs().amax(-1) < 0.05
    columns = torch.nonzero(red)[:, 1].float()
    assert columns.numel() > 10 and columns.mean() > 32, (
        "seen from the front, the handle is on the right"
    )

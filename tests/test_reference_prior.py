"""Image-conditioned builtin priors: reference tokens read beside the prompt's, the paper's
extended guidance, and the recipes that teach style and content references."""

from dataclasses import replace

import pytest
import torch

from m3d.priors.builtin.model import BuiltinConfig, BuiltinPixelPrior, with_branches
from m3d.priors.schedule import TimestepRange
from m3d.priors.sds import SDSConfig, guided_residual, sds
from m3d.render.cameras import COARSE_CAMERAS, sample_cameras
from m3d.world.captions import parse
from training.pools import (
    REFERENCE_RESOLUTION,
    drawn_reference,
    reference,
    shape_caption,
    split,
    style_of,
    training_batch,
)
from training.quality import reference_use
from training.recipes import PixelRecipe, TrainConfig
from training.run import named_parameters, start, train

TINY = BuiltinConfig(image_size=16, widths=(16, 32, 64), text_width=32, text_layers=1, heads=2)


def _referenced(seed: int = 0) -> BuiltinPixelPrior:
    """A tiny image-conditioned prior whose predictions are not zero."""
    torch.manual_seed(seed)
    prior = BuiltinPixelPrior(replace(TINY, reference=True))
    with torch.no_grad():
        prior.denoiser.out[-1].weight.normal_(0, 0.05)
    return prior


def _tokens(prior, seed: int = 1):
    images = torch.rand(2, 3, 32, 32, generator=torch.Generator().manual_seed(seed))
    with torch.no_grad():
        return prior.encode_references(images)


def _predict(prior, reference):
    g = torch.Generator().manual_seed(0)
    noisy = torch.randn(2, 3, 16, 16, generator=g)
    text = prior.encode_prompts(["a red cube"] * 2, ["", ""]).cond
    with torch.no_grad():
        return prior.predict_noise(noisy, torch.tensor([200, 700]), text, None, reference)


def test_a_reference_encoder_added_to_trained_weights_changes_no_prediction_without_an_image():
    torch.manual_seed(0)
    plain = BuiltinPixelPrior(TINY)
    with torch.no_grad():
        plain.denoiser.out[-1].weight.normal_(0, 0.05)
    grown = with_branches(plain, reference=True)
    assert grown.image_conditioned and not grown.camera_aware
    assert set(grown.modules()) == {"denoiser", "text_encoder", "reference_encoder"}
    assert torch.equal(_predict(grown, None), _predict(plain, None))
    tokens = _tokens(grown)
    assert torch.allclose(
        _predict(grown, torch.zeros_like(tokens)), _predict(plain, None), atol=1e-6
    )
    assert not torch.allclose(_predict(grown, tokens), _predict(plain, None))


def test_reference_tokens_are_read_as_more_prompt_tokens():
    """A reference whose tokens are a prompt's own tokens says what the prompt says: attention
    and pooling over a sequence repeated are those over the sequence."""
    prior = _referenced()
    text = prior.encode_prompts(["a red cube"] * 2, ["", ""]).cond
    other = prior.encode_prompts(["a blue sphere"] * 2, ["", ""]).cond
    assert torch.allclose(_predict(prior, text), _predict(prior, None), atol=1e-6)
    assert not torch.allclose(_predict(prior, other), _predict(prior, None), atol=1e-4)


def test_references_steer_the_prediction_and_zero_rows_are_none():
    prior = _referenced()
    a, b = _tokens(prior, 1), _tokens(prior, 2)
    assert a.shape == (2, 12, 32)  # as many as a prompt's tokens
    assert not torch.allclose(_predict(prior, a), _predict(prior, b))
    none = _predict(prior, None)
    assert torch.equal(_predict(prior, torch.zeros_like(a)), none)
    mixed = torch.stack([a[0], torch.zeros_like(a[1])])  # the second row has no reference
    assert torch.allclose(_predict(prior, mixed)[1], none[1], atol=1e-6)


def test_extended_guidance_is_the_papers_formula_below_the_threshold_only():
    prior = _referenced()
    g = torch.Generator().manual_seed(3)
    noisy = torch.randn(2, 3, 16, 16, generator=g)
    target = torch.randn(2, 3, 16, 16, generator=g)
    t = torch.tensor([200, 800])  # below and above half of the 1000 steps
    embedding = prior.encode_prompts(["a red cube"] * 2, ["", ""])
    tokens = _tokens(prior)
    cfg = SDSConfig(
        guidance_scale=5.0, timesteps=TimestepRange(), weighting="uniform", style_weights=(2.0, 3.0)
    )
    got, finite = guided_residual(prior, cfg, noisy, t, embedding, target, None, tokens)
    assert finite
    with torch.no_grad():
        uncond = prior.predict_noise(noisy, t, embedding.uncond)
        text = prior.predict_noise(noisy, t, embedding.cond)
        joint = prior.predict_noise(noisy, t, embedding.cond, None, tokens)
    expected = uncond + 2.0 * (text - uncond) + 3.0 * (joint - uncond)
    assert torch.allclose(got[0], (expected - target)[0], atol=1e-5)
    plain = uncond + 5.0 * (text - uncond)  # above the threshold: text guidance at 2 + 3
    assert torch.allclose(got[1], (plain - target)[1], atol=1e-5)
    # Threshold 0 is no image guidance; w_joint 0 is plain text guidance at w_text.
    off, _ = guided_residual(
        prior, replace(cfg, style_below=0.0), noisy, t, embedding, target, None, tokens
    )
    assert torch.allclose(off, plain - target, atol=1e-5)
    text_only, _ = guided_residual(
        prior, replace(cfg, style_weights=(5.0, 0.0)), noisy, t, embedding, target, None, tokens
    )
    assert torch.allclose(text_only, plain - target, atol=1e-5)


def test_sds_with_a_reference_scores_the_views_below_the_threshold_once_more():
    prior, calls = _referenced(), []
    predict = prior.predict_noise

    def spy(noisy, t, embedding, camera=None, reference=None):
        calls.append((len(noisy), reference is not None))
        return predict(noisy, t, embedding, camera, reference)

    prior.predict_noise = spy
    images = torch.rand(2, 3, 16, 16, generator=torch.Generator().manual_seed(1))
    cfg = SDSConfig(guidance_scale=5.0, timesteps=TimestepRange((0.02, 0.98)), weighting="uniform")
    prompts = ["a red cube, front view"] * 2
    sds(prior, images, prompts, cfg, torch.Generator().manual_seed(2))
    below = []
    for seed in range(8):  # timesteps on both sides of the threshold
        styled = replace(cfg, style_weights=(2.5, 2.5))
        g = torch.Generator().manual_seed(seed)
        out = sds(prior, images, prompts, styled, g, reference=_tokens(prior))
        below.append(int((out.t < styled.style_below * prior.schedule.steps).sum()))
    assert calls == [(4, False)] + [(4 + n, True) for n in below]
    assert set(below) >= {0, 1} or set(below) >= {1, 2}, below


def test_style_references_keep_the_colour_and_pattern_on_another_training_object():
    g = torch.Generator().manual_seed(0)
    for caption in ("a red cube with white stripes", "a blue sphere", "a mushroom"):
        description = parse(caption)
        for _ in range(5):
            style = style_of(description, g)
            assert style is not None and style.object != description.object
            assert split(style) == "train"
            main = {"mushroom": "cap"}.get(description.object, "body")
            assert style.color_of("body") == description.color_of(main)
            if description.object != "mushroom":
                assert (style.pattern, style.pattern_color) == (
                    description.pattern,
                    description.pattern_color,
                )


def test_content_references_show_the_scene_from_beside_each_view():
    g = torch.Generator().manual_seed(0)
    cameras = sample_cameras(3, COARSE_CAMERAS, g)
    seen = [reference(parse("a mug with a red body"), cameras, g) for _ in range(6)]
    assert all(r.shape == (3, 3, REFERENCE_RESOLUTION, REFERENCE_RESOLUTION) for r in seen)
    assert all(float(r.min()) >= 0 and float(r.max()) <= 1 for r in seen)
    batch = training_batch(torch.Generator().manual_seed(1), 16, 2, 2, references=True)
    assert batch.references.shape == (4, 3, REFERENCE_RESOLUTION, REFERENCE_RESOLUTION)
    plain = training_batch(torch.Generator().manual_seed(1), 16, 2, 2)
    assert plain.references is None
    # A scene is drawn before its references: the first scene is the same either way.
    assert torch.equal(plain.images[:2], batch.images[:2])


def test_scenes_with_a_style_image_are_captioned_by_their_shape_alone_at_the_share_asked():
    description = parse("a red cube with white stripes")
    assert shape_caption(description, "a red cube with white stripes, back view") == (
        "a cube, back view"
    )
    g = torch.Generator().manual_seed(0)
    cameras = sample_cameras(1, COARSE_CAMERAS, g)
    kinds = [drawn_reference(description, cameras, g)[1] for _ in range(12)]
    assert 0 < sum(kinds) < 12  # style and content images both drawn
    shapes = {"a cube", "a sphere", "a cylinder", "a cone", "a torus"}

    def shape_only_captions(share: float) -> int:
        g = torch.Generator().manual_seed(2)
        batch = training_batch(g, 16, 10, 1, drop=0.0, references=True, shape_only=share)
        return sum(p.split(",")[0] in shapes for p in batch.prompts)

    assert shape_only_captions(0.0) == 0
    assert 0 < shape_only_captions(1.0) < 10  # the scenes whose reference is a style image


def test_a_latent_pool_captions_by_shape_alone_only_the_renders_given_a_style_image():
    from training.pools import Pool
    from training.recipes import shape_prompts

    g = torch.Generator().manual_seed(0)
    style = torch.randint(0, 256, (1, 3, 4, 4), generator=g, dtype=torch.uint8).expand(
        2, -1, -1, -1
    )
    content = torch.randint(0, 256, (2, 3, 4, 4), generator=g, dtype=torch.uint8)
    prompts = ("a red cube, front view", "a red cube, back view")
    prompts += ("a mug with a blue body, side view", "a mug with a blue body, front view")
    pool = Pool(torch.zeros(4, 3, 8, 8, dtype=torch.uint8), prompts, torch.zeros(4, 4))
    assert shape_prompts(pool, 2) == [None] * 4
    pool = Pool(pool.images, prompts, pool.cameras, torch.cat([style, content]))
    assert shape_prompts(pool, 2) == ["a cube, front view", "a cube, back view", None, None]


def test_reference_use_is_zero_for_a_prior_that_ignores_its_reference_only():
    torch.manual_seed(0)
    plain = BuiltinPixelPrior(TINY)
    with torch.no_grad():
        plain.denoiser.out[-1].weight.normal_(0, 0.05)
    ignoring = with_branches(plain, reference=True)
    with torch.no_grad():  # tokens of zeros: no reference, whatever the image
        ignoring.reference_encoder.tokens[-1].weight.zero_()
        ignoring.reference_encoder.tokens[-1].bias.zero_()
    descriptions = [parse(c) for c in ("a red cube", "a blue sphere", "a green cone")]
    assert reference_use(ignoring, descriptions, views=2)["gain"] == 0.0
    assert reference_use(_referenced(), descriptions, views=2)["gain"] != 0.0


def test_the_pixel_recipe_fits_the_reference_tokens_to_their_captions_tokens():
    from m3d.priors.builtin.reference import fit_loss

    def fit(prior) -> float:
        batch = training_batch(torch.Generator().manual_seed(9), 16, 4, 2, references=True)
        with torch.no_grad():
            tokens = prior.encode_references(batch.references)
            return float(fit_loss(tokens, prior.encode_prompts(batch.captions, []).cond))

    torch.manual_seed(0)
    prior = BuiltinPixelPrior(replace(TINY, reference=True))
    cfg = TrainConfig(steps=30, scenes=2, views=2, lr=3e-3, reference_drop=0.0)
    run = start(PixelRecipe(prior, cfg))
    before = {k: v.detach().clone() for k, v in named_parameters(run.recipe).items()}
    fit_before = fit(prior)
    train(run)
    after = named_parameters(run.recipe)
    moved = {k for k in before if not torch.equal(before[k], after[k])}
    assert any(k.startswith("reference_encoder.") for k in moved)
    assert any(k.startswith("denoiser.") for k in moved)
    assert fit(prior) < 0.5 * fit_before
    # Without the fit, the encoder learns from the denoising loss alone, more slowly.
    torch.manual_seed(0)
    alone = BuiltinPixelPrior(replace(TINY, reference=True))
    train(start(PixelRecipe(alone, replace(cfg, reference_fit=0.0))))
    assert fit(prior) < fit(alone)


@pytest.mark.parametrize("aware", [False, True])
def test_onnx_export_keeps_the_reference_input(tmp_path, aware):
    from m3d.formats.checkpoint import checkpoint_to_bytes
    from m3d.formats.onnx_folder import write_folder
    from m3d.priors.onnx_prior import export_onnx, load_onnx_prior

    prior = _referenced() if aware else BuiltinPixelPrior(TINY)
    data = checkpoint_to_bytes(start(PixelRecipe(prior, TrainConfig(steps=1))).checkpoint())
    write_folder(tmp_path / "onnx", export_onnx(prior, data, "x.prior"), overwrite=False)
    loaded, _ = load_onnx_prior(str(tmp_path / "onnx"))
    assert ("reference" in loaded.denoiser.inputs) == aware
    tokens = _tokens(prior) if aware else None
    assert torch.allclose(_predict(loaded, tokens), _predict(prior, tokens), atol=1e-4)
    if aware:
        assert torch.allclose(_predict(loaded, None), _predict(prior, None), atol=1e-4)


def test_a_run_grown_by_a_branch_keeps_its_weights_average_and_optimizer_state():
    from training.run import grown

    torch.manual_seed(0)
    cfg = TrainConfig(steps=3, scenes=1, views=2, lr=1e-2, ema=0.5)
    run = train(start(PixelRecipe(BuiltinPixelPrior(TINY), cfg)), stop=2)
    before = run.recipe.prior
    larger = grown(run, camera=True, reference=True)
    assert larger.iteration == 2 and larger.recipe.prior.image_conditioned
    old, new = named_parameters(run.recipe), named_parameters(larger.recipe)
    for name, p in old.items():
        assert torch.equal(new[name], p), name
        assert torch.equal(larger.ema[name], run.ema[name]), name
        state, kept = run.optimizer.state[p], larger.optimizer.state[new[name]]
        assert torch.equal(kept["exp_avg_sq"], state["exp_avg_sq"]), name
    added = set(new) - set(old)
    assert any(n.startswith("reference_encoder.") for n in added)
    assert any(n.startswith("denoiser.camera.") for n in added)
    assert not any(new[n] in larger.optimizer.state for n in added)
    tokens = torch.zeros(2, 12, 32)  # no reference; the camera branch starts at zero
    camera = torch.tensor([[20.0, 30.0, 1.7, 1.0], [40.0, -90.0, 1.9, 1.2]])
    g = torch.Generator().manual_seed(0)
    noisy, t = torch.randn(2, 3, 16, 16, generator=g), torch.tensor([300, 600])
    text = before.encode_prompts(["a red cube"] * 2, ["", ""]).cond
    with torch.no_grad():
        a = before.predict_noise(noisy, t, text)
        b = larger.recipe.prior.predict_noise(noisy, t, text, camera, tokens)
    assert torch.equal(a, b)
    train(larger)
    assert larger.iteration == 3


def test_each_view_is_scored_with_the_reference_of_its_nearest_labelled_direction():
    from m3d.priors.references import References
    from m3d.render.cameras import Cameras

    prior = _referenced()
    images = {
        label: torch.full((1, 3, 32, 32), value)
        for label, value in (("front", 0.1), ("side", 0.5), ("back", 0.9))
    }
    refs = References.encode(prior, images)
    elevation = torch.tensor([10.0, 20.0, 0.0, 30.0, 5.0])
    azimuth = torch.tensor([20.0, 80.0, -100.0, 170.0, -150.0])
    cameras = Cameras(elevation, azimuth, torch.ones(5), torch.ones(5), torch.zeros(5, 3))
    chosen = refs.for_views(cameras)
    expected = ["front", "side", "side", "back", "back"]
    for row, label in zip(chosen, expected, strict=True):
        assert torch.equal(row, refs.tokens[refs.labels.index(label)])
    style = References.encode(prior, {"style": torch.rand(1, 3, 32, 32)})
    assert torch.equal(style.for_views(cameras), style.tokens.expand(5, -1, -1))


def test_a_prior_without_image_conditioning_is_refused_naming_what_would_work():
    from m3d.errors import InputError
    from m3d.priors.references import References, scaled_weights

    torch.manual_seed(0)
    with pytest.raises(InputError, match="no image conditioning; use a builtin prior trained"):
        References.encode(BuiltinPixelPrior(TINY), {"style": torch.rand(1, 3, 32, 32)})
    assert scaled_weights((50.0, 50.0), 5.0) == (2.5, 2.5)
    assert scaled_weights((40.0, 60.0), 100.0) == (40.0, 60.0)


def test_added_branches_train_at_their_own_rate_and_such_a_run_resumes_exactly():
    from helpers import assert_resume_is_exact

    from training.run import grown, is_branch

    torch.manual_seed(0)
    cfg = TrainConfig(steps=3, scenes=1, views=2, lr=1e-3)
    run = grown(train(start(PixelRecipe(BuiltinPixelPrior(TINY), cfg)), stop=1), True, True, 10.0)
    base, branches = run.optimizer.param_groups
    assert base["lr"] == 1e-3 and branches["lr"] == pytest.approx(1e-2)
    names = {id(p): n for n, p in named_parameters(run.recipe).items()}
    assert all(is_branch(names[id(p)]) for p in branches["params"])
    assert not any(is_branch(names[id(p)]) for p in base["params"])
    assert run.recipe.cfg.branch_lr_scale == 10.0

    def fresh():
        torch.manual_seed(0)
        prior = BuiltinPixelPrior(replace(TINY, camera=True, reference=True))
        return start(PixelRecipe(prior, replace(cfg, steps=4, branch_lr_scale=10.0)))

    assert_resume_is_exact(fresh)


def _old_layout(checkpoint):
    """`checkpoint` (an image-conditioned run's) as the layout before `reference_as_prompt`
    wrote it: no such key, an encoder of other names and reference attention of its own, each
    with its moving average and optimizer state."""
    from m3d.formats.checkpoint import Checkpoint

    manifest = checkpoint.manifest
    record = manifest.lineage[-1]
    prior = {k: v for k, v in record.config["prior"].items() if k != "reference_as_prompt"}
    old = {"reference_encoder.norm.weight": torch.ones(32)}
    old["denoiser.attend2_reference.attention.out_proj.weight"] = torch.randn(32, 32)
    tensors = {k: v for k, v in checkpoint.tensors.items() if "reference_encoder.tokens" not in k}
    for name, value in old.items():
        tensors |= {name: value, f"ema.{name}": value, f"optim.{name}.exp_avg": value}
        tensors[f"optim.{name}.exp_avg_sq"] = value.abs()
        tensors[f"optim.{name}.step"] = torch.tensor(2.0)
    optimizer = manifest.optimizer
    names = [n for n in optimizer.params if "reference_encoder.tokens" not in n]
    groups = [
        {**g, "params": [n for n in g["params"] if n in names] + list(old)}
        for g in optimizer.param_groups
    ]
    optimizer = replace(optimizer, params=names + list(old), param_groups=groups)
    lineage = (*manifest.lineage[:-1], replace(record, config=record.config | {"prior": prior}))
    return Checkpoint(replace(manifest, lineage=lineage, optimizer=optimizer), tensors)


def test_a_file_of_the_older_reference_layout_loads_without_it_and_resumes_with_a_fresh_one(
    caplog,
):
    from m3d.priors.builtin.model import load_builtin_prior
    from training.run import from_checkpoint

    torch.manual_seed(0)
    cfg = TrainConfig(steps=3, scenes=1, views=2, lr=1e-2, ema=0.5)
    run = train(start(PixelRecipe(BuiltinPixelPrior(replace(TINY, reference=True)), cfg)), stop=2)
    old = _old_layout(run.checkpoint())
    loaded = load_builtin_prior(old, "old.prior")
    assert not loaded.image_conditioned
    assert "older layout" in caplog.text and "--reference" in caplog.text
    averaged = old.tensors["ema.denoiser.out.2.weight"].float()
    assert torch.equal(loaded.denoiser.out[-1].weight, averaged)  # the rest loads as it was
    resumed = from_checkpoint(old, "old.prior")
    prior = resumed.recipe.prior
    assert prior.image_conditioned and prior.config.reference_as_prompt
    assert resumed.iteration == 2
    kept = named_parameters(run.recipe)
    for name, p in named_parameters(resumed.recipe).items():
        if name.startswith("reference_encoder."):
            assert p not in resumed.optimizer.state  # fresh in Adam
        else:
            assert torch.equal(p, kept[name]), name
            state = resumed.optimizer.state[p]["exp_avg_sq"]
            assert torch.equal(state, run.optimizer.state[kept[name]]["exp_avg_sq"]), name
    train(resumed)
    assert resumed.iteration == 3


def test_a_reference_only_run_trains_the_encoder_and_keeps_every_other_weight(tmp_path):
    import subprocess
    import sys

    from m3d.formats.checkpoint import read_checkpoint_file
    from m3d.priors.builtin.model import load_builtin_prior
    from tests.builders import prior_file

    torch.manual_seed(0)
    base = BuiltinPixelPrior(TINY)
    with torch.no_grad():
        base.denoiser.out[-1].weight.normal_(0, 0.05)
    init = prior_file(tmp_path / "base.prior", base)
    out = tmp_path / "styled.prior"
    command = [sys.executable, "-m", "training", "pixel", "--init", str(init), "--steps", "3"]
    done = subprocess.run([*command, "--reference", "--reference-only", "-o", str(out)])
    assert done.returncode == 0
    checkpoint = read_checkpoint_file(out, ("prior",))
    trained = load_builtin_prior(checkpoint, str(out))
    assert trained.image_conditioned
    for name in ("denoiser", "text_encoder"):
        kept, was = trained.modules()[name].state_dict(), base.modules()[name].state_dict()
        assert all(torch.equal(kept[k], was[k]) for k in was), name
    moments = {k: v for k, v in checkpoint.tensors.items() if k.endswith(".exp_avg")}
    assert moments and all(k.startswith("optim.reference_encoder.") for k in moments)
    assert any(float(v.abs().max()) > 0 for v in moments.values())  # it took steps
    refused = subprocess.run(
        [*command, "--reference-only", "-o", str(tmp_path / "x.prior")],
        capture_output=True,
        text=True,
    )
    assert refused.returncode == 2
    assert "--reference-only: give --init FILE and --reference with it" in refused.stderr

"""Camera-aware priors: the camera branch, its files, and every stage handing it the views'
cameras."""

from dataclasses import replace

import pytest
import torch
from builders import tiny_pixel_config

from m3d.formats.checkpoint import checkpoint_from_bytes, checkpoint_to_bytes
from m3d.priors.builtin.model import (
    BuiltinPixelPrior,
    load_builtin_prior,
    with_branches,
)
from m3d.priors.schedule import TimestepRange
from m3d.priors.sds import SDSConfig, sds
from m3d.render.cameras import COARSE_CAMERAS, sample_cameras
from training.recipes import PixelRecipe, TrainConfig
from training.run import start, train

TINY = tiny_pixel_config()
FRONT_AND_BACK = torch.tensor([[20.0, 0.0, 1.7, 1.0], [20.0, 180.0, 1.7, 1.0]])


def _aware(seed: int = 0) -> BuiltinPixelPrior:
    """A tiny camera-aware prior whose camera branch (and output) is not zero."""
    torch.manual_seed(seed)
    prior = BuiltinPixelPrior(replace(TINY, camera=True))
    with torch.no_grad():
        prior.denoiser.out[-1].weight.normal_(0, 0.05)
        prior.denoiser.camera[-1].weight.normal_(0, 0.5)
    return prior.to("cpu")


def _predict(prior, camera):
    g = torch.Generator().manual_seed(0)
    noisy = torch.randn(2, 3, 16, 16, generator=g)
    text = prior.encode_prompts(["a red mug, front view"] * 2, ["", ""]).cond
    with torch.no_grad():
        return prior.predict_noise(noisy, torch.tensor([300, 300]), text, camera)


def test_a_camera_branch_added_to_trained_weights_changes_no_prediction():
    torch.manual_seed(0)
    plain = BuiltinPixelPrior(TINY)
    with torch.no_grad():
        plain.denoiser.out[-1].weight.normal_(0, 0.05)
    aware = with_branches(plain, camera=True)
    assert aware.camera_aware and not plain.camera_aware
    assert torch.equal(_predict(aware, FRONT_AND_BACK), _predict(plain, None))


def test_a_trained_camera_branch_tells_views_apart_and_no_camera_is_distance_zero():
    prior = _aware()
    front, back = _predict(prior, FRONT_AND_BACK[[0, 0]]), _predict(prior, FRONT_AND_BACK[[1, 1]])
    assert (front - back).abs().max() > 1e-3
    none = _predict(prior, None)
    assert torch.equal(_predict(prior, torch.zeros(2, 4)), none)
    assert not torch.equal(none, front)
    # A prior without the branch ignores any camera.
    torch.manual_seed(0)
    plain = BuiltinPixelPrior(TINY)
    assert torch.equal(_predict(plain, FRONT_AND_BACK), _predict(plain, None))


def test_sds_hands_the_cameras_to_both_halves_of_guidance():
    prior, seen = _aware(), []
    predict = prior.predict_noise

    def spy(noisy, t, embedding, camera=None):
        seen.append(camera)
        return predict(noisy, t, embedding, camera)

    prior.predict_noise = spy
    images = torch.rand(2, 3, 16, 16, generator=torch.Generator().manual_seed(1))
    cfg = SDSConfig(5.0, TimestepRange(), "uniform")
    prompts = ["a red mug, front view", "a red mug, back view"]
    a = sds(prior, images, prompts, cfg, torch.Generator().manual_seed(2), camera=FRONT_AND_BACK)
    assert torch.equal(seen[-1], torch.cat([FRONT_AND_BACK, FRONT_AND_BACK]))
    b = sds(
        prior, images, prompts, cfg, torch.Generator().manual_seed(2), camera=FRONT_AND_BACK.flip(0)
    )
    assert not torch.allclose(a.gradient, b.gradient)


def test_every_sds_stage_gives_its_prior_the_cameras_it_sampled():
    from builders import loaded

    from m3d.stages import coarse
    from m3d.stages.config import PRESETS
    from m3d.stages.request import Given

    cfg = replace(
        PRESETS["cpu"].coarse,
        iters=2,
        batch=2,
        resolution=16,
        samples_per_ray=32,
        occupancy_resolution=16,
    )
    prior, seen = _aware(), []
    predict = prior.predict_noise

    def spy(noisy, t, embedding, camera=None):
        seen.append(camera)
        return predict(noisy, t, embedding, camera)

    prior.predict_noise = spy
    coarse.run(coarse.resolve(Given("a red cube", config=cfg, prior=loaded(prior))))
    assert len(seen) == 2 and all(c is not None and c.shape == (4, 4) for c in seen)
    cameras = torch.cat(seen)
    low, high = cfg.distance_range
    assert bool(((cameras[:, 2] >= low) & (cameras[:, 2] <= high)).all())
    assert not torch.equal(seen[0], seen[1])  # drawn afresh at each iteration


def test_a_camera_aware_prior_file_round_trips_and_old_files_load_without_cameras():
    cfg = TrainConfig(steps=2, scenes=1, views=2, lr=1e-3)
    torch.manual_seed(0)
    run = train(start(PixelRecipe(BuiltinPixelPrior(replace(TINY, camera=True)), cfg)))
    checkpoint = checkpoint_from_bytes(checkpoint_to_bytes(run.checkpoint()), "x.prior")
    loaded = load_builtin_prior(checkpoint, "x.prior")
    assert loaded.camera_aware
    branch = dict(loaded.denoiser.named_parameters())["camera.2.weight"]
    assert branch.abs().max() > 0, "two steps moved the branch off zero"
    # A file recorded before cameras has no `camera` key: it loads as a prior without them.
    record = checkpoint.manifest.lineage[-1]
    before = {k: v for k, v in record.config["prior"].items() if k != "camera"}
    old = replace(
        checkpoint.manifest,
        lineage=(replace(record, config=record.config | {"prior": before}),),
    )
    tensors = {k: v for k, v in checkpoint.tensors.items() if ".camera." not in k}
    legacy = load_builtin_prior(replace(checkpoint, manifest=old, tensors=tensors), "old.prior")
    assert not legacy.camera_aware


def test_the_pixel_recipe_drops_a_share_of_cameras_and_draws_nothing_for_a_plain_prior():
    from training.recipes import dropped_cameras

    cameras = sample_cameras(400, COARSE_CAMERAS, torch.Generator().manual_seed(0)).conditioning()
    g = torch.Generator().manual_seed(1)
    kept = dropped_cameras(_aware(), cameras, 0.25, g)
    dropped = (kept[:, 2] == 0).float().mean().item()
    assert 0.18 < dropped < 0.32 and torch.equal(kept[kept[:, 2] > 0], cameras[kept[:, 2] > 0])
    state = g.get_state()
    torch.manual_seed(0)
    assert dropped_cameras(BuiltinPixelPrior(TINY), cameras, 0.25, g) is None
    assert torch.equal(g.get_state(), state)


@pytest.mark.parametrize("aware", [False, True])
def test_onnx_export_keeps_the_camera_input(tmp_path, aware):
    from m3d.formats.onnx_folder import write_folder
    from m3d.priors.onnx_prior import export_onnx, load_onnx_prior

    prior = _aware() if aware else BuiltinPixelPrior(TINY)
    cfg = TrainConfig(steps=1, scenes=1, views=1)
    data = checkpoint_to_bytes(start(PixelRecipe(prior, cfg)).checkpoint())
    folder = tmp_path / "onnx"
    write_folder(folder, export_onnx(prior, data, "x.prior"), overwrite=False)
    loaded, _ = load_onnx_prior(str(folder))
    assert ("camera" in loaded.denoiser.inputs) == aware
    assert torch.allclose(
        _predict(loaded, FRONT_AND_BACK), _predict(prior, FRONT_AND_BACK), atol=1e-4
    )


def test_camera_use_is_zero_without_a_camera_branch_and_turns_each_camera_half_way_round():
    from m3d.world.captions import parse
    from training.quality import camera_use

    fronted = [parse("a mug"), parse("a house")]
    torch.manual_seed(0)
    plain = BuiltinPixelPrior(TINY)
    blind = camera_use(plain, fronted, views=4)
    assert blind["views"] == 8 and blind["gain"] == 0.0
    prior, seen = _aware(), []
    predict = prior.predict_noise

    def spy(noisy, t, embedding, camera=None):
        seen.append(camera)
        return predict(noisy, t, embedding, camera)

    prior.predict_noise = spy
    used = camera_use(prior, fronted, views=4)
    assert used["gain"] != 0.0
    right, turned = seen
    assert torch.equal(right[:, [0, 2, 3]], turned[:, [0, 2, 3]])
    difference = (turned[:, 1] - right[:, 1]) % 360.0
    assert torch.allclose(difference, torch.full_like(difference, 180.0))


def test_camera_gain_compares_each_views_camera_with_another_views():
    from m3d.world.captions import parse
    from training.quality import camera_gain

    described = [parse("a red cube"), parse("a mug")]
    torch.manual_seed(0)
    assert camera_gain(BuiltinPixelPrior(TINY), described, views=4)["gain"] == 0.0
    prior, seen = _aware(), []
    predict = prior.predict_noise

    def spy(noisy, t, embedding, camera=None):
        seen.append(camera)
        return predict(noisy, t, embedding, camera)

    prior.predict_noise = spy
    assert camera_gain(prior, described, views=4)["gain"] != 0.0
    right, shuffled = seen
    assert not torch.equal(right, shuffled)
    assert sorted(map(tuple, right.tolist())) == sorted(map(tuple, shuffled.tolist()))

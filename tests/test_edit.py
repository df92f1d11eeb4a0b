"""Fields optimized with a latent prior: `m3d coarse` on one, `m3d edit`, `refine --as field`."""

import json
import subprocess
from dataclasses import replace

import pytest
import torch
from builders import loaded, sphere_field_checkpoint, tiny_checkpoint, tiny_latent_prior
from helpers import M3D
from test_diffusers_prior import cache, pipelines  # noqa: F401 (fixtures)

from m3d.fields.state import load_field
from m3d.formats.checkpoint import checkpoint_from_bytes, checkpoint_to_bytes
from m3d.priors.builtin.model import BuiltinLatentPrior
from m3d.priors.load import open_prior
from m3d.stages import coarse, edit, runner
from m3d.stages.config import PRESETS, CoarseConfig, EditConfig, config_from_dict
from m3d.stages.request import Given

pytestmark = pytest.mark.usefixtures("one_thread")  # bit for bit

SMALL = ["--iters", "1", "--batch", "1", "--resolution", "16", "-q"]
CFG = replace(PRESETS["cpu"].edit, iters=3, batch=1, resolution=16)


@pytest.fixture
def field(tmp_path):
    path = tmp_path / "f.m3d"
    path.write_bytes(checkpoint_to_bytes(sphere_field_checkpoint()))
    return path


def _read(path):
    return checkpoint_from_bytes(path.read_bytes(), str(path))


def _edit(field, cfg, prior, prompt, pixel_prior=None):
    """An edit of `field` with tiny priors, resolved as the command resolves one."""
    pixel = None if pixel_prior is None else loaded(pixel_prior, "tiny-pixel")
    given = Given(prompt, config=cfg, prior=loaded(prior), pixel_prior=pixel, input=field)
    return edit.run(edit.resolve(given))


def test_coarse_optimizes_a_field_with_the_builtin_latent_prior(m3d, tmp_path):
    out = tmp_path / "f.m3d"
    done = m3d(
        "coarse",
        "a red cube",
        "--prior",
        "builtin:latent",
        "--preset",
        "cpu",
        "--iters",
        "2",
        "--batch",
        "1",
        "--resolution",
        "16",
        "-o",
        str(out),
    )
    assert done.returncode == 0, done.stderr.decode()
    result = _read(out)
    record = result.manifest.lineage[-1]
    assert result.manifest.prior.id == "builtin:latent"
    # the latent prior's coarse-stage guidance, not the one the fine stages use
    guidance = BuiltinLatentPrior.coarse_guidance_scale
    assert record.config["guidance_scale"] == guidance != BuiltinLatentPrior.guidance_scale
    fresh = coarse.start_run(
        "a red cube", config_from_dict(CoarseConfig, record.config, "f"), 0, None
    ).checkpoint(with_optimizer=False)
    assert not torch.equal(fresh.tensors["geometry.encoding"], result.tensors["geometry.encoding"])


def test_a_pipe_of_coarse_edit_refine_records_the_edit(tmp_path):
    mesh = tmp_path / "m.m3d"
    m3d = str(M3D)
    line = (
        f"set -o pipefail; {m3d} coarse 'a red cube' --preset cpu {' '.join(SMALL)} "
        f"| {m3d} edit --prompt 'a blue cube' --preset cpu {' '.join(SMALL)} "
        f"| {m3d} refine --preset cpu --grid 16 {' '.join(SMALL)} > {mesh}"
    )
    done = subprocess.run(["bash", "-c", line], capture_output=True, timeout=300)
    assert done.returncode == 0, done.stderr.decode()
    manifest = _read(mesh).manifest
    assert manifest.kind == "dmtet" and manifest.prompt == "a blue cube"
    assert [r.stage for r in manifest.lineage] == ["coarse", "edit", "extract", "refine"]
    record = manifest.lineage[1]
    assert record.config["base_prompt"] == "a red cube" and record.iterations == 1
    assert record.config["guidance_scale"] == 5.0  # the builtin latent prior's own


@pytest.mark.parametrize(("keep", "structure"), [(False, 0.0), (True, 0.0), (False, 100.0)])
def test_a_resumed_edit_equals_an_uninterrupted_one(keep, structure):
    prior = tiny_latent_prior()
    cfg = replace(CFG, keep_geometry=keep, structure_weight=structure, base_prompt="a red sphere")
    field = sphere_field_checkpoint()
    straight = edit.start_run(field, "f", cfg, 1, None, "cpu", "a blue cube", "")
    edit.optimize(straight, prior)
    first = edit.start_run(field, "f", cfg, 1, None, "cpu", "a blue cube", "")
    edit.optimize(first, prior, stop=2)
    saved = first.checkpoint(with_optimizer=True)
    assert (edit.ANCHOR in saved.tensors) == bool(structure)  # only a resumable save holds it
    assert edit.ANCHOR not in first.checkpoint(with_optimizer=False).tensors
    data = checkpoint_to_bytes(saved)
    resumed = runner.restored(edit.STAGE, None, checkpoint_from_bytes(data, "x.m3d"), "x.m3d")
    assert resumed.iteration == 2 and resumed.cfg == straight.cfg
    edit.optimize(resumed, prior)
    for name, value in straight.checkpoint().tensors.items():
        assert torch.equal(value, resumed.checkpoint().tensors[name]), name
    assert [r.stage for r in resumed.checkpoint().manifest.lineage] == ["coarse", "edit"]


def test_the_structure_term_holds_an_edit_to_its_input():
    from m3d.stages.structure import Anchor, occupancy, structure_loss

    field = sphere_field_checkpoint()
    volume = PRESETS["cpu"].coarse  # the sphere's samples per ray and bound
    geometry = load_field(
        replace(volume, samples_per_ray=64, occupancy_resolution=16), field.tensors, "f"
    )[0]
    anchor = Anchor.of(geometry, replace(volume, samples_per_ray=64))
    assert anchor.at(torch.tensor([[0.0, 0.0, 0.0], [1.5, 1.5, 1.5]])).tolist() == pytest.approx(
        [1.0, 0.0], abs=1e-3
    )
    level = anchor.level  # the sphere's density softplus(10 (1 - |x| / 0.5)) is there at:
    radius = 0.5 * (1 - float(torch.log(torch.expm1(torch.tensor(level)))) / 10)
    assert float(anchor.at(torch.tensor([[radius, 0.0, 0.0]]))) == pytest.approx(0.5, abs=0.05)
    assert float(occupancy(torch.tensor(level), level)) == pytest.approx(0.5)
    prior, ends = tiny_latent_prior(), {}
    for weight in (0.0, 1000.0):
        cfg = replace(CFG, iters=4, structure_weight=weight, pixel_weight=0.0)
        run = edit.start_run(field, "f", cfg, 1, None, "cpu", "a blue cube", "")
        edit.optimize(run, prior)
        with torch.no_grad():
            held = structure_loss(run.geometry, anchor, torch.Generator().manual_seed(0))
        ends[weight] = float(held)
    assert ends[1000.0] < 0.5 * ends[0.0]


@pytest.mark.parametrize(
    ("base", "new", "kept"),
    [
        ("a red sphere", "a blue sphere", True),
        ("a white cube", "a purple cube", True),
        ("a red cube", "a red cube with white stripes", True),
        ("A red cube.", "a wooden cube", True),
        ("a red cube", "a red sphere", False),
        ("a red cube", "a blue sphere", False),
        ("a mug", "a mug, front view", False),
        ("a red cube", "a red cube", False),  # no change: the fine NeRF, free to sharpen
    ],
)
def test_an_edit_tells_an_appearance_change_from_a_shape_change(base, new, kept):
    from m3d.stages.structure import appearance_only

    assert appearance_only(base, new) is kept


@pytest.mark.parametrize(
    ("prompt", "given", "used"),
    [("a blue sphere", None, 10000.0), ("a red cube", None, 100.0), ("a blue sphere", 7.0, 7.0)],
)
def test_an_edit_records_the_structure_weight_its_prompts_call_for(field, prompt, given, used):
    cfg = replace(CFG, iters=1, structure_weight=given, pixel_weight=0.0)
    done = _edit(_read(field), cfg, tiny_latent_prior(), prompt)  # the field is "a red sphere"
    record = done.manifest.lineage[-1]
    assert record.config["structure_weight"] == used
    assert record.config["base_prompt"] == "a red sphere"


def test_keep_geometry_leaves_the_density_bit_identical():
    field = sphere_field_checkpoint()
    with torch.no_grad():  # an albedo with an opinion, so that the albedo rows get gradients
        field.tensors["geometry.density_albedo.out.weight"].normal_(0, 0.5)
    result = _edit(field, replace(CFG, keep_geometry=True), tiny_latent_prior(), "a blue cube")
    assert result.manifest.lineage[-1].config["keep_geometry"] is True
    before, after = field.tensors, result.tensors
    for name in before:
        if name.startswith(("geometry.encoding", "geometry.density_albedo.hidden", "geometry.nor")):
            assert torch.equal(before[name], after[name]), name
    for name in ("geometry.density_albedo.out.weight", "geometry.density_albedo.out.bias"):
        assert torch.equal(before[name][0], after[name][0]), name
        assert not torch.equal(before[name][1:], after[name][1:]), name
    assert torch.equal(before["occupancy.density"], after["occupancy.density"])
    volume = config_from_dict(CoarseConfig, field.manifest.lineage[0].config, "f")
    points = torch.rand(256, 3, generator=torch.Generator().manual_seed(0)) * 2 - 1
    a, b = (load_field(volume, t, "f")[0] for t in (before, after))
    with torch.no_grad():
        assert torch.equal(a.density(points), b.density(points))
        assert not torch.equal(a.albedo(points), b.albedo(points))


def test_coarse_and_edit_run_on_a_stable_diffusion_pipeline(pipelines):  # noqa: F811
    prior = open_prior(f"diffusers:{pipelines / 'sd'}", "latent")
    small = {"iters": 1, "batch": 1, "resolution": 16, "samples_per_ray": 32}
    cfg = replace(PRESETS["cpu"].coarse, **small, occupancy_resolution=16)
    field = coarse.run(coarse.resolve(Given("a red cube", config=cfg, prior=prior)))
    assert field.manifest.lineage[-1].config["guidance_scale"] == 100.0
    given = Given("a blue cube", config=replace(CFG, iters=1), prior=prior, input=field)
    result = edit.run(edit.resolve(given))
    assert result.manifest.kind == "field" and result.manifest.prompt == "a blue cube"
    assert result.manifest.lineage[-1].config["guidance_scale"] == 100.0
    changed = result.tensors["geometry.encoding"], field.tensors["geometry.encoding"]
    assert not torch.equal(*changed)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["DMTET", "--prompt", "a blue cube"], "edit works on a field checkpoint; edit the field"),
        (["FIELD", "--prompt", "a blue frobnicator"], "'frobnicator' not in the builtin priors"),
        (["FIELD"], "give the new prompt: --prompt TEXT"),
        (["FIELD", "--prompt", "a blue cube", "-o", "FIELD"], "exists"),
    ],
)
def test_edit_refuses_bad_input_up_front(args, message, m3d, field, tmp_path):
    dmtet = tmp_path / "m.m3d"
    dmtet.write_bytes(checkpoint_to_bytes(tiny_checkpoint("dmtet")))
    names = {"FIELD": str(field), "DMTET": str(dmtet)}
    output = [] if "-o" in args else ["-o", str(tmp_path / "x.m3d")]
    done = m3d("edit", *[names.get(a, a) for a in args], *SMALL, *output)
    assert done.returncode == 2 and message in done.stderr.decode(), done.stderr.decode()
    assert len(done.stderr.decode().strip().splitlines()) == 1
    assert not (tmp_path / "x.m3d").exists()


def test_refine_as_field_writes_a_field_with_an_edit_record(m3d, field, tmp_path):
    out = tmp_path / "fine.m3d"
    done = m3d("refine", str(field), "--as", "field", *SMALL, "-o", str(out))
    assert done.returncode == 0, done.stderr.decode()
    info = json.loads(m3d("info", str(out)).stdout)["manifest"]
    assert info["kind"] == "field" and info["prompt"] == "a red sphere"
    assert [r["stage"] for r in info["lineage"]] == ["coarse", "edit"]
    assert info["lineage"][-1]["config"]["base_prompt"] == "a red sphere"
    mesh = tmp_path / "m.m3d"
    mesh.write_bytes(checkpoint_to_bytes(tiny_checkpoint("dmtet")))
    refused = m3d("refine", str(mesh), "--as", "field", *SMALL, "-o", str(tmp_path / "x.m3d"))
    assert refused.returncode == 2, refused.stderr.decode()
    assert "refine --as field works on a field checkpoint" in refused.stderr.decode()
    grid = m3d(
        "refine", str(field), "--as", "field", "--grid", "16", *SMALL, "-o", str(tmp_path / "x.m3d")
    )
    assert grid.returncode == 2 and "--grid and --threshold" in grid.stderr.decode()


def test_an_edit_scores_its_views_as_the_stage_of_its_priors_space_and_records_it():
    from builders import tiny_pixel_prior

    from m3d.stages.config import RefineConfig

    named = ("t_range", "weighting", "focal_range")
    field, cfg = sphere_field_checkpoint(), replace(CFG, iters=1)
    latent = _edit(field, cfg, tiny_latent_prior(), "a blue cube")
    pixel = _edit(field, cfg, tiny_pixel_prior(), "a blue cube")
    recorded = {
        space: config_from_dict(type(CFG), result.manifest.lineage[-1].config, "e")
        for space, result in (("latent", latent), ("pixel", pixel))
    }
    for name in named:
        assert getattr(recorded["latent"], name) == getattr(RefineConfig(), name), name
        assert getattr(recorded["pixel"], name) == getattr(CoarseConfig(), name), name
    assert recorded["latent"].focal_range != recorded["pixel"].focal_range
    # What a config sets itself is kept, whatever the prior.
    own = _edit(field, replace(cfg, t_range=(0.1, 0.2)), tiny_pixel_prior(), "a cube")
    assert own.manifest.lineage[-1].config["t_range"] == [0.1, 0.2]


def test_a_latent_edit_adds_the_pixel_prior_at_refines_weight_and_a_pixel_edit_none():
    from builders import tiny_pixel_prior

    from m3d.stages.config import RefineConfig

    field, cfg = sphere_field_checkpoint(), replace(CFG, iters=1)
    pixel = tiny_pixel_prior()
    runs = {
        "beside": _edit(field, cfg, tiny_latent_prior(), "a cube", pixel),
        "alone": _edit(field, cfg, tiny_latent_prior(), "a cube"),
        "pixel": _edit(field, cfg, pixel, "a cube"),
    }
    weights = {k: r.manifest.lineage[-1].config["pixel_weight"] for k, r in runs.items()}
    assert weights == {"beside": RefineConfig().pixel_weight, "alone": 0.0, "pixel": 0.0}
    moved = runs["beside"].tensors["geometry.density_albedo.out.weight"]
    assert not torch.equal(moved, runs["alone"].tensors["geometry.density_albedo.out.weight"])


def test_edit_with_the_builtin_priors_records_the_builtin_pixel_prior_beside(m3d, field, tmp_path):
    out = tmp_path / "e.m3d"
    done = m3d("edit", str(field), "--prompt", "a blue cube", *SMALL, "-o", str(out))
    assert done.returncode == 0, done.stderr.decode()
    config = _read(out).manifest.lineage[-1].config
    assert config["pixel_weight"] == PRESETS["cpu"].refine.pixel_weight > 0
    pixel = m3d(
        "edit",
        str(field),
        "--prompt",
        "a blue cube",
        "--prior",
        "builtin:pixel",
        "--pixel-prior",
        "builtin:pixel",
        *SMALL,
        "-o",
        str(tmp_path / "p"),
    )
    assert pixel.returncode == 2, pixel.stderr.decode()
    assert "--prior builtin:pixel is a pixel prior; it scores alone" in pixel.stderr.decode()
    recorded = {k: v for k, v in config.items() if not k.startswith("pixel_")}
    assert config_from_dict(EditConfig, recorded, "old").pixel_weight == 0.0  # before: none

"""IP-Adapter on a Stable Diffusion prior: a tiny random adapter and CLIP image encoder built
here, loaded from a local folder (safetensors only), its image tokens computed once per run,
the joint term through the U-Net's added conditions, in coarse and refine."""

import json
import shutil

import numpy as np
import pytest
import torch
from builders import tiny_ip_adapter, tiny_pipelines
from helpers import invoke
from test_bad_input import error_line

from m3d.errors import InputError
from m3d.formats.images import write_image
from m3d.priors.load import open_prior, prior_ref
from m3d.stages import coarse
from m3d.stages.request import Given


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    """The tiny pipelines (sd/, if/), an adapter for sd/ (ipa/) and a style picture."""
    root = tiny_pipelines(tmp_path_factory.mktemp("pipelines"))
    tiny_ip_adapter(root / "ipa", root / "sd")
    pixels = np.random.default_rng(0).random((20, 20, 3))
    write_image(root / "style.png", pixels * [1.0, 0.2, 0.2])
    return root


@pytest.fixture(autouse=True)
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("M3D_CACHE", str(tmp_path / "cache"))


def _adapted(folders, adapter=None) -> str:
    return f"diffusers:{folders / 'sd'}#ip-adapter={adapter or folders / 'ipa'}"


def _predict(prior, reference=None):
    g = torch.Generator().manual_seed(0)
    noisy = torch.randn(2, 4, 8, 8, generator=g)
    text = prior.encode_prompts(["a cube"] * 2, ["", ""]).cond
    with torch.no_grad():
        return prior.predict_noise(noisy, torch.tensor([100, 600]), text, None, reference)


def test_an_adapter_makes_the_prior_read_images_and_zero_tokens_are_none(folders):
    plain = open_prior(f"diffusers:{folders / 'sd'}", "latent").model
    adapted = open_prior(_adapted(folders), "latent").model
    assert adapted.image_conditioned and not plain.image_conditioned
    with pytest.raises(ValueError, match="no image conditioning"):
        plain.encode_references(torch.rand(1, 3, 16, 16))
    tokens = adapted.encode_references(torch.rand(2, 3, 20, 28))  # any size
    assert tokens.shape == (2, 4, 16)  # the adapter's 4 tokens of the U-Net's 16 channels
    assert torch.equal(_predict(adapted), _predict(plain))
    assert torch.equal(_predict(adapted, torch.zeros_like(tokens)), _predict(plain))
    steered = _predict(adapted, tokens)
    assert not torch.allclose(steered, _predict(plain), atol=1e-3)
    other = adapted.encode_references(torch.rand(2, 3, 20, 28))
    assert not torch.allclose(_predict(adapted, other), steered, atol=1e-3)


def test_a_checkpoint_records_the_adapter_with_the_pipeline(folders):
    plain, adapted = (
        prior_ref(f"diffusers:{folders / 'sd'}", "latent"),
        prior_ref(_adapted(folders), "latent"),
    )
    assert adapted.id.endswith(f"#ip-adapter={folders / 'ipa'}")
    assert adapted.sha256 != plain.sha256 and len(adapted.sha256) == 64


def test_coarse_and_refine_take_a_style_image_through_the_adapter(folders, tmp_path):
    field, mesh = tmp_path / "f.m3d", tmp_path / "m.m3d"
    style = ["--style", str(folders / "style.png"), "--style-weights", "40,60"]
    small = ["--iters", "2", "--batch", "1", "-q"]
    done = invoke(
        ["coarse", "a cube", "--prior", _adapted(folders), *style, *small, "--resolution", "16"]
        + ["-o", str(field)]
    )
    assert done.returncode == 0, done.stderr.decode()
    done = invoke(
        ["refine", str(field), "--prior", _adapted(folders), *style, *small, "--resolution", "32"]
        + ["--grid", "16", "-o", str(mesh)]
    )
    assert done.returncode == 0, done.stderr.decode()
    manifest = json.loads(invoke(["info", str(mesh)]).stdout)["manifest"]
    assert manifest["prior"]["id"] == _adapted(folders)
    for record in manifest["lineage"][0], manifest["lineage"][-1]:
        assert record["config"]["style_weights"] == [40.0, 60.0]
        assert len(record["config"]["style_image"]) == 64
        assert record["config"]["guidance_scale"] == 100.0  # 40 and 60 in the prior's units


def test_the_image_is_encoded_once_per_run(folders):
    prior = open_prior(_adapted(folders), "latent")
    calls = []
    encoder = prior.model.adapter.encoder
    forward = encoder.forward
    encoder.forward = lambda *a, **k: calls.append(1) or forward(*a, **k)
    options = {"iters": 3, "batch": 1, "resolution": 16}
    given = Given("a cube", preset="cpu", prior=prior, options=options)
    styled = Given(**{**vars(given), "style": str(folders / "style.png")})
    coarse.run(coarse.resolve(styled))
    assert len(calls) == 1


def _copy(folders, tmp_path):
    adapter = tmp_path / "ipa"
    shutil.copytree(folders / "ipa", adapter)
    return adapter


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ("bin", "not a .safetensors file; m3d never loads pickled weights"),
        ("pickle", "a pickle file in a diffusers folder"),
        ("no-encoder", "no image encoder beside it"),
        ("two", "the folder holds 2 weights files; name the adapter's file"),
        ("foreign", "no image_proj.* tensors; not an IP-Adapter weights file"),
        ("missing", "no such file or folder; give an IP-Adapter folder"),
    ],
)
def test_an_adapter_folder_is_checked_before_loading(folders, tmp_path, change, message):
    from safetensors.torch import save_file

    adapter = _copy(folders, tmp_path)
    value = str(adapter)
    if change == "bin":
        (adapter / "ip-adapter.bin").write_bytes(b"pickled")
        value = str(adapter / "ip-adapter.bin")
    elif change == "pickle":
        (adapter / "image_encoder" / "pytorch_model.bin").write_bytes(b"pickled")
    elif change == "no-encoder":
        shutil.rmtree(adapter / "image_encoder")
    elif change == "two":
        shutil.copy(adapter / "ip-adapter.safetensors", adapter / "ip-adapter-plus.safetensors")
    elif change == "foreign":
        (adapter / "ip-adapter.safetensors").unlink()
        save_file({"weight": torch.zeros(2)}, adapter / "other.safetensors")
    else:
        value = str(tmp_path / "nothing")
    with pytest.raises(InputError, match=message):
        open_prior(_adapted(folders, value), "latent")


def test_adapter_errors_are_one_line_from_the_command_line(folders, tmp_path):
    out = ["-o", str(tmp_path / "x.m3d")]
    line = error_line(invoke(["coarse", "a cube", "--prior", _adapted(folders, "nowhere"), *out]))
    assert "ip-adapter=nowhere: no such file or folder" in line
    on_if = f"diffusers:{folders / 'if'}#ip-adapter={folders / 'ipa'}"
    line = error_line(invoke(["coarse", "a cube", "--prior", on_if, *out]))
    assert "an IP-Adapter is for a Stable Diffusion pipeline" in line
    sliced = _adapted(folders) + ",attention-slicing"
    line = error_line(invoke(["coarse", "a cube", "--prior", sliced, *out]))
    assert "attention-slicing replaces an IP-Adapter's attention" in line
    style = ["--style", str(folders / "style.png")]
    plain = f"diffusers:{folders / 'sd'}"
    loaded = invoke(["coarse", "a cube", "--prior", plain, *style, *out])  # after loading it
    last = loaded.stderr.decode().strip().splitlines()[-1]
    assert loaded.returncode == 2 and "Traceback" not in loaded.stderr.decode()
    assert last.startswith(f"m3d coarse: error: --style: --prior {plain} has no image conditioning")

"""Real diffusers pipelines as priors, on tiny random-weight models the tests build and save."""

import json
import shutil

import pytest
import torch
from builders import tiny_pipelines

from m3d.errors import InputError
from m3d.priors.load import load_prior
from m3d.priors.schedule import TimestepRange
from m3d.priors.sds import SDSConfig, sds


@pytest.fixture(scope="module")
def pipelines(tmp_path_factory):
    """The tiny pipelines of tests/builders.py (sd/ and if/)."""
    return tiny_pipelines(tmp_path_factory.mktemp("pipelines"))


@pytest.fixture(autouse=True)
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("M3D_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache"


@pytest.mark.parametrize(
    ("name", "space", "shape"), [("sd", "latent", (4, 8, 8)), ("if", "pixel", (3, 16, 16))]
)
def test_pipelines_load_as_priors_with_finite_sds(pipelines, name, space, shape):
    prior, checkpoint = load_prior(f"diffusers:{pipelines / name}", space)
    assert checkpoint is None and prior.space == space and prior.image_size == 16
    assert prior.guidance_scale == (100.0 if space == "latent" else 20.0)
    image = torch.rand(2, 3, 24, 24, generator=torch.Generator().manual_seed(0))
    image.requires_grad_(True)
    prompts = ["a red cube, front view", "a red cube, side view"]
    config = SDSConfig(100.0, TimestepRange(), "uniform")
    out = sds(prior, image, prompts, config, torch.Generator().manual_seed(1))
    assert out.finite and torch.isfinite(out.loss)
    assert out.gradient.shape == (2, *shape)
    out.loss.backward()
    assert image.grad.shape == image.shape and image.grad.abs().sum() > 0
    if space == "latent":  # the gradient passed through the VAE encoder
        assert prior.vae.encoder.conv_in.weight.requires_grad is False


def test_prompt_embeddings_are_cached_on_disk_and_reused(pipelines, cache):
    path = f"diffusers:{pipelines / 'sd'}"
    prior, _ = load_prior(path, "latent")
    first = prior.encode_prompts(["a red cube"], [""]).cond
    files = sorted((cache / "prompts").glob("*.safetensors"))
    assert len(files) == 2  # the prompt and the empty negative
    from safetensors.torch import load_file, save_file

    stored = {f: load_file(f)["embedding"] for f in files}
    target = next(f for f, e in stored.items() if torch.allclose(e, first[0]))
    save_file({"embedding": torch.full_like(first[0], 7.0)}, target)  # a fresh prior reads it
    again, _ = load_prior(path, "latent")
    assert torch.equal(
        again.encode_prompts(["a red cube"], [""]).cond[0], torch.full_like(first[0], 7.0)
    )


def test_two_iteration_coarse_and_refine_runs_use_them(m3d, pipelines, tmp_path):
    field, mesh = tmp_path / "f.m3d", tmp_path / "m.m3d"
    out = m3d(
        "coarse",
        "a red cube",
        "--prior",
        f"diffusers:{pipelines / 'if'}",
        "--iters",
        "2",
        "--batch",
        "1",
        "--resolution",
        "16",
        "-o",
        str(field),
    )
    assert out.returncode == 0, out.stderr.decode()
    out = m3d(
        "refine",
        str(field),
        "--prior",
        f"diffusers:{pipelines / 'sd'}",
        "--iters",
        "2",
        "--batch",
        "1",
        "--resolution",
        "32",
        "--grid",
        "16",
        "-o",
        str(mesh),
    )
    assert out.returncode == 0, out.stderr.decode()
    info = json.loads(m3d("info", str(mesh)).stdout)
    assert info["manifest"]["prior"]["id"] == f"diffusers:{pipelines / 'sd'}"  # --resume reuses it
    refine = info["manifest"]["lineage"][-1]
    assert refine["stage"] == "refine" and refine["config"]["guidance_scale"] == 100.0


def _copy(pipelines, tmp_path, name="sd", tag=""):
    folder = tmp_path / f"copy-{name}{tag}"
    shutil.copytree(pipelines / name, folder)
    return folder


def test_loading_errors_say_what_is_wrong(pipelines, tmp_path, monkeypatch):
    with pytest.raises(InputError, match="no such folder"):
        load_prior(f"diffusers:{tmp_path / 'nowhere'}", "latent")
    (tmp_path / "plain").mkdir()
    with pytest.raises(InputError, match="not a diffusers pipeline folder"):
        load_prior(f"diffusers:{tmp_path / 'plain'}", "latent")
    other = _copy(pipelines, tmp_path)
    index = json.loads((other / "model_index.json").read_text())
    (other / "model_index.json").write_text(json.dumps({**index, "_class_name": "DDPMPipeline"}))
    with pytest.raises(InputError, match="a DDPMPipeline, which m3d cannot use as a prior"):
        load_prior(f"diffusers:{other}", "latent")
    missing = _copy(pipelines, tmp_path, "if")
    shutil.rmtree(missing / "unet")
    with pytest.raises(InputError, match="lacks its unet component"):
        load_prior(f"diffusers:{missing}", "pixel")
    unweighted = _copy(pipelines, tmp_path, tag="-unweighted")
    for weights in (unweighted / "unet").glob("*.safetensors"):
        weights.unlink()
    with pytest.raises(InputError, match="unet: no .safetensors weights"):
        load_prior(f"diffusers:{unweighted}", "latent")
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hub"))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    with pytest.raises(
        InputError, match="not in the offline Hugging Face cache.*huggingface-cli download"
    ):
        load_prior("diffusers:someone/no-such-model", "latent")
    with pytest.raises(InputError, match="unknown option 'turbo'"):
        load_prior(f"diffusers:{pipelines / 'sd'}#turbo", "latent")


def test_stage_refuses_a_prior_of_the_wrong_space_with_exit_2(m3d, pipelines, tmp_path):
    from builders import sphere_field_checkpoint

    from m3d.formats.checkpoint import checkpoint_to_bytes

    field = tmp_path / "f.m3d"
    field.write_bytes(checkpoint_to_bytes(sphere_field_checkpoint()))
    out = m3d(
        "refine",
        str(field),
        "--prior",
        f"diffusers:{pipelines / 'if'}",
        "--iters",
        "1",
        "-o",
        str(tmp_path / "m.m3d"),
    )
    assert out.returncode == 2 and "refine needs a latent prior" in out.stderr.decode()


def test_v_prediction_is_turned_into_noise(pipelines, tmp_path):
    folder = _copy(pipelines, tmp_path)
    config_file = folder / "scheduler" / "scheduler_config.json"
    config = json.loads(config_file.read_text())
    config_file.write_text(json.dumps({**config, "prediction_type": "v_prediction"}))
    v_prior, _ = load_prior(f"diffusers:{folder}", "latent")
    eps_prior, _ = load_prior(f"diffusers:{pipelines / 'sd'}", "latent")
    noisy = torch.randn(2, 4, 8, 8, generator=torch.Generator().manual_seed(0))
    t = torch.tensor([100, 700])
    text = eps_prior.encode_prompts(["a cube"] * 2, [""] * 2).cond
    with torch.no_grad():
        v = eps_prior.predict_noise(noisy, t, text)  # the raw output of the same U-Net
        eps = v_prior.predict_noise(noisy, t, text)
    abar = v_prior.schedule.alphas_cumprod[t].view(-1, 1, 1, 1)
    assert torch.allclose(eps, abar.sqrt() * v + (1 - abar).sqrt() * noisy, atol=1e-6)


def test_a_diffusers_unet_exports_to_onnx_and_predicts_the_same(m3d, pipelines, tmp_path):
    out = m3d(
        "prior",
        "export-onnx",
        "--prior",
        f"diffusers:{pipelines / 'sd'}",
        "-o",
        str(tmp_path / "onnx"),
    )
    assert out.returncode == 0, out.stderr.decode()
    assert sorted(p.name for p in (tmp_path / "onnx").iterdir()) == ["denoiser.onnx", "onnx.json"]
    torch_prior, _ = load_prior(f"diffusers:{pipelines / 'sd'}", "latent")
    onnx_prior, _ = load_prior(f"onnx:{tmp_path / 'onnx'}", "latent")
    assert type(onnx_prior.denoiser).__name__ == "OnnxDenoiser"
    noisy = torch.randn(3, 4, 8, 8, generator=torch.Generator().manual_seed(0))
    t = torch.tensor([5, 500, 995])
    text = torch_prior.encode_prompts(["a red cube", "a cube", ""], [""] * 3).cond
    with torch.no_grad():
        expected = torch_prior.predict_noise(noisy, t, text)
        got = onnx_prior.predict_noise(noisy, t, text)
    assert expected.abs().mean() > 1e-3
    assert torch.allclose(got, expected, atol=1e-4), float((got - expected).abs().max())


def test_prior_info_describes_a_pipeline(m3d, pipelines):
    out = m3d("prior", "info", "--prior", f"diffusers:{pipelines / 'sd'}")
    assert out.returncode == 0, out.stderr.decode()
    info = json.loads(out.stdout)
    assert (info["kind"], info["space"], info["resolution"]) == ("diffusers", "latent", 16)
    assert info["vocabulary"] is None and info["parameters"] > 0


def _payload(marker) -> bytes:
    """A pickle whose unpickling creates the file `marker`."""
    import pickle

    class Payload:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    return pickle.dumps(Payload())


def test_the_payload_creates_its_marker_when_unpickled(tmp_path):
    import pickle

    pickle.loads(_payload(tmp_path / "marker")).close()
    assert (tmp_path / "marker").exists()


@pytest.mark.parametrize(
    "planted",
    [
        "unet/diffusion_pytorch_model.bin",
        "tokenizer/pytorch_model.bin",
        "scheduler/x.pt",
        "text_encoder/model.pth",
        "v1-5-pruned.ckpt",
        "safety_checker/deep/state.PKL",
    ],
)
def test_a_pickle_anywhere_in_the_folder_is_refused_before_loading(pipelines, tmp_path, planted):
    folder, marker = _copy(pipelines, tmp_path), tmp_path / "unpickled"
    (folder / planted).parent.mkdir(parents=True, exist_ok=True)
    (folder / planted).write_bytes(_payload(marker))
    if planted.startswith("tokenizer/"):  # the index makes the tokenizer slot a model
        index = json.loads((folder / "model_index.json").read_text())
        index["tokenizer"] = ["transformers", "CLIPTextModel"]
        (folder / "model_index.json").write_text(json.dumps(index))
    with pytest.raises(InputError, match="a pickle file in a diffusers folder") as error:
        load_prior(f"diffusers:{folder}", "latent")
    message = str(error.value)
    assert str(folder / planted) in message and "convert it to safetensors" in message
    assert "\n" not in message and not marker.exists()


def test_a_pickle_in_a_symlinked_component_folder_is_refused(pipelines, tmp_path):
    folder, outside = _copy(pipelines, tmp_path), tmp_path / "elsewhere"
    shutil.move(folder / "unet", outside)
    (outside / "diffusion_pytorch_model.bin").write_bytes(_payload(tmp_path / "unpickled"))
    (folder / "unet").symlink_to(outside, target_is_directory=True)
    with pytest.raises(InputError, match="diffusion_pytorch_model.bin: a pickle file"):
        load_prior(f"diffusers:{folder}", "latent")
    assert not (tmp_path / "unpickled").exists()


def test_symlinks_out_of_the_folder_are_not_followed_elsewhere(pipelines, tmp_path):
    folder, outside = _copy(pipelines, tmp_path), tmp_path / "elsewhere"
    outside.mkdir()
    (outside / "model.bin").write_bytes(_payload(tmp_path / "unpickled"))
    (folder / "extras").symlink_to(outside, target_is_directory=True)
    prior, _ = load_prior(f"diffusers:{folder}", "latent")  # m3d opens nothing in extras/
    assert prior.space == "latent" and not (tmp_path / "unpickled").exists()


@pytest.mark.parametrize(
    ("component", "entry"),
    [
        ("tokenizer", ["transformers", "CLIPTextModel"]),
        ("tokenizer", ["diffusers", "CLIPTokenizer"]),
        ("scheduler", ["diffusers", "UNet2DConditionModel"]),
        ("unet", ["diffusers", "AutoencoderKL"]),
        ("text_encoder", ["transformers", "AutoModel"]),
        ("vae", "AutoencoderKL"),
    ],
)
def test_a_component_of_an_unknown_class_is_refused(pipelines, tmp_path, component, entry):
    folder = _copy(pipelines, tmp_path)
    index = json.loads((folder / "model_index.json").read_text())
    (folder / "model_index.json").write_text(json.dumps({**index, component: entry}))
    with pytest.raises(InputError, match=f"the {component} component is .*; m3d loads it only as"):
        load_prior(f"diffusers:{folder}", "latent")


def test_garbage_safetensors_are_refused_with_their_name(pipelines, tmp_path):
    for component in ("unet", "vae", "text_encoder"):
        folder = _copy(pipelines, tmp_path, tag=f"-{component}")
        weights = next((folder / component).glob("*.safetensors"))
        weights.write_bytes(b"not a safetensors file")
        with pytest.raises(InputError, match="not a readable safetensors file") as error:
            load_prior(f"diffusers:{folder}", "latent")
        assert str(weights) in str(error.value)


def test_garbage_safetensors_exit_2_from_the_command_line(m3d, pipelines, tmp_path):
    folder = _copy(pipelines, tmp_path)
    (folder / "unet" / "diffusion_pytorch_model.safetensors").write_bytes(b"\xff" * 64)
    out = m3d("prior", "info", "--prior", f"diffusers:{folder}")
    stderr = out.stderr.decode()
    assert out.returncode == 2 and "diffusion_pytorch_model.safetensors" in stderr
    assert "Traceback" not in stderr

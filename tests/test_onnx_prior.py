"""The ONNX Runtime backend: `m3d prior export-onnx` and `--prior onnx:DIR`."""

import json
import re

import pytest
import torch

from m3d.errors import InputError
from m3d.priors.load import load_prior
from m3d.priors.schedule import TimestepRange
from m3d.priors.sds import SDSConfig, sds


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """The shipped pixel and latent priors exported by the real command."""
    from helpers import M3D, run

    folder = tmp_path_factory.mktemp("onnx")
    for space in ("pixel", "latent"):
        out = run(
            [
                str(M3D),
                "prior",
                "export-onnx",
                "--prior",
                f"builtin:{space}",
                "-o",
                str(folder / space),
            ]
        )
        assert out.returncode == 0, out.stderr.decode()
    return folder


@pytest.mark.parametrize("space", ["pixel", "latent"])
def test_onnx_denoiser_equals_torch(exported, space):
    torch_prior, _ = load_prior(f"builtin:{space}", space)
    onnx_prior, _ = load_prior(f"onnx:{exported / space}", space)
    assert type(onnx_prior.denoiser).__name__ == "OnnxDenoiser"
    assert "CPUExecutionProvider" in onnx_prior.denoiser.providers
    shape = getattr(torch_prior, "latent_shape", (3, 32, 32))
    g = torch.Generator().manual_seed(0)
    noisy = torch.randn(3, *shape, generator=g)
    t = torch.tensor([10, 400, 990])
    text = torch_prior.encode_prompts(["a red cube", "a blue sphere", ""], [""] * 3).cond
    with torch.no_grad():
        expected = torch_prior.predict_noise(noisy, t, text)
        got = onnx_prior.predict_noise(noisy, t, text)
    assert expected.abs().mean() > 0.1, "a real prediction"
    assert torch.allclose(got, expected, atol=1e-4), float((got - expected).abs().max())


def test_onnx_prior_gives_the_same_sds_gradient(exported):
    torch_prior, _ = load_prior("builtin:latent", "latent")
    onnx_prior, _ = load_prior(f"onnx:{exported / 'latent'}", "latent")
    gradients = []
    for prior in (torch_prior, onnx_prior):
        image = torch.rand(1, 3, 128, 128, generator=torch.Generator().manual_seed(1))
        image.requires_grad_(True)
        out = sds(
            prior,
            image,
            ["a red cube, front view"],
            SDSConfig(100.0, TimestepRange(), "uniform"),
            torch.Generator().manual_seed(2),
        )
        out.loss.backward()
        gradients.append(image.grad)
    assert gradients[0].abs().sum() > 0
    # Guidance 100 multiplies the two backends' float rounding (1e-6) by a hundred.
    difference = (gradients[0] - gradients[1]).abs().max()
    assert difference <= 1e-3 * gradients[0].abs().max(), float(difference)


def test_coarse_runs_with_an_onnx_prior(m3d, exported, tmp_path):
    out = m3d(
        "coarse",
        "a red cube",
        "--prior",
        f"onnx:{exported / 'pixel'}",
        "--iters",
        "2",
        "--batch",
        "1",
        "--resolution",
        "16",
        "-o",
        str(tmp_path / "c.m3d"),
    )
    assert out.returncode == 0, out.stderr.decode()
    info = json.loads(m3d("info", str(tmp_path / "c.m3d")).stdout)
    assert info["manifest"]["prior"]["id"] == f"onnx:{exported / 'pixel'}"
    assert info["manifest"]["prior"]["sha256"]


def test_onnx_folder_errors(exported, tmp_path):
    with pytest.raises(InputError, match="no such folder; write one with `m3d prior export-onnx"):
        load_prior(f"onnx:{tmp_path / 'nowhere'}", "pixel")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="missing denoiser.onnx, prior.m3d, onnx.json"):
        load_prior(f"onnx:{tmp_path / 'empty'}", "pixel")
    broken = tmp_path / "broken"
    broken.mkdir()
    for name in ("denoiser.onnx", "prior.m3d"):
        (broken / name).write_bytes((exported / "pixel" / name).read_bytes())
    (broken / "onnx.json").write_text('{"format": "something-else"}')
    with pytest.raises(InputError, match="not a version-1 m3d-onnx-prior manifest"):
        load_prior(f"onnx:{broken}", "pixel")


def test_export_onnx_refuses_an_existing_folder(m3d, exported):
    out = m3d("prior", "export-onnx", "-o", str(exported / "pixel"))
    assert out.returncode == 2 and "already exists; pass --overwrite" in out.stderr.decode()


def test_read_onnx_folder_refuses_a_bad_manifest(tmp_path):
    from m3d.formats.onnx_folder import FILES, read_onnx_folder

    for name in FILES:
        (tmp_path / name).write_bytes(b"")
    (tmp_path / "onnx.json").write_text("{not json")
    with pytest.raises(InputError, match="onnx.json: not valid JSON"):
        read_onnx_folder(str(tmp_path))
    (tmp_path / "onnx.json").write_text('{"format": "m3d-onnx-prior", "version": 2}')
    with pytest.raises(InputError, match="not a version-1 m3d-onnx-prior manifest; export it"):
        read_onnx_folder(str(tmp_path))


def test_write_folder_is_all_or_nothing(tmp_path):
    from m3d.formats.onnx_folder import manifest_bytes, read_onnx_folder, write_folder

    target = tmp_path / "onnx"
    files = {"denoiser.onnx": b"net", "onnx.json": manifest_bytes("diffusers:/sd", "latent")}
    write_folder(target, files, overwrite=False)
    found = read_onnx_folder(str(target))
    assert (found.pipeline, found.space, found.prior_file) == ("/sd", "latent", None)
    assert found.denoiser.read_bytes() == b"net"
    with pytest.raises(InputError, match="already exists; pass --overwrite to replace its files"):
        write_folder(target, files, overwrite=False)
    write_folder(target, {**files, "denoiser.onnx": b"new"}, overwrite=True)
    assert (target / "denoiser.onnx").read_bytes() == b"new"
    with pytest.raises(TypeError):  # the second file fails to write
        write_folder(
            tmp_path / "failed", {"denoiser.onnx": b"net", "onnx.json": None}, overwrite=False
        )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["onnx"], "no partial folder left"


def _copy_folder(exported, target):
    target.mkdir()
    for name in ("denoiser.onnx", "prior.m3d", "onnx.json"):
        (target / name).write_bytes((exported / "pixel" / name).read_bytes())
    return target


@pytest.mark.parametrize("damage", ["garbage", "truncated", "empty"])
def test_a_damaged_denoiser_is_an_input_error_naming_it(m3d, exported, tmp_path, damage):
    folder = _copy_folder(exported, tmp_path / "damaged")
    model = (folder / "denoiser.onnx").read_bytes()
    cut = {"garbage": b"\x08\xff" * 64, "truncated": model[: len(model) // 2], "empty": b""}
    (folder / "denoiser.onnx").write_bytes(cut[damage])
    message = f"{folder / 'denoiser.onnx'}: not a valid ONNX model ("
    with pytest.raises(InputError, match="write the folder again with `m3d prior export-onnx`"):
        load_prior(f"onnx:{folder}", "pixel")
    out = m3d(
        "coarse",
        "a red cube",
        "--prior",
        f"onnx:{folder}",
        "--iters",
        "1",
        "--batch",
        "1",
        "--resolution",
        "16",
        "-o",
        str(tmp_path / "c.m3d"),
    )
    lines = out.stderr.decode().splitlines()
    assert out.returncode == 2 and len(lines) == 1 and message in lines[0], lines
    assert "internal error" not in lines[0] and not (tmp_path / "c.m3d").exists()


def _model_with_external_data(initializer: str | None, constant: str | None = None) -> bytes:
    """y = x + w (+ a constant in an If's branch), with `w` / the constant stored as external
    data at the given locations (None: inline)."""
    import numpy as np
    from onnx import TensorProto, helper, numpy_helper
    from onnx.external_data_helper import set_external_data

    def tensor(name, location):
        made = numpy_helper.from_array(np.ones(4, np.float32), name)
        if location is not None:
            set_external_data(made, location, offset=0, length=16)
            made.ClearField("raw_data")
        return made

    value = helper.make_tensor_value_info
    branch = helper.make_graph(
        [helper.make_node("Constant", [], ["c"], value=tensor("c", constant))],
        "branch",
        [],
        [value("c", TensorProto.FLOAT, [4])],
    )
    graph = helper.make_graph(
        [
            helper.make_node("Add", ["x", "w"], ["s"]),
            helper.make_node(
                "Constant",
                [],
                ["flag"],
                value=helper.make_tensor("flag", TensorProto.BOOL, [], [True]),
            ),
            helper.make_node("If", ["flag"], ["y"], then_branch=branch, else_branch=branch),
        ],
        "external",
        [value("x", TensorProto.FLOAT, [4])],
        [value("y", TensorProto.FLOAT, [4])],
        initializer=[tensor("w", initializer)],
    )
    return helper.make_model(graph).SerializeToString()


@pytest.mark.parametrize(
    ("initializer", "constant", "location"),
    [
        ("../outside.bin", None, "'../outside.bin'"),
        ("/etc/outside.bin", None, "'/etc/outside.bin'"),
        ("inside.bin", "sub/../../outside.bin", "'sub/../../outside.bin'"),
        ("link.bin", None, "'link.bin'"),
    ],
)
def test_external_data_outside_the_folder_is_refused_before_loading(
    exported, tmp_path, monkeypatch, initializer, constant, location
):
    import onnxruntime

    from m3d.formats.onnx_folder import check_denoiser

    folder = _copy_folder(exported, tmp_path / "external")
    (folder / "denoiser.onnx").write_bytes(_model_with_external_data(initializer, constant))
    (folder / "inside.bin").write_bytes(bytes(16))
    (tmp_path / "outside.bin").write_bytes(bytes(16))
    (folder / "link.bin").symlink_to(tmp_path / "outside.bin")

    def opened(*args, **kwargs):
        raise AssertionError("onnxruntime opened the model")

    monkeypatch.setattr(onnxruntime, "InferenceSession", opened)
    message = re.escape(f"{folder / 'denoiser.onnx'}: tensor '") + "[wc]"
    message += re.escape(f"' refers to external data {location} outside its folder")
    with pytest.raises(InputError, match=message):
        load_prior(f"onnx:{folder}", "pixel")
    with pytest.raises(InputError, match="outside its folder; write the folder again"):
        check_denoiser(folder / "denoiser.onnx")


def test_external_data_inside_the_folder_passes_the_check(tmp_path):
    from m3d.formats.onnx_folder import check_denoiser

    (tmp_path / "denoiser.onnx").write_bytes(_model_with_external_data("inside.bin", "w.bin"))
    check_denoiser(tmp_path / "denoiser.onnx")  # nothing outside: ONNX Runtime may open it

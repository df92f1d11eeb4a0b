"""Bad input is one line and exit code 2, whatever it is: JSON nested without end, inputs that
never end, mesh files whose faces or vertices are wrong, images whose header claims more pixels
than memory holds, pipeline folders that are no pipeline, numbers that are not finite or are
too large. Each case checks the exit code, the exact line and that nothing is left behind."""

import json
import os
import resource
import struct
import subprocess
import zlib

import numpy as np
import pytest
from builders import sphere_dmtet_checkpoint, sphere_field_checkpoint, tiny_checkpoint
from helpers import M3D, invoke, run
from safetensors.torch import save

from m3d.formats.checkpoint import checkpoint_to_bytes
from m3d.formats.gltf import Material, Primitive, asset_tree, glb
from m3d.formats.manifest import manifest_to_json

DEEP = 100_000  # levels of nesting, far beyond any parser's recursion limit


def error_line(result, code: int = 2) -> str:
    """The one line of stderr of a command that exited with `code`."""
    text = result.stderr.decode()
    assert result.returncode == code, text
    assert "Traceback" not in text and text.count("\n") == 1, text
    return text.strip()


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    folder = tmp_path_factory.mktemp("inputs")
    (folder / "f.m3d").write_bytes(checkpoint_to_bytes(sphere_field_checkpoint()))
    (folder / "d.m3d").write_bytes(checkpoint_to_bytes(sphere_dmtet_checkpoint(grid=6)))
    return folder


def with_manifest(manifest_text: str, kind: str = "field") -> bytes:
    """A checkpoint of `kind` whose manifest is `manifest_text`, verbatim."""
    tensors = dict(tiny_checkpoint(kind).tensors)
    return save(tensors, metadata={"m3d.manifest": manifest_text})


# 1. JSON nested without end


def test_a_header_nested_without_end_is_one_line():
    header = ('{"__metadata__":{},"x":' + "[" * DEEP + "]" * DEEP + "}").encode()
    header += b" " * (-len(header) % 8)
    result = invoke(["info"], input=struct.pack("<Q", len(header)) + header)
    assert error_line(result) == (
        "m3d info: error: <stdin>: damaged: its header nests JSON deeper than 64 levels"
    )


@pytest.mark.parametrize("depth", [DEEP, 500])
def test_a_manifest_nested_without_end_is_one_line(depth):
    """100,000 levels overflow the parser; 500 parse, and would overflow what walks them."""
    text = manifest_to_json(tiny_checkpoint("field").manifest)
    text = text[:-1] + ', "extra": ' + "[" * depth + "]" * depth + "}"
    result = invoke(["info"], input=with_manifest(text))
    assert error_line(result) == (
        "m3d info: error: <stdin>: damaged: its m3d manifest nests deeper than 64 levels"
    )


# 2. inputs without end: read no further than a checkpoint's header says


def _within_a_gibibyte():
    """Run the child in 1 GiB of address space: an unbounded read fails there at once."""
    resource.setrlimit(resource.RLIMIT_AS, (1 << 30, 1 << 30))


def test_info_of_dev_zero_reads_a_few_bytes_and_refuses():
    result = run([M3D, "info", "/dev/zero"], preexec_fn=_within_a_gibibyte)
    assert error_line(result) == (
        "m3d info: error: /dev/zero: not an m3d checkpoint (m3d checkpoints are safetensors "
        "files with a manifest)"
    )


def test_info_of_random_bytes_on_stdin_refuses():
    with open("/dev/urandom", "rb") as endless:
        command = [M3D, "info"]
        result = subprocess.run(
            command, stdin=endless, capture_output=True, timeout=60, preexec_fn=_within_a_gibibyte
        )
    assert error_line(result).startswith("m3d info: error: <stdin>: ")
    assert "not an m3d checkpoint" in result.stderr.decode()


def test_a_checkpoint_followed_by_an_endless_stream_is_refused(inputs):
    """`cat f.m3d /dev/zero | m3d info`: the checkpoint, then more than a tail is read."""
    command = f"cat {inputs / 'f.m3d'} /dev/zero | {M3D} info"
    result = subprocess.run(
        command, shell=True, capture_output=True, timeout=60, preexec_fn=_within_a_gibibyte
    )
    assert error_line(result) == (
        "m3d info: error: <stdin>: damaged: more than 1048576 unexpected bytes follow the tensor "
        "data (were two files concatenated?)"
    )


def test_a_short_tail_is_counted_and_a_long_one_in_a_file_too(inputs, tmp_path):
    data = (inputs / "f.m3d").read_bytes()
    result = invoke(["info"], input=data + b"\0" * 100)
    assert error_line(result) == (
        "m3d info: error: <stdin>: damaged: 100 unexpected bytes follow the tensor data (were "
        "two files concatenated?)"
    )
    twice = tmp_path / "twice.m3d"
    twice.write_bytes(data + data)  # more than the tail read, counted from the file's size
    assert error_line(invoke(["info", str(twice)])) == (
        f"m3d info: error: {twice}: damaged: {len(data)} unexpected bytes follow the tensor data "
        "(were two files concatenated?)"
    )


# 3. mesh files: every face names a vertex, every vertex is finite


def glb_file(path, positions, faces):
    primitive = Primitive(np.asarray(positions, np.float32), np.asarray(faces))
    tree, data = asset_tree(primitive, Material(0.0, 1.0), "x", {}, "test")
    path.write_bytes(glb(tree, data))
    return path


TETRAHEDRON = [[0, 0, 0], [0.5, 0, 0], [0, 0.5, 0], [0, 0, 0.5]]
TETRAHEDRON_FACES = [[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]


def obj_file(path, x: str):
    lines = [f"v {x} 0 0", "v 0 0.5 0", "v 0 0 0.5", "v 0.5 0.5 0.5"]
    path.write_text("\n".join(lines + ["f 1 2 3", "f 1 2 4", "f 1 3 4", "f 2 3 4"]) + "\n")
    return path


@pytest.fixture
def bad_meshes(tmp_path):
    nan = [list(p) for p in TETRAHEDRON]
    nan[3][0] = float("nan")
    return {
        "index": glb_file(tmp_path / "index.glb", TETRAHEDRON, TETRAHEDRON_FACES[:3] + [[1, 2, 9]]),
        "nan-glb": glb_file(tmp_path / "nan.glb", nan, TETRAHEDRON_FACES),
        "nan-obj": obj_file(tmp_path / "nan.obj", "nan"),
        "inf-obj": obj_file(tmp_path / "inf.obj", "inf"),
        "huge-obj": obj_file(tmp_path / "huge.obj", "1e39"),  # finite, but not in float32
    }


EXPECTED = {
    "index": "a face names vertex 9, but the mesh has 4 vertices (numbered from 0); the file is "
    "damaged",
    **{
        name: "1 of its 4 vertices has NaN or infinite coordinates; m3d reads only meshes with "
        "finite vertices"
        for name in ("nan-glb", "nan-obj", "inf-obj", "huge-obj")
    },
}


@pytest.mark.parametrize("case", list(EXPECTED))
def test_a_damaged_mesh_is_refused_by_render_and_eval(bad_meshes, tmp_path, case):
    path = bad_meshes[case]
    good = glb_file(tmp_path / "good.glb", TETRAHEDRON, TETRAHEDRON_FACES)
    image = tmp_path / "out.png"
    runs = {
        "render": invoke(["render", str(path), "-o", str(image), "--views", "1", "--size", "16"]),
        "eval": invoke(["eval", str(path), "--prompt", "a red cube", "--samples", "100"]),
        "eval --against": invoke(["eval", str(good), "--against", str(path)]),
    }
    for command, result in runs.items():
        name = command.split()[0]
        assert error_line(result) == f"m3d {name}: error: {path}: {EXPECTED[case]}", command
        assert result.stdout == b""
    assert not image.exists()


def test_a_good_tetrahedron_is_scored_and_rendered(tmp_path):
    """The refusals above are of the damage, not of the shape."""
    good = glb_file(tmp_path / "good.glb", TETRAHEDRON, TETRAHEDRON_FACES)
    result = invoke(["eval", str(good), "--against", str(good)])
    assert result.returncode == 0, result.stderr.decode()
    assert json.loads(result.stdout)["iou_against"] == pytest.approx(1.0)
    image = tmp_path / "good.png"
    result = invoke(["render", str(good), "-o", str(image), "--views", "1", "--size", "16"])
    assert result.returncode == 0 and image.stat().st_size > 0, result.stderr.decode()


# 4. images: a header's pixel count bounded before decoding; decoder messages in our line


def png_bytes(width: int, height: int, padding: int = 0) -> bytes:
    """A PNG whose header says `width` x `height` RGBA, holding a few bytes of pixels, and
    `padding` bytes of text (a file large enough for its reader to believe its header)."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        crc = zlib.crc32(kind + data) & 0xFFFFFFFF
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", crc)

    header = struct.pack(">IIBBBBB", width, height, 8, 6, 0, 0, 0)
    text = chunk(b"tEXt", b"pad\x00" + b"x" * padding) if padding else b""
    pixels = chunk(b"IDAT", zlib.compress(b"\x00" * 64))
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + text + pixels + chunk(b"IEND", b"")


def personalize(*images, out):
    words = ["--token", "[V]", "--class-word", "mug", "-o", str(out)]
    return invoke(["personalize", *map(str, images), *words])


def test_a_png_claiming_20000_squared_pixels_is_refused_before_decoding(tmp_path):
    huge = tmp_path / "huge.png"
    huge.write_bytes(png_bytes(20000, 20000, padding=400_000))
    out = tmp_path / "p.prior"
    assert error_line(personalize(huge, out=out)) == (
        f"m3d personalize: error: {huge}: 20000x20000 pixels (400 megapixels) is more than m3d "
        "decodes (50 megapixels); scale the picture down"
    )
    assert sorted(os.listdir(tmp_path)) == ["huge.png"]


def test_a_corrupt_png_is_one_line_with_the_decoders_reason(tmp_path):
    """libpng prints its own line on file descriptor 2: a real process shows it if let through."""
    from m3d.formats.images import encode_image

    good = encode_image(np.random.default_rng(0).random((32, 32, 3)))
    cut = tmp_path / "cut.png"
    cut.write_bytes(good[: len(good) // 2])
    words = ["--token", "[V]", "--class-word", "mug", "-o", str(tmp_path / "p.prior")]
    assert error_line(run([M3D, "personalize", str(cut), *words])) == (
        f"m3d personalize: error: {cut}: damaged image (its pixels cannot be read: PNG read "
        "error: IDAT: Read error: hit end of file in png reader)"
    )
    bad_header = tmp_path / "header.png"
    bad_header.write_bytes(good[:12] + b"\x00" * 8 + good[20:])
    line = error_line(personalize(bad_header, out=tmp_path / "p.prior"))
    prefix = f"m3d personalize: error: {bad_header}: not an image OpenImageIO can read ("
    assert line.startswith(prefix), line
    assert line.endswith("); give PNG, JPEG, TIFF or EXR")
    assert sorted(os.listdir(tmp_path)) == ["cut.png", "header.png"]


# 5. priors: folders bounded to what a pipeline holds; files whose parts do not fit refused


@pytest.fixture(scope="module")
def pipelines(tmp_path_factory):
    from builders import tiny_pipelines

    return tiny_pipelines(tmp_path_factory.mktemp("pipelines"))


@pytest.fixture(autouse=True)
def prompt_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("M3D_CACHE", str(tmp_path / "cache"))


NO_PRIOR = {
    "diffusers:/": "--prior diffusers:/: / is not a diffusers pipeline folder (no "
    "model_index.json)",
    "/": "--prior /: is a folder, not a prior file (a pipeline folder is diffusers:PATH, an "
    "exported ONNX prior onnx:DIR)",
    "onnx:/": "--prior onnx:/: not an m3d ONNX prior folder (no denoiser.onnx); write one with "
    "`m3d prior export-onnx -o DIR`",
}


@pytest.mark.parametrize("value", list(NO_PRIOR))
def test_a_folder_that_is_no_prior_is_refused_without_walking_it(value):
    from m3d.errors import InputError
    from m3d.priors.load import prior_ref

    with pytest.raises(InputError) as refused:
        prior_ref(value, "latent")
    assert str(refused.value) == NO_PRIOR[value]


def test_a_job_file_naming_the_root_as_a_pipeline_is_refused_at_once(tmp_path):
    jobs = tmp_path / "jobs.toml"
    jobs.write_text('[[job]]\nprompt = "a red cube"\nprior = "diffusers:/"\n')
    result = run([M3D, "batch", str(jobs), "-o", str(tmp_path / "out")])
    assert error_line(result).endswith(
        "--prior diffusers:/: / is not a diffusers pipeline folder (no model_index.json)"
    )
    assert sorted(os.listdir(tmp_path)) == ["jobs.toml"]


def test_a_pipeline_is_identified_by_its_components_files(pipelines, tmp_path):
    import shutil

    from m3d.priors.load import prior_ref

    folder = tmp_path / "sd"
    shutil.copytree(pipelines / "sd", folder)
    first = prior_ref(f"diffusers:{folder}", "latent").sha256
    (folder / "notes").mkdir()  # not a component: not looked at
    (folder / "notes" / "big.txt").write_text("x" * 1000)
    assert prior_ref(f"diffusers:{folder}", "latent").sha256 == first
    with open(folder / "unet" / "config.json", "a") as config:
        config.write(" ")
    assert prior_ref(f"diffusers:{folder}", "latent").sha256 not in (first, None)


def test_a_tokenizer_without_model_max_length_is_refused(pipelines, tmp_path):
    import shutil

    from m3d.errors import InputError
    from m3d.priors.load import load_prior

    folder = tmp_path / "sd"
    shutil.copytree(pipelines / "sd", folder)
    config_file = folder / "tokenizer" / "tokenizer_config.json"
    config = json.loads(config_file.read_text())
    del config["model_max_length"]
    config_file.write_text(json.dumps(config))
    with pytest.raises(InputError) as refused:
        load_prior(f"diffusers:{folder}", "latent")
    assert str(refused.value) == (
        f"{folder / 'tokenizer'}: its tokenizer sets no model_max_length (the text encoder takes "
        '24 tokens); set "model_max_length": 24 in its tokenizer_config.json'
    )


@pytest.fixture(scope="module")
def lora_prior(pipelines, tmp_path_factory):
    """A personalized Stable Diffusion prior (LoRA adapters of rank 4), trained one step."""
    from m3d.formats.images import write_image

    folder = tmp_path_factory.mktemp("lora")
    images = []
    for i, colour in enumerate(((0.1, 0.5, 0.5), (0.2, 0.6, 0.4))):
        images.append(folder / f"view-{i}.png")
        write_image(images[-1], np.broadcast_to(np.float32(colour), (16, 16, 3)).copy())
    out = folder / "sd.prior"
    args = ["--token", "[V]", "--class-word", "cube", "--prior", f"diffusers:{pipelines / 'sd'}"]
    few = ["--latent-iters", "1", "--class-images", "0"]
    result = invoke(["personalize", *map(str, images), *args, *few, "-o", str(out)])
    assert result.returncode == 0, result.stderr.decode()
    return out


def test_a_lora_prior_whose_rank_does_not_fit_its_tensors_is_one_line(lora_prior, inputs, tmp_path):
    from dataclasses import replace

    from m3d.formats.checkpoint import read_checkpoint_file

    checkpoint = read_checkpoint_file(lora_prior, ("prior",))
    record = checkpoint.manifest.lineage[-1]
    parts = record.config["parts"]
    config = {**record.config, "parts": {**parts, "latent": {**parts["latent"], "rank": 8}}}
    lineage = (*checkpoint.manifest.lineage[:-1], replace(record, config=config))
    manifest = replace(checkpoint.manifest, lineage=lineage)
    damaged = tmp_path / "rank.prior"
    damaged.write_bytes(checkpoint_to_bytes(replace(checkpoint, manifest=manifest)))
    out = tmp_path / "out.m3d"
    result = invoke(["refine", str(inputs / "d.m3d"), "--prior", str(damaged), "-o", str(out)])
    line = error_line(result)
    assert line.startswith(f"m3d refine: error: {damaged}: damaged: adapter 'lora."), line
    assert line.endswith("which does not fit its LoRA part's rank 8")
    assert sorted(os.listdir(tmp_path)) == ["rank.prior"]


# 6. numbers: every float option finite, every count bounded, a recorded seed a 64-bit integer


@pytest.mark.parametrize(
    ("args", "option", "value"),
    [
        (["render", "{d}", "-o", "{out}.gif", "--views", "2", "--size", "16"], "--fps", "nan"),
        (
            ["render", "{d}", "-o", "{out}.png", "--views", "2", "--size", "16"],
            "--elevation",
            "nan",
        ),
        (["render", "{d}", "-o", "{out}.png"], "--elevation", "-inf"),
        (["coarse", "a red cube", "-o", "{out}.m3d"], "--guidance-scale", "inf"),
        (["refine", "{d}", "-o", "{out}.m3d"], "--pixel-weight", "nan"),
        (["prior", "sample", "a red cube", "-o", "{out}.png"], "--guidance-scale", "nan"),
    ],
)
def test_a_float_option_that_is_not_finite_is_refused(inputs, tmp_path, args, option, value):
    line = [a.format(d=inputs / "d.m3d", out=tmp_path / "out") for a in args]
    result = invoke([*line, option, value])
    command = " ".join(args[:2]) if args[0] == "prior" else args[0]
    assert error_line(result) == (
        f"m3d {command}: error: Invalid value for '{option}': '{value}' is not a finite number. "
        f"(see 'm3d {command} --help')"
    )
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize(
    ("args", "option"),
    [
        (["coarse", "a red cube"], "--iters"),
        (["refine", "{d}"], "--iters"),
        (["coarse", "a red cube"], "--save-every"),
        (["edit", "{f}", "--prompt", "a blue sphere"], "--iters"),
    ],
)
def test_a_count_beyond_a_million_is_refused(inputs, tmp_path, args, option):
    named = {"d": inputs / "d.m3d", "f": inputs / "f.m3d"}
    line = [a.format(**named) for a in args] + ["-o", str(tmp_path / "out.m3d")]
    result = invoke([*line, option, "99999999999999999999"])
    assert error_line(result) == (
        f"m3d {args[0]}: error: Invalid value for '{option}': 99999999999999999999 is not in the "
        f"range 1<=x<=1000000. (see 'm3d {args[0]} --help')"
    )
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (
            {"seed": 2**64},
            "manifest key 'seed' is 18446744073709551616, outside "
            "-9223372036854775808 to 9223372036854775807",
        ),
        (
            {"seed": -(2**63) - 1},
            "manifest key 'seed' is -9223372036854775809, outside "
            "-9223372036854775808 to 9223372036854775807",
        ),
        (
            {"lineage.iterations": -1},
            "manifest key 'lineage[0].iterations' is -1, outside 0 to 9223372036854775807",
        ),
    ],
)
def test_a_recorded_number_out_of_range_is_refused(tmp_path, change, message):
    data = json.loads(manifest_to_json(tiny_checkpoint("field").manifest))
    ((key, value),) = change.items()
    if key == "seed":
        data["seed"] = value
    else:
        data["lineage"][0]["iterations"] = value
    path = tmp_path / "x.m3d"
    path.write_bytes(with_manifest(json.dumps(data)))
    assert error_line(invoke(["info", str(path)])) == f"m3d info: error: {path}: damaged: {message}"


def test_a_manifest_number_too_large_for_a_float_is_refused(tmp_path):
    text = manifest_to_json(tiny_checkpoint("field").manifest)
    text = text.replace('"seconds": 0.5', '"seconds": 1e400')
    assert "1e400" in text
    result = invoke(["info"], input=with_manifest(text))
    assert error_line(result) == (
        "m3d info: error: <stdin>: damaged: its m3d manifest is not valid JSON"
    )


# 7. what `m3d info` calls valid, the stages load: the lineage a kind needs, its tensors' sizes


def test_the_sizes_info_checks_are_those_of_the_modules():
    """m3d.fields.sizes works the sizes out without torch; the loaders build the modules."""
    import torch

    from m3d.fields.field import Background, Material
    from m3d.fields.sizes import field_sizes, mesh_sizes
    from m3d.fields.state import build_field, hash_config, parameters
    from m3d.formats.configs import config_from_dict
    from m3d.geometry.dmtet import DMTet
    from m3d.stages.config import PRESETS, CoarseConfig

    tiny = config_from_dict(CoarseConfig, tiny_checkpoint().manifest.lineage[0].config, "tiny")
    for coarse in (tiny, PRESETS["cpu"].coarse, PRESETS["paper"].coarse):
        with torch.device("meta"):
            geometry, background, occupancy = build_field(coarse)
            material = Material(hash_config(coarse), coarse.mlp_hidden, coarse.bound_radius)
            environment = Background(coarse.background_hidden)
        built = {k: p.numel() for k, p in parameters(geometry, background).items()}
        assert field_sizes(coarse) == built | {"occupancy.density": occupancy.density.numel()}
        named = {f"material.albedo.{k}": p for k, p in material.albedo.named_parameters()}
        named |= {f"background.{k}": p for k, p in environment.named_parameters()}
        dmtet = DMTet(6, torch.zeros(3), torch.ones(3))
        built = {k: p.numel() for k, p in named.items()} | {
            "sdf": dmtet.sdf.numel(),
            "deformation": dmtet.deformation.numel(),
            "material.encoding": material.encoding.table.numel(),
        }
        assert mesh_sizes(coarse, 6) == built


def test_tiny_checkpoints_load_in_the_stages():
    from m3d.fields.state import load_field
    from m3d.stages.config import CoarseConfig
    from m3d.stages.lineage import stage_config
    from m3d.stages.surfaces import dmtet_model

    field = tiny_checkpoint("field")
    load_field(stage_config(field.manifest, "coarse", CoarseConfig, "f"), field.tensors, "f")
    dmtet = tiny_checkpoint("dmtet")
    dmtet_model(dmtet, "d")


@pytest.mark.parametrize("kind", ["field", "dmtet"])
def test_a_checkpoint_without_the_records_of_its_kind_is_refused_by_info_too(kind, tmp_path):
    data = json.loads(manifest_to_json(tiny_checkpoint(kind).manifest))
    data["lineage"] = [
        r for r in data["lineage"] if r["stage"] != ("extract" if kind == "dmtet" else "coarse")
    ]
    path = tmp_path / "x.m3d"
    path.write_bytes(with_manifest(json.dumps(data), kind))
    missing = "extract" if kind == "dmtet" else "coarse"
    message = (
        f"{path}: a {kind} checkpoint whose lineage has no {missing} record (the configs that "
        "give its tensors' sizes); was it written by m3d?"
    )
    assert error_line(invoke(["info", str(path)])) == f"m3d info: error: {message}"
    command = ["extract", str(path)] if kind == "field" else ["export", str(path)]
    out = ["-o", str(tmp_path / ("out.m3d" if kind == "field" else "out.glb"))]
    assert error_line(invoke([*command, *out])) == f"m3d {command[0]}: error: {message}"


def test_a_checkpoint_whose_tensors_do_not_fit_its_lineage_is_refused_by_info_too(tmp_path):
    data = json.loads(manifest_to_json(tiny_checkpoint("field").manifest))
    data["lineage"][0]["config"]["mlp_hidden"] = 9  # a flipped bit: 8 -> 9
    path = tmp_path / "x.m3d"
    path.write_bytes(with_manifest(json.dumps(data)))
    message = (
        f"{path}: tensor 'geometry.density_albedo.hidden.bias' has 8 values but its coarse config "
        "asks for 9; the file is damaged"
    )
    assert error_line(invoke(["info", str(path)])) == f"m3d info: error: {message}"


def test_preview_naming_a_file_says_so(inputs, tmp_path):
    preview = tmp_path / "preview.png"
    preview.write_bytes(b"an image")
    out = tmp_path / "out.m3d"
    result = invoke(["refine", str(inputs / "d.m3d"), "--preview", str(preview), "-o", str(out)])
    assert error_line(result) == (
        f"m3d refine: error: --preview {preview}: is a file, not a folder; give the folder to "
        "write refine.png in"
    )
    assert sorted(os.listdir(tmp_path)) == ["preview.png"]

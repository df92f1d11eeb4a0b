"""Export and render: files that validate and reload, textures that match the field, commands."""

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from builders import sphere_field_checkpoint

from m3d.formats.checkpoint import checkpoint_to_bytes
from m3d.formats.mesh_export import EXPORTERS
from m3d.formats.meshes import read_mesh
from m3d.render.bake import fill_empty
from m3d.render.surface import texture_lookup
from m3d.stages.export import ExportConfig, export, textured

VALIDATOR = Path(__file__).parent / "gltf" / "validate.js"
RADIUS = 0.5 * (1 - float(torch.log(torch.expm1(torch.tensor(2.0)))) / 10)  # level 2


@pytest.fixture(scope="module")
def sphere_mesh():
    """A closed sphere mesh (numpy), 5,120 faces."""
    return _icosphere(4)


def _icosphere(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    from m3d.geometry.cleanup import clean

    sphere = trimesh.creation.icosphere(subdivisions, RADIUS)
    return clean(np.asarray(sphere.vertices), np.asarray(sphere.faces))


def _smooth_albedo(points: torch.Tensor) -> torch.Tensor:
    """Colours that vary across the surface (gradient at most 1.2 per world unit)."""
    x, y, z = points.unbind(-1)
    return torch.stack(
        [0.5 + 0.4 * torch.sin(3 * x), 0.5 + 0.4 * torch.cos(3 * y), 0.3 + 0 * z], -1
    )


def _validate(path: Path) -> dict:
    out = subprocess.run(["node", str(VALIDATOR), str(path)], capture_output=True, timeout=120)
    assert out.returncode == 0, out.stderr.decode()
    return json.loads(out.stdout)


def _write(files: dict[str, bytes], folder: Path) -> Path:
    for name, data in files.items():
        (folder / name).write_bytes(data)
    return folder / next(iter(files))


# --- the stage and the formats -----------------------------------------------------------------


@pytest.mark.parametrize("suffix", [".glb", ".gltf"])
def test_gltf_passes_the_khronos_validator_and_reloads_with_its_texture(
    sphere_dmtet, tmp_path, suffix
):
    mesh = export(sphere_dmtet, "d.m3d", ExportConfig(texture_size=256))
    path = _write(EXPORTERS[suffix](mesh, "sphere"), tmp_path)
    report = _validate(path)
    assert report["issues"]["numErrors"] == 0 and report["issues"]["numWarnings"] == 0, report
    assert report["info"]["hasTextures"] and report["info"]["totalTriangleCount"] == len(mesh.faces)
    loaded = trimesh.load(path, force="mesh", process=False)
    assert len(loaded.vertices) == len(mesh.vertices) and len(loaded.faces) == len(mesh.faces)
    texture = loaded.visual.material.baseColorTexture
    assert texture.size == (256, 256)
    up = loaded.vertices[:, 1]  # glTF +Y is the world's +Z, grounded at 0
    assert np.allclose(up, mesh.vertices[:, 2] - mesh.vertices[:, 2].min(), atol=1e-6)


def _gltf_json(path: Path) -> dict:
    import struct

    data = path.read_bytes()
    size, kind = struct.unpack_from("<I4s", data, 12)
    assert kind == b"JSON"
    return json.loads(data[20 : 20 + size])


@pytest.mark.parametrize("colors", ["vertex", "none"])
def test_gltf_without_a_texture_has_a_white_non_metallic_material_and_linear_colours(
    sphere_dmtet, tmp_path, colors
):
    from m3d.formats.images import srgb_to_linear

    cfg = ExportConfig(vertex_colors=True) if colors == "vertex" else ExportConfig(texture=False)
    mesh = export(sphere_dmtet, "d.m3d", cfg)
    path = _write(EXPORTERS[".glb"](mesh, "sphere"), tmp_path)
    report = _validate(path)
    assert report["issues"]["numErrors"] == 0 and report["issues"]["numWarnings"] == 0, report
    tree = _gltf_json(path)
    (primitive,) = tree["meshes"][0]["primitives"]
    pbr = tree["materials"][primitive["material"]]["pbrMetallicRoughness"]
    assert pbr == {
        "baseColorFactor": [1.0, 1.0, 1.0, 1.0],
        "metallicFactor": 0.0,
        "roughnessFactor": 1.0,
    }
    if colors == "none":
        assert "COLOR_0" not in primitive["attributes"] and read_mesh(path).vertex_colors is None
        return
    (loaded,) = trimesh.load(path, process=False).geometry.values()
    stored = np.asarray(loaded.visual.vertex_attributes["color"])[:, :3] / 255.0
    assert np.abs(stored - srgb_to_linear(mesh.vertex_colors)).max() <= 0.5 / 255 + 1e-6
    red = torch.sigmoid(torch.tensor([2.0, -2.0, -2.0])).numpy()  # sRGB, as the field holds it
    assert not np.allclose(stored, red, atol=0.05)  # linear values are darker
    back = read_mesh(path).vertex_colors  # m3d eval reads sRGB back
    assert np.abs(back - mesh.vertex_colors).max() < 0.02 and np.abs(back - red).max() < 0.02


def test_a_textured_gltf_with_vertex_colours_too_is_read_by_its_texture(tmp_path):
    from PIL import Image
    from trimesh.visual import TextureVisuals
    from trimesh.visual.material import PBRMaterial

    box = trimesh.creation.box()
    red = Image.new("RGB", (4, 4), (255, 0, 0))
    visual = TextureVisuals(
        uv=np.full((len(box.vertices), 2), 0.5), material=PBRMaterial(baseColorTexture=red)
    )
    visual.vertex_attributes["color"] = np.full((len(box.vertices), 4), 255, np.uint8)
    path = tmp_path / "box.glb"
    trimesh.Trimesh(box.vertices, box.faces, visual=visual, process=False).export(path)
    assert "COLOR_0" in _gltf_json(path)["meshes"][0]["primitives"][0]["attributes"]
    colors = read_mesh(path).vertex_colors
    assert np.allclose(colors, [1.0, 0.0, 0.0], atol=1 / 255)


def test_obj_and_ply_reload(sphere_dmtet, tmp_path):
    mesh = export(sphere_dmtet, "d.m3d", ExportConfig(texture_size=128))
    obj = _write(EXPORTERS[".obj"](mesh, "sphere"), tmp_path)
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ["sphere.mtl", "sphere.obj", "sphere_obj_albedo.png"]
    data = read_mesh(obj)
    assert data.texture is not None and data.texture.shape == (128, 128, 3)
    assert len(data.faces) == len(mesh.faces)
    assert np.allclose(np.sort(data.vertices, 0), np.sort(mesh.vertices, 0), atol=1e-6)
    colours = export(sphere_dmtet, "d.m3d", ExportConfig(vertex_colors=True))
    ply = read_mesh(_write(EXPORTERS[".ply"](colours, "sphere"), tmp_path))
    assert len(ply.vertices) == len(colours.vertices) and len(ply.faces) == len(colours.faces)
    red = torch.sigmoid(torch.tensor([2.0, -2.0, -2.0])).numpy()
    assert np.abs(ply.vertex_colors - red).max() < 1 / 255 + 1e-6


def test_baked_texture_agrees_with_the_texture_field_after_a_round_trip(sphere_mesh, tmp_path):
    """Bound: bilinear interpolation errs by at most |grad c| times a texel, here about
    1.2 x sqrt(surface area / (used share x 512^2)) = 1.2 x 0.005, plus half a step of 8 bits
    (0.002); the mean error must stay below 0.01 (2.5 / 255), and a texture without the fill
    between charts would fail it at the chart borders."""
    mesh = textured(*sphere_mesh, _smooth_albedo, ExportConfig(texture_size=512))
    loaded = read_mesh(_write(EXPORTERS[".glb"](mesh, "s"), tmp_path))
    g = torch.manual_seed(0)
    faces = torch.from_numpy(loaded.faces)[
        torch.randint(0, len(loaded.faces), (5000,), generator=g)
    ]
    weights = torch.distributions.Dirichlet(torch.ones(3)).sample((5000,))
    points = (torch.from_numpy(loaded.vertices)[faces] * weights[..., None]).sum(1)
    uv = (torch.from_numpy(loaded.uv)[faces] * weights[..., None]).sum(1)
    baked = texture_lookup(torch.from_numpy(loaded.texture))(uv)
    error = (baked - _smooth_albedo(points)).abs()
    assert float(error.mean()) < 0.01, float(error.mean())
    assert float(_smooth_albedo(points)[:, :2].std(0).min()) > 0.05, "the colours do vary"


def test_faces_are_honoured_within_five_percent_and_the_surface_stays_closed(sphere_mesh):
    mesh = textured(*sphere_mesh, _smooth_albedo, ExportConfig(texture_size=64))
    fine = _icosphere(5)
    assert len(fine[1]) > 20000
    from m3d.geometry.cleanup import decimate

    for target in (1000, 4000):
        vertices, faces = decimate(*fine, target)
        assert abs(len(faces) - target) <= 0.05 * target, len(faces)
        assert trimesh.Trimesh(vertices, faces).is_watertight
    # The exported file is closed once its seam vertices (one per UV chart) are welded.
    welded = trimesh.Trimesh(mesh.vertices, mesh.faces)  # process=True merges by position
    assert welded.is_watertight and welded.volume > 0


def test_exported_dmtet_mesh_is_watertight_and_outward(sphere_dmtet, tmp_path):
    mesh = export(sphere_dmtet, "d.m3d", ExportConfig(texture_size=64, faces="3000"))
    loaded = trimesh.load(_write(EXPORTERS[".glb"](mesh, "s"), tmp_path), force="mesh")
    loaded.merge_vertices(merge_tex=True, merge_norm=True)
    assert loaded.is_watertight and loaded.volume > 0
    assert loaded.volume == pytest.approx(4 / 3 * np.pi * RADIUS**3, rel=0.05)


def test_fill_keeps_chart_colours_at_every_mip_level(sphere_mesh):
    red = torch.tensor([0.9, 0.1, 0.1])
    mesh = textured(*sphere_mesh, lambda p: red.expand(len(p), 3), ExportConfig(texture_size=256))
    texture = torch.from_numpy(mesh.texture)
    image = texture.permute(2, 0, 1)[None]
    for level in range(1, 7):  # mip levels 128² down to 4²
        mip = torch.nn.functional.avg_pool2d(image, 2**level)
        assert torch.allclose(mip[0].permute(1, 2, 0), red, atol=1e-4), level


def test_fill_empty_fills_from_the_nearest_covered_texels():
    texture = torch.zeros(8, 8, 3)
    covered = torch.zeros(8, 8, dtype=torch.bool)
    texture[1, 1], covered[1, 1] = torch.tensor([1.0, 0, 0]), True
    texture[6, 6], covered[6, 6] = torch.tensor([0, 0, 1.0]), True
    filled = fill_empty(texture, covered)
    assert torch.equal(filled[1, 1], texture[1, 1]) and torch.equal(filled[6, 6], texture[6, 6])
    assert filled[0, 0, 0] > 0.9 and filled[7, 7, 2] > 0.9
    assert (filled.sum(-1) > 0.99).all(), "no texel left empty"


def test_exr_textures_hold_linear_values(sphere_mesh, tmp_path):
    grey = torch.tensor([0.5, 0.5, 0.5])
    cfg = ExportConfig(texture_size=32, texture_format="exr")
    mesh = textured(*sphere_mesh, lambda p: grey.expand(len(p), 3), cfg)
    _write(EXPORTERS[".obj"](mesh, "s"), tmp_path)
    assert "map_Kd s_obj_albedo.exr" in (tmp_path / "s.mtl").read_text()
    import OpenImageIO as oiio

    pixels = oiio.ImageBuf(str(tmp_path / "s_obj_albedo.exr")).get_pixels(oiio.FLOAT)
    assert np.allclose(pixels, ((0.5 + 0.055) / 1.055) ** 2.4, atol=1e-3)  # sRGB 0.5 -> 0.214


# --- the commands ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def sphere_files(sphere_dmtet, tmp_path_factory):
    folder = tmp_path_factory.mktemp("sphere")
    (folder / "d.m3d").write_bytes(checkpoint_to_bytes(sphere_dmtet))
    (folder / "f.m3d").write_bytes(checkpoint_to_bytes(sphere_field_checkpoint()))
    return folder


def test_extract_export_render_through_real_pipes(m3d, sphere_files, tmp_path):
    from helpers import M3D

    def shell(command: str) -> subprocess.CompletedProcess:
        out = subprocess.run(command, shell=True, capture_output=True, timeout=120, cwd=tmp_path)
        assert out.returncode == 0, out.stderr.decode()
        return out

    field = sphere_files / "f.m3d"
    out = shell(
        f"{M3D} extract {field} --grid 24 --threshold 2 | {M3D} export -o s.glb --texture-size 128"
    )
    assert b"wrote s.glb" in out.stderr
    assert _validate(tmp_path / "s.glb")["issues"]["numErrors"] == 0
    shell(f"{M3D} export {field} --resolution 32 -o f.ply")  # a field, through its isosurface
    assert read_mesh(tmp_path / "f.ply").vertex_colors is not None
    shell(f"{M3D} render s.glb -o s.gif --views 6 --size 48")
    from PIL import Image

    animation = Image.open(tmp_path / "s.gif")
    assert animation.n_frames == 6 and animation.size == (96, 48)
    middle = np.asarray(animation.convert("RGB"))[24, 24]
    assert middle[0] > 150 and middle[1] < 100, "the red texture shows"


@pytest.mark.parametrize("name", ["d.m3d", "f.m3d"])
def test_render_png_of_checkpoints(m3d, sphere_files, tmp_path, name):
    out = m3d(
        "render",
        str(sphere_files / name),
        "-o",
        str(tmp_path / "t.png"),
        "--views",
        "3",
        "--size",
        "32",
    )
    assert out.returncode == 0, out.stderr.decode()
    from m3d.formats.images import read_image

    pixels = read_image(tmp_path / "t.png")
    assert pixels.shape == (64, 96, 3)
    shaded, textureless = pixels[16, 16], pixels[48, 16]
    assert shaded[0] > shaded[1] + 50, "shaded: red"
    assert abs(int(textureless[0]) - int(textureless[1])) < 30, "textureless: grey"


def test_render_mp4_has_every_frame(m3d, sphere_files, tmp_path):
    out = m3d(
        "render",
        str(sphere_files / "d.m3d"),
        "-o",
        str(tmp_path / "t.mp4"),
        "--views",
        "5",
        "--size",
        "31",
    )
    assert out.returncode == 0, out.stderr.decode()
    import av

    with av.open(str(tmp_path / "t.mp4")) as video:
        frames = list(video.decode(video=0))
    assert len(frames) == 5 and (frames[0].width, frames[0].height) == (62, 32)


def test_obj_export_writes_material_and_texture_beside_it(m3d, sphere_files, tmp_path):
    out = m3d(
        "export",
        str(sphere_files / "d.m3d"),
        "-o",
        str(tmp_path / "s.obj"),
        "--texture-size",
        "64",
        "--faces",
        "2000",
    )
    assert out.returncode == 0, out.stderr.decode()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.mtl", "s.obj", "s_obj_albedo.png"]
    data = read_mesh(tmp_path / "s.obj")
    assert abs(len(data.faces) - 2000) <= 100 and data.texture is not None


def test_every_format_of_one_asset_shares_a_folder_each_with_its_own_texture(
    m3d, sphere_files, tmp_path
):
    """a.obj, a.gltf and a.usda into one folder: no side file collides, none is refused, and
    each file reloads with its own texture (the same pixels: one asset)."""
    pytest.importorskip("pxr", reason="USD export needs usd-core: pip install 'm3d[usd]'")
    for suffix in (".obj", ".gltf", ".usda", ".glb"):
        target = str(tmp_path / f"a{suffix}")
        out = m3d("export", str(sphere_files / "d.m3d"), "-o", target, "--texture-size", "32")
        assert out.returncode == 0, out.stderr.decode()
    sides = ["a.bin", "a.mtl", "a_gltf_albedo.png", "a_obj_albedo.png", "a_usda_albedo.png"]
    mains = ["a.glb", "a.gltf", "a.obj", "a.usda"]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(mains + sides)
    assert "map_Kd a_obj_albedo.png" in (tmp_path / "a.mtl").read_text()
    assert json.loads((tmp_path / "a.gltf").read_text())["images"][0]["uri"] == "a_gltf_albedo.png"
    assert "@./a_usda_albedo.png@" in (tmp_path / "a.usda").read_text()
    from m3d.formats.images import read_image

    textures = {s: read_mesh(tmp_path / f"a{s}").texture for s in (".obj", ".gltf", ".glb")}
    textures[".usda"] = read_image(tmp_path / "a_usda_albedo.png")[..., :3] / 255.0
    assert all(t is not None and t.shape == (32, 32, 3) for t in textures.values())
    assert all(np.allclose(t, textures[".glb"], atol=1e-6) for t in textures.values())
    (tmp_path / "a_obj_albedo.png").unlink()  # each reads its own: the others still have theirs
    assert read_mesh(tmp_path / "a.gltf").texture is not None


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (
            ["-o", "{tmp}/s.fbx"],
            "unknown mesh format '.fbx'; use one of .glb, .gltf, .obj, .ply, .usda",
        ),
        (["-o", "{tmp}/s.glb", "--texture-format", "exr"], "take PNG textures; use .obj"),
        (["-o", "{tmp}/exists.glb"], "already exists; pass --overwrite"),
        (["-o", "{tmp}/s.obj"], "s_obj_albedo.png: already exists; pass --overwrite"),
        (["-o", "{tmp}/s.glb", "--no-texture", "--vertex-colors"], "choose one"),
    ],
)
def test_export_refuses_bad_requests_up_front(m3d, sphere_files, tmp_path, args, message):
    (tmp_path / "exists.glb").write_bytes(b"old")
    (tmp_path / "s_obj_albedo.png").write_bytes(b"old")
    argv = [a.format(tmp=tmp_path) for a in args]
    out = m3d("export", str(sphere_files / "d.m3d"), *argv)
    assert out.returncode == 2, out.stderr.decode()
    assert message in out.stderr.decode()
    assert (tmp_path / "exists.glb").read_bytes() == b"old"
    assert not (tmp_path / "s.obj").exists()


def test_export_of_an_empty_field_says_so(m3d, tmp_path):
    empty = sphere_field_checkpoint()
    empty.tensors["geometry.density_albedo.out.bias"][0] = -40.0  # density below 1e-3 everywhere
    (tmp_path / "e.m3d").write_bytes(checkpoint_to_bytes(empty))
    out = m3d("export", str(tmp_path / "e.m3d"), "-o", str(tmp_path / "e.glb"))
    assert out.returncode == 2
    assert "e.m3d: the field is empty" in out.stderr.decode()
    assert not (tmp_path / "e.glb").exists()


def test_render_refuses_unknown_formats(m3d, sphere_files, tmp_path):
    out = m3d("render", str(sphere_files / "d.m3d"), "-o", str(tmp_path / "t.webm"))
    assert out.returncode == 2 and "use one of .png, .gif, .mp4" in out.stderr.decode()


def test_the_validator_runs_here_and_finds_a_broken_file(sphere_dmtet, tmp_path):
    """The glTF checks above run (`make test` installs the validator, tests/gltf) and have
    teeth: an accessor that claims more vertices than its buffer holds is an error."""
    mesh = export(sphere_dmtet, "d.m3d", ExportConfig(texture_size=64))
    files = EXPORTERS[".gltf"](mesh, "sphere")
    tree = json.loads(files["sphere.gltf"])
    tree["accessors"][0]["count"] += 1000
    files["sphere.gltf"] = json.dumps(tree).encode()
    report = _validate(_write(files, tmp_path))
    assert report["issues"]["numErrors"] > 0, report

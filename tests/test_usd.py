"""USD files (.usda, .usdc, .usdz) as USD's own tools and three.js read them: Pixar's compliance
checker (its ARKit rules for .usdz) finds nothing, the stage holds what the .glb holds (axes,
placement, names, record, material, texture), and three.js's USDLoader in headless Chromium
shows the figure upright, facing front, textured red in front and blue behind."""

import shutil
import subprocess
import sys
import zipfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from builders import figure_albedo, figure_mesh, sphere_field_checkpoint

pytest.importorskip("pxr", reason="USD export needs usd-core: pip install 'm3d[usd]'")

from m3d.formats.checkpoint import checkpoint_to_bytes  # noqa: E402
from m3d.formats.gltf import read_tree  # noqa: E402
from m3d.formats.mesh_export import EXPORTERS, METALLIC, ROUGHNESS, Asset  # noqa: E402
from m3d.stages.config import ExtractConfig  # noqa: E402

VIEWERS = Path(__file__).parent / "viewers"


@pytest.fixture(scope="module")
def figure():
    return figure_mesh()


def _variant(figure, colours: str):
    if colours == "texture":
        return figure
    if colours == "vertex":
        albedo = figure_albedo(torch.from_numpy(figure.vertices)).numpy()
        return replace(figure, uv=None, texture=None, vertex_colors=albedo)
    return replace(figure, uv=None, texture=None)


def _write(files: dict[str, bytes], folder: Path) -> Path:
    for name, data in files.items():
        (folder / name).write_bytes(data)
    return folder / next(iter(files))


def _compliance(path: Path) -> list[str]:
    """Everything UsdUtils.ComplianceChecker says of a file (ARKit's rules too for .usdz)."""
    import warnings

    with warnings.catch_warnings():  # deprecated in favour of the validation framework
        warnings.simplefilter("ignore", DeprecationWarning)
        from pxr.UsdUtils.complianceChecker import ComplianceChecker

        checker = ComplianceChecker(arkit=path.suffix == ".usdz")
        checker.CheckCompliance(str(path))
    return checker.GetErrors() + checker.GetFailedChecks() + checker.GetWarnings()


@pytest.mark.parametrize("suffix", [".usda", ".usdc", ".usdz"])
@pytest.mark.parametrize("colours", ["texture", "vertex", "none"])
def test_the_compliance_checker_finds_nothing(figure, tmp_path, suffix, colours):
    files = EXPORTERS[suffix](_variant(figure, colours), "fig", Asset(name="figure"))
    textured = colours == "texture" and suffix != ".usdz"
    assert list(files) == ["fig" + suffix, *([f"fig_{suffix[1:]}_albedo.png"] if textured else [])]
    assert _compliance(_write(files, tmp_path)) == []


def _stage_of(path: Path):
    from pxr import Usd

    stage = Usd.Stage.Open(str(path))
    assert stage is not None
    return stage


@pytest.mark.parametrize("suffix", [".usda", ".usdc", ".usdz"])
@pytest.mark.parametrize("origin", ["bottom", "center"])
def test_the_stage_holds_what_the_glb_holds(figure, tmp_path, suffix, origin):
    from pxr import UsdGeom, UsdShade

    asset = Asset(name="a-red-cube", prompt="a red cube", origin=origin)
    glb_tree = read_tree(EXPORTERS[".glb"](figure, "x", asset)["x.glb"])
    stage = _stage_of(_write(EXPORTERS[suffix](figure, "fig", asset), tmp_path))
    assert UsdGeom.GetStageUpAxis(stage) == "Y" and UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    root = stage.GetDefaultPrim()
    assert root.GetName() == "a_red_cube" and root.GetDisplayName() == "a-red-cube"
    record = dict(stage.GetRootLayer().customLayerData["m3d"])
    record["world_origin"] = list(record["world_origin"])
    assert record == glb_tree["asset"]["extras"]
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/a_red_cube/a_red_cube"))
    assert mesh and mesh.GetPrim().GetDisplayName() == "a-red-cube"
    points = np.asarray(mesh.GetPointsAttr().Get())
    low, high = points.min(0), points.max(0)
    assert high[1] - low[1] == pytest.approx(1.0, abs=1e-5), "the tall side is up (+Y)"
    assert (low[1] if origin == "bottom" else (low[1] + high[1]) / 2) == pytest.approx(0, abs=1e-6)
    front = points[:, 2] > points[:, 2].max() - 1e-4
    assert np.ptp(points[front][:, 1]) == pytest.approx(0.2, abs=1e-5), "the nose faces +Z"
    assert np.array_equal(mesh.GetFaceVertexCountsAttr().Get(), [3] * len(figure.faces))
    faces = np.asarray(mesh.GetFaceVertexIndicesAttr().Get()).reshape(-1, 3)
    assert np.array_equal(faces, figure.faces)
    st = UsdGeom.PrimvarsAPI(mesh).GetPrimvar("st")
    assert st.GetInterpolation() == "vertex" and np.allclose(st.Get(), figure.uv)
    assert mesh.GetNormalsInterpolation() == "vertex" and len(mesh.GetNormalsAttr().Get()) == len(
        points
    )
    assert mesh.GetSubdivisionSchemeAttr().Get() == "none"
    material, _ = UsdShade.MaterialBindingAPI(mesh.GetPrim()).ComputeBoundMaterial()
    assert material.GetPath() == "/a_red_cube/materials/a_red_cube"
    surface = material.ComputeSurfaceSource()[0]
    assert surface.GetShaderId() == "UsdPreviewSurface"
    assert surface.GetInput("metallic").Get() == METALLIC
    assert surface.GetInput("roughness").Get() == ROUGHNESS
    texture = surface.GetInput("diffuseColor").GetConnectedSource()[0]
    file = UsdShade.Shader(texture.GetPrim()).GetInput("file").Get()
    assert UsdShade.Shader(texture.GetPrim()).GetInput("sourceColorSpace").Get() == "sRGB"
    png = EXPORTERS[".gltf"](figure, "x", asset)["x_gltf_albedo.png"]
    assert _texture_bytes(tmp_path / ("fig" + suffix), file.path) == png, "the glTF's texture"


def _texture_bytes(main: Path, asset_path: str) -> bytes:
    """The texture a layer names: inside the package for .usdz, else beside the file."""
    if main.suffix == ".usdz":
        with zipfile.ZipFile(main) as package:
            assert package.namelist()[0] == "fig.usdc", "the root layer first"
            assert all(i.compress_type == zipfile.ZIP_STORED for i in package.infolist())
            return package.read(Path(asset_path).name)
    return (main.parent / asset_path).read_bytes()


def test_vertex_colours_are_linear_display_colours_read_by_the_material(figure, tmp_path):
    from pxr import UsdGeom, UsdShade

    from m3d.formats.images import srgb_to_linear

    mesh = _variant(figure, "vertex")
    stage = _stage_of(_write(EXPORTERS[".usda"](mesh, "v", Asset(name="v")), tmp_path))
    prim = UsdGeom.Mesh(stage.GetPrimAtPath("/v/v"))
    colours = np.asarray(prim.GetDisplayColorPrimvar().Get())
    assert np.allclose(colours, srgb_to_linear(mesh.vertex_colors), atol=0.5 / 255)
    surface = UsdShade.MaterialBindingAPI(prim.GetPrim()).ComputeBoundMaterial()[0]
    reader = surface.ComputeSurfaceSource()[0].GetInput("diffuseColor").GetConnectedSource()[0]
    assert UsdShade.Shader(reader.GetPrim()).GetInput("varname").Get() == "displayColor"


@pytest.fixture(scope="module")
def dmtet_file(tmp_path_factory):
    from m3d.stages import extract

    dmtet = extract.run(
        sphere_field_checkpoint(), source="f.m3d", cfg=ExtractConfig(grid=32, threshold="2")
    )
    path = tmp_path_factory.mktemp("sphere") / "d.m3d"
    path.write_bytes(checkpoint_to_bytes(dmtet))
    return path


def test_export_writes_a_usdz_alone_and_a_usda_with_its_texture(m3d, dmtet_file, tmp_path):
    out = m3d("export", str(dmtet_file), "-o", str(tmp_path / "s.usdz"), "--texture-size", "32")
    assert out.returncode == 0, out.stderr.decode()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.usdz"]
    assert _compliance(tmp_path / "s.usdz") == []
    (tmp_path / "s_usda_albedo.png").write_bytes(b"old")
    args = ["export", str(dmtet_file), "-o", str(tmp_path / "s.usda"), "--texture-size", "32"]
    out = m3d(*args)
    assert out.returncode == 2 and "s_usda_albedo.png: already exists" in out.stderr.decode()
    assert not (tmp_path / "s.usda").exists()
    out = m3d(*args, "--overwrite")
    assert out.returncode == 0, out.stderr.decode()
    assert (tmp_path / "s_usda_albedo.png").read_bytes()[:4] == b"\x89PNG"
    out = m3d("export", str(dmtet_file), "-o", str(tmp_path / "t.usdz"), "--embed")
    assert out.returncode == 2 and "a .usdz is one file already" in out.stderr.decode()


def test_without_usd_core_a_usd_export_fails_at_once_naming_the_extra(dmtet_file, tmp_path):
    """usd-core hidden from the import system: one line, exit 1, before any work."""
    script = (
        "import sys; sys.modules['pxr'] = None; from m3d.cli.main import main; "
        f"sys.argv = ['m3d', 'export', {str(dmtet_file)!r}, '-o', {str(tmp_path / 'a.usdz')!r}]; "
        "main()"
    )
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert out.returncode == 1, out.stderr
    line = "m3d export: error: USD files (.usda, .usdc, .usdz) need Pixar's usd-core: "
    assert out.stderr == line + "pip install 'm3d[usd]'\n", "one line, no progress before it"
    assert list(tmp_path.iterdir()) == []


def test_threejs_opens_each_usd_file_upright_facing_front_and_textured(
    figure, tmp_path, monkeypatch
):
    if not shutil.which("chromium") or not (VIEWERS / "node_modules" / "three").is_dir():
        pytest.skip("needs Debian's chromium and `npm ci` in tests/viewers (make test does it)")
    sys.path.insert(0, str(VIEWERS))
    from check import three, three_problems

    names = []
    for suffix in (".usdz", ".usda", ".usdc"):
        names.append(_write(EXPORTERS[suffix](figure, "fig", Asset(name="figure")), tmp_path).name)
    monkeypatch.setenv("SHOTS", str(tmp_path))  # screenshots of a view from the front right
    reports = three(tmp_path, names)
    assert [r["file"] for r in reports] == names
    for report in reports:
        assert three_problems(report) == [], report
        assert report["map"] and report["roughness"] == ROUGHNESS, report
    from m3d.formats.images import read_image

    shot = read_image(tmp_path / "fig.usdz.png")  # the figure from the front right, above
    assert shot.shape[:2] == (512, 512) and (shot[200:300, 200:300, 0] > 150).mean() > 0.5

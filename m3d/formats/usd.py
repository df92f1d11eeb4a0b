"""USD as m3d writes it, through Pixar's usd-core (the optional extra `m3d[usd]`): one stage
holding one mesh and its material, in three packagings.

The stage declares `upAxis = "Y"` and `metersPerUnit = 1` and takes the glTF's axes and
placement (m3d.formats.mesh_frames), so an asset stands on the ground, facing +Z, as its .glb
does. Its prims are named after the asset, as the glTF's node, mesh and material are: USD names
are identifiers, so `a-red-cube` becomes the prim `a_red_cube`, and the name as given is each
prim's `displayName`:

    /NAME                  Xform, kind component, the stage's defaultPrim
    /NAME/NAME             Mesh: triangles, vertex normals, primvars:st (vertex UVs, (0, 0) the
                           texture's bottom-left), or primvars:displayColor (linear, per vertex)
    /NAME/materials/NAME   Material with a UsdPreviewSurface: diffuseColor from a UsdUVTexture
                           (sRGB, clamped at the edges) reading st, or from displayColor, else
                           white; metallic and roughness as the .glb's

The record (m3d.formats.mesh_frames.Placement: prompt, origin, world_origin, m3d's version) is
the layer's `customLayerData["m3d"]`.

- `.usda`: the layer as text, the texture `texture_name` beside it;
- `.usdc`: the same layer in USD's binary crate format, the texture beside it;
- `.usdz`: a package (UsdUtils.CreateNewUsdzPackage: uncompressed, 64-byte aligned) of the
  layer as .usdc and the texture, self-contained, as AR Quick Look and ARKit want.
"""

import tempfile
from pathlib import Path

import numpy as np

from m3d.errors import M3dError
from m3d.formats.gltf import Material, Primitive

PACKAGINGS = ("usda", "usdc", "usdz")
PACKED_TEXTURE = "albedo.png"  # the texture's name inside a .usdz


def require() -> None:
    """Raise a one-line M3dError when usd-core is not installed."""
    try:
        import pxr.Usd  # noqa: F401
    except ImportError:
        raise M3dError(
            "USD files (.usda, .usdc, .usdz) need Pixar's usd-core: pip install 'm3d[usd]'"
        ) from None


def usd_files(
    primitive: Primitive,
    material: Material,
    name: str,
    record: dict,
    generator: str,
    stem: str,
    packaging: str,
    texture_name: str,
) -> dict[str, bytes]:
    """The files of `stem`.`packaging` (the main one first): with its texture `texture_name`
    beside it (.usda, .usdc), or alone (.usdz)."""
    require()
    packed = packaging == "usdz"
    texture = None
    if primitive.texture_png is not None:
        texture = PACKED_TEXTURE if packed else texture_name
    stage = _stage(primitive, material, name, record, generator, texture)
    if packaging == "usda":
        files = {f"{stem}.usda": stage.GetRootLayer().ExportToString().encode()}
    else:
        files = {f"{stem}.{packaging}": _written(stage, stem, packed, primitive.texture_png)}
    if texture is not None and not packed:
        files[texture] = primitive.texture_png
    return files


def _written(stage, stem: str, packed: bool, texture_png: bytes | None) -> bytes:
    """The bytes of the stage as a .usdc, or (`packed`) of a .usdz of it and its texture."""
    from pxr import Sdf, UsdUtils

    with tempfile.TemporaryDirectory() as folder:  # usd-core writes files, not bytes
        layer = Path(folder) / f"{stem}.usdc"
        if not stage.GetRootLayer().Export(str(layer)):
            raise M3dError(f"{stem}.usdc: usd-core could not write the layer")
        if not packed:
            return layer.read_bytes()
        if texture_png is not None:
            (Path(folder) / PACKED_TEXTURE).write_bytes(texture_png)
        package = Path(folder) / "package.usdz"  # the layer first, then what it refers to
        if not UsdUtils.CreateNewUsdzPackage(Sdf.AssetPath(str(layer)), str(package)):
            raise M3dError(f"{stem}.usdz: usd-core could not write the package")
        return package.read_bytes()


def _stage(primitive, material, name, record, generator, texture):
    """An in-memory stage of the asset (see the module's docstring)."""
    from pxr import Kind, Sdf, Tf, Usd, UsdGeom, Vt

    stage = Usd.Stage.CreateInMemory("asset.usda")
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, UsdGeom.LinearUnits.meters)
    layer = stage.GetRootLayer()
    layer.customLayerData = {"creator": generator, "m3d": _dictionary(record)}
    identifier = Tf.MakeValidIdentifier(name)
    root = UsdGeom.Xform.Define(stage, Sdf.Path.absoluteRootPath.AppendChild(identifier))
    stage.SetDefaultPrim(root.GetPrim())
    Usd.ModelAPI(root.GetPrim()).SetKind(Kind.Tokens.component)
    mesh = UsdGeom.Mesh.Define(stage, root.GetPath().AppendChild(identifier))
    positions = np.ascontiguousarray(primitive.positions, np.float32)
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(positions))
    mesh.CreateExtentAttr(Vt.Vec3fArray.FromNumpy(np.stack([positions.min(0), positions.max(0)])))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(primitive.faces), 3, "i4")))
    indices = np.ascontiguousarray(primitive.faces.reshape(-1), np.int32)
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(indices))
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)  # triangles as they are, not a cage
    mesh.CreateDoubleSidedAttr(False)
    if primitive.normals is not None:
        normals = np.ascontiguousarray(primitive.normals, np.float32)
        mesh.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(normals))
        mesh.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    primvars = UsdGeom.PrimvarsAPI(mesh.GetPrim())
    if primitive.uv is not None:
        st = primvars.CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.vertex)
        st.Set(Vt.Vec2fArray.FromNumpy(np.ascontiguousarray(primitive.uv, np.float32)))
    if primitive.colors is not None:  # linear RGBA8, as glTF's COLOR_0
        colors = np.ascontiguousarray(primitive.colors[:, :3] / 255.0, np.float32)
        mesh.CreateDisplayColorPrimvar(UsdGeom.Tokens.vertex).Set(Vt.Vec3fArray.FromNumpy(colors))
    for prim in (root.GetPrim(), mesh.GetPrim()):
        prim.SetDisplayName(name)
    colored = primitive.colors is not None
    _bind_material(stage, mesh, root.GetPath(), identifier, name, material, texture, colored)
    return stage


def _bind_material(stage, mesh, root, identifier, name, material, texture, colored) -> None:
    """A UsdPreviewSurface material bound to `mesh`: its diffuse colour from the texture file
    `texture` (a path relative to the layer), else from the vertex colours, else white."""
    from pxr import Gf, Sdf, UsdGeom, UsdShade

    scope = UsdGeom.Scope.Define(stage, root.AppendChild("materials"))
    shading = UsdShade.Material.Define(stage, scope.GetPath().AppendChild(identifier))
    shading.GetPrim().SetDisplayName(name)
    surface = _shader(stage, shading, "surface", "UsdPreviewSurface")
    surface.CreateInput("metallic", Sdf.ValueTypeNames.Float).Set(float(material.metallic))
    surface.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(float(material.roughness))
    shading.CreateSurfaceOutput().ConnectToSource(surface.ConnectableAPI(), "surface")
    diffuse = surface.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f)
    if texture is not None:
        reader = _shader(stage, shading, "texcoords", "UsdPrimvarReader_float2")
        reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set("st")
        reader.CreateOutput("result", Sdf.ValueTypeNames.Float2)
        image = _shader(stage, shading, "albedo", "UsdUVTexture")
        image.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(Sdf.AssetPath(f"./{texture}"))
        image.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(
            reader.ConnectableAPI(), "result"
        )
        image.CreateInput("sourceColorSpace", Sdf.ValueTypeNames.Token).Set("sRGB")
        for wrap in ("wrapS", "wrapT"):  # the glTF sampler's CLAMP_TO_EDGE
            image.CreateInput(wrap, Sdf.ValueTypeNames.Token).Set("clamp")
        image.CreateOutput("rgb", Sdf.ValueTypeNames.Float3)
        diffuse.ConnectToSource(image.ConnectableAPI(), "rgb")
    elif colored:
        reader = _shader(stage, shading, "colors", "UsdPrimvarReader_float3")
        reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set("displayColor")
        reader.CreateOutput("result", Sdf.ValueTypeNames.Float3)
        diffuse.ConnectToSource(reader.ConnectableAPI(), "result")
    else:
        diffuse.Set(Gf.Vec3f(1.0, 1.0, 1.0))  # the glTF's white base colour
    UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(shading)


def _shader(stage, material, name: str, shader_id: str):
    from pxr import UsdShade

    shader = UsdShade.Shader.Define(stage, material.GetPath().AppendChild(name))
    shader.CreateIdAttr(shader_id)
    return shader


def _dictionary(record: dict) -> dict:
    """`record` with its lists as arrays of doubles (a USD dictionary holds no Python lists)."""
    from pxr import Vt

    return {k: Vt.DoubleArray(v) if isinstance(v, list) else v for k, v in record.items()}

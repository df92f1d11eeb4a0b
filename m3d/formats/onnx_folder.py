"""The ONNX prior folder on disk: its files, its onnx.json manifest, and writing it as a set.

An ONNX prior folder (`m3d prior export-onnx -o DIR`, `--prior onnx:DIR`) holds:

    denoiser.onnx   the U-Net eps(x_t, t, text tokens), batch and prompt length dynamic
    prior.m3d       the prior file it came from (text encoder, autoencoder, schedule: torch);
                    absent for a diffusers pipeline, which onnx.json's source names instead
    onnx.json       {"format": "m3d-onnx-prior", "version": 1, "source": ..., "space": ...}

Before ONNX Runtime opens denoiser.onnx, `check_denoiser` parses it (without its external data)
and refuses a file that is no ONNX model, or whose tensors name external data outside the folder
(an absolute path, `..`, or a symlink that leads out), so that a folder from a stranger cannot
make m3d read other files.

The folder is written as a set: every file goes into a temporary folder beside the target, then
the whole folder is renamed into place (or, with `overwrite`, each complete file is moved into
the existing folder), so a failed export leaves no partial folder behind.
"""

import errno
import json
import os
import re
import shutil
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from m3d.errors import InputError
from m3d.formats import json_text
from m3d.formats.atomic import atomic_write, umask

FORMAT, VERSION = "m3d-onnx-prior", 1
FILES = ("denoiser.onnx", "prior.m3d", "onnx.json")


@dataclass(frozen=True)
class OnnxFolder:
    """A validated ONNX prior folder."""

    denoiser: Path  # denoiser.onnx
    prior_file: Path | None  # prior.m3d; None when `source` names a diffusers pipeline
    source: str  # the `--prior` value it was exported from
    space: str  # pixel or latent

    @property
    def pipeline(self) -> str | None:
        """The diffusers pipeline folder that stands in for prior.m3d, if any."""
        return self.source[len("diffusers:") :] if self.source.startswith("diffusers:") else None


def read_onnx_folder(folder: str) -> OnnxFolder:
    """The ONNX prior folder `folder` (a `--prior onnx:` value), checked: it exists, holds its
    files and a version-1 onnx.json; InputError says what is wrong and how to write one."""
    root = Path(folder)
    if not root.is_dir():
        what = "is a file, not a folder" if root.exists() else "no such folder"
        raise InputError(
            f"--prior onnx:{folder}: {what}; write one with `m3d prior export-onnx -o DIR`"
        )
    missing = [name for name in FILES if not (root / name).is_file()]
    manifest = {} if "onnx.json" in missing else read_manifest(root / "onnx.json")
    source = str(manifest.get("source", ""))
    if source.startswith("diffusers:") and "prior.m3d" in missing:
        missing.remove("prior.m3d")  # the pipeline folder stands in for it
    if missing:
        raise InputError(
            f"--prior onnx:{folder}: not an m3d ONNX prior folder (missing {', '.join(missing)}); "
            "write one with `m3d prior export-onnx -o DIR`"
        )
    prior_file = None if source.startswith("diffusers:") else root / "prior.m3d"
    return OnnxFolder(root / "denoiser.onnx", prior_file, source, str(manifest.get("space", "")))


def read_manifest(path: Path) -> dict:
    """onnx.json's contents, refused unless it is a version-1 m3d-onnx-prior manifest."""
    try:
        manifest = json_text.loads(Path(path).read_bytes())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise InputError(f"{path}: not valid JSON ({error})") from None
    found = (manifest.get("format"), manifest.get("version")) if isinstance(manifest, dict) else ()
    if found != (FORMAT, VERSION):
        raise InputError(f"{path}: not a version-{VERSION} {FORMAT} manifest; export it again")
    return manifest


def check_denoiser(path: str | Path) -> None:
    """Refuse (InputError) the denoiser.onnx at `path` unless it parses as an ONNX model whose
    tensors keep any external data inside its folder; nothing but `path` itself is read."""
    import onnx
    from google.protobuf.message import DecodeError

    path = Path(path)
    try:
        model = onnx.load(str(path), load_external_data=False)
    except (DecodeError, ValueError, RuntimeError) as error:
        raise invalid_model(path, error) from None
    root = path.parent.resolve()
    for name, location in _external_data(model):
        if location is None or _leaves(root, location):
            where = f"external data {location!r}" if location else "external data with no location"
            raise InputError(
                f"{path}: tensor {name!r} refers to {where} outside its folder; "
                "write the folder again with `m3d prior export-onnx`"
            )


def invalid_model(path: Path, error: BaseException) -> InputError:
    """The one-line error for a denoiser.onnx that ONNX or ONNX Runtime cannot load."""
    lines = str(error).strip().splitlines() or [type(error).__name__]
    detail = lines[0].strip()
    detail = detail if len(detail) <= 160 else detail[:160] + "…"
    return InputError(
        f"{path}: not a valid ONNX model ({detail}); "
        "write the folder again with `m3d prior export-onnx`"
    )


def _leaves(root: Path, location: str) -> bool:
    """Whether the external data file `location` of a model in `root` lies outside `root`."""
    parts = re.split(r"[\\/]", location)
    if location.startswith(("/", "\\")) or ":" in parts[0] or ".." in parts:
        return True
    return not (root / location).resolve().is_relative_to(root)


def _external_data(model) -> list[tuple[str, str | None]]:
    """(name, location) of every tensor of `model` stored as external data: initializers, and
    the tensors of node attributes, in subgraphs and functions too."""
    from onnx import TensorProto

    found = []
    for tensor in _tensors(model):
        entries = {entry.key: entry.value for entry in tensor.external_data}
        if tensor.data_location == TensorProto.EXTERNAL or entries:
            found.append((tensor.name, entries.get("location") or None))
    return found


def _tensors(model):
    """Every TensorProto of `model`'s graph, its subgraphs and its functions."""
    graphs, nodes = [model.graph], [node for f in model.functions for node in f.node]
    while graphs or nodes:
        if graphs:
            graph = graphs.pop()
            yield from graph.initializer
            for sparse in graph.sparse_initializer:
                yield from (sparse.values, sparse.indices)
            nodes.extend(graph.node)
            continue
        for attribute in nodes.pop().attribute:
            if attribute.HasField("t"):
                yield attribute.t
            yield from attribute.tensors
            sparses = [*attribute.sparse_tensors]
            if attribute.HasField("sparse_tensor"):
                sparses.append(attribute.sparse_tensor)
            for sparse in sparses:
                yield from (sparse.values, sparse.indices)
            if attribute.HasField("g"):
                graphs.append(attribute.g)
            graphs.extend(attribute.graphs)


def manifest_bytes(source: str, space: str) -> bytes:
    """onnx.json for a denoiser exported from the prior `source` of `space`."""
    manifest = {"format": FORMAT, "version": VERSION, "source": source, "space": space}
    return (json.dumps(manifest, indent=2, sort_keys=True) + "\n").encode()


def check_target(target: str | Path, *, overwrite: bool) -> None:
    """Refuse to write the folder `target` before any work: it exists (a folder may be replaced
    with `overwrite`), or its parent folder does not."""
    path = Path(target)
    if path.exists() and not (overwrite and path.is_dir()):
        raise _exists(target)
    if not path.parent.is_dir():
        raise InputError(f"{target}: folder {path.parent} does not exist; create it first")


def write_folder(target: str | Path, files: Mapping[str, bytes], *, overwrite: bool) -> None:
    """Write `files` (name: bytes) as the folder `target`, all of them or none.

    Without `overwrite` an existing `target` is refused; with it, an existing folder gets each
    new file replaced whole and keeps its other files.
    """
    check_target(target, overwrite=overwrite)
    path = Path(target)
    staging = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}."))
    try:
        for name, data in files.items():
            atomic_write(staging / name, data, overwrite=True)
        if path.is_dir() and overwrite:
            for name in files:  # whole files only: each is moved in when complete
                os.replace(staging / name, path / name)
        else:
            os.chmod(staging, 0o777 & ~umask())
            _rename_new(staging, path, target)
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def _rename_new(staging: Path, path: Path, target: str | Path) -> None:
    """Rename the complete folder into place; a target that appeared meanwhile is not replaced."""
    if path.exists():
        raise _exists(target)
    try:
        os.rename(staging, path)
    except OSError as error:  # a non-empty folder or a file appeared at `path`
        if error.errno not in (errno.EEXIST, errno.ENOTEMPTY, errno.ENOTDIR, errno.EISDIR):
            raise
        raise _exists(target) from None


def _exists(target: str | Path) -> InputError:
    return InputError(f"{target}: already exists; pass --overwrite to replace its files")

"""How many values each tensor of a field or dmtet checkpoint holds under the configs of its
lineage, worked out without torch, so that `m3d info` checks them as fast as it reads a header.

The modules are the definition (m3d.fields.field, m3d.fields.hashgrid, m3d.geometry.tetgrid);
tests/test_bad_input.py checks these numbers against modules built from several configs.
"""

DIRECTION_FREQUENCIES = 2  # the background's direction encoding: 3 · (1 + 2 · this) inputs


def field_sizes(coarse) -> dict[str, int]:
    """A `field` checkpoint's tensors under the coarse config `coarse`, by name."""
    encoding, inputs = _encoding(coarse)
    return {
        "geometry.encoding": encoding,
        **_mlp("geometry.density_albedo", inputs, coarse.mlp_hidden, 4),
        **_mlp("geometry.normal", inputs, coarse.mlp_hidden, 3),
        **background_sizes(coarse.background_hidden),
        "occupancy.density": coarse.occupancy_resolution**3,
    }


def mesh_sizes(coarse, grid: int) -> dict[str, int]:
    """A `dmtet` checkpoint's tensors (the box aside) under its coarse config and the `grid` of
    its extract config: (grid + 1)³ grid vertices."""
    encoding, inputs = _encoding(coarse)
    vertices = (grid + 1) ** 3
    return {
        "sdf": vertices,
        "deformation": 3 * vertices,
        "material.encoding": encoding,
        **_mlp("material.albedo", inputs, coarse.mlp_hidden, 3),
        **background_sizes(coarse.background_hidden),
    }


def background_sizes(hidden: int) -> dict[str, int]:
    return _mlp("background", 3 * (1 + 2 * DIRECTION_FREQUENCIES), hidden, 3)


def _encoding(coarse) -> tuple[int, int]:
    """The hash table's values (levels · 2^log2_size · features) and its output width."""
    levels, features = coarse.hash_levels, coarse.hash_features
    return levels * 2**coarse.hash_log2_size * features, levels * features


def _mlp(prefix: str, inputs: int, hidden: int, outputs: int) -> dict[str, int]:
    return {
        f"{prefix}.hidden.weight": hidden * inputs,
        f"{prefix}.hidden.bias": hidden,
        f"{prefix}.out.weight": outputs * hidden,
        f"{prefix}.out.bias": outputs,
    }

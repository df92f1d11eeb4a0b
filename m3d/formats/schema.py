"""Which tensors each checkpoint kind holds: names, shapes and dtypes (schema version 1).

A shape is a tuple of fixed sizes (ints) and named sizes (strings); a named size must be the same
in every tensor of one file where it appears, like jaxtyping's dimension names. Families are name
prefixes under which any number of tensors of any shape may appear (optimizer state, prior weights).
docs/checkpoint-format.md describes each tensor; this module is what the reader enforces.
"""

from collections.abc import Mapping
from dataclasses import dataclass, field

from m3d.errors import CheckpointError

FLOATS = ("F32", "F16", "BF16")
NUMBERS = ("F32", "F16", "BF16", "F64", "I64", "I32", "U8", "BOOL")


@dataclass(frozen=True)
class TensorSpec:
    """Shape (ints fixed, strings named) and allowed dtypes of one tensor."""

    shape: tuple[int | str, ...]
    dtypes: tuple[str, ...] = ("F32",)


@dataclass(frozen=True)
class KindSchema:
    """The tensors of one checkpoint kind."""

    required: Mapping[str, TensorSpec]
    optional: Mapping[str, TensorSpec] = field(default_factory=dict)
    families: Mapping[str, tuple[str, ...]] = field(default_factory=dict)
    required_families: tuple[str, ...] = ()
    any_family: tuple[str, ...] = ()  # at least one of these families must be present


def _mlp(prefix: str, out: int, hidden: str, inputs: str) -> dict[str, TensorSpec]:
    """A single-hidden-layer MLP: `hidden` = Linear(inputs, hidden), `out` = Linear(hidden, out)."""
    return {
        f"{prefix}.hidden.weight": TensorSpec((hidden, inputs)),
        f"{prefix}.hidden.bias": TensorSpec((hidden,)),
        f"{prefix}.out.weight": TensorSpec((out, hidden)),
        f"{prefix}.out.bias": TensorSpec((out,)),
    }


_OPTIMIZER = {"optim.": NUMBERS}
_BACKGROUND = _mlp("background", 3, "Hb", "Db")

SCHEMAS: dict[str, KindSchema] = {
    "field": KindSchema(
        required={
            "geometry.encoding": TensorSpec(("E", "F")),
            **_mlp("geometry.density_albedo", 4, "H", "D"),
            **_mlp("geometry.normal", 3, "H", "D"),
            **_BACKGROUND,
            "occupancy.density": TensorSpec(("R", "R", "R")),
        },
        optional={"edit.anchor": TensorSpec(("A", "A", "A"), FLOATS)},  # a resumable edit's
        families=_OPTIMIZER,
    ),
    "dmtet": KindSchema(
        required={
            "box": TensorSpec((2, 3)),
            "sdf": TensorSpec(("N",)),
            "deformation": TensorSpec(("N", 3)),
            "material.encoding": TensorSpec(("E", "F")),
            **_mlp("material.albedo", 3, "H", "D"),
            **_BACKGROUND,
        },
        families=_OPTIMIZER,
    ),
    "prior": KindSchema(
        required={},
        families={
            "denoiser.": FLOATS,
            "text_encoder.": FLOATS,
            "reference_encoder.": FLOATS,  # an image-conditioned prior's
            "vae.": FLOATS,
            "ema.": FLOATS,  # a training run's moving average of its weights
            # m3d personalize: a builtin prior per space, or LoRA adapters and an identifier
            "pixel.": FLOATS,
            "latent.": FLOATS,
            "lora.": FLOATS,
            "token.": FLOATS,
            **_OPTIMIZER,
        },
        # a prior, the autoencoder a latent prior builds on, or a personalized prior
        any_family=("denoiser.", "vae.", "pixel.", "latent.", "lora."),
    ),
}


def check_tensors(
    kind: str, tensors: Mapping[str, tuple[str, tuple[int, ...]]], source: str
) -> None:
    """Check `tensors` (name -> (dtype, shape)) against the schema of `kind`."""
    schema = SCHEMAS[kind]
    specs = {**schema.required, **schema.optional}
    missing = sorted(set(schema.required) - set(tensors))
    missing += [
        f"{p}*" for p in schema.required_families if not any(n.startswith(p) for n in tensors)
    ]
    if schema.any_family and not any(n.startswith(p) for p in schema.any_family for n in tensors):
        missing.append(" or ".join(f"{p}*" for p in schema.any_family))
    if missing:
        raise CheckpointError(
            f"{source}: damaged {kind} checkpoint: missing tensor(s) {_names(missing)}"
        )
    dims: dict[str, tuple[int, str]] = {}  # named size -> (size, tensor that set it)
    for name, (dtype, shape) in sorted(tensors.items()):
        family = next((p for p in schema.families if name.startswith(p)), None)
        if name not in specs and family is None:
            raise CheckpointError(
                f"{source}: damaged {kind} checkpoint: unexpected tensor '{name}' "
                f"(a {kind} checkpoint holds {_names(sorted(specs) + list(schema.families))})"
            )
        allowed = specs[name].dtypes if name in specs else schema.families[family]
        if dtype not in allowed:
            raise CheckpointError(
                f"{source}: damaged {kind} checkpoint: tensor '{name}' has dtype {dtype}, "
                f"expected {' or '.join(allowed)}"
            )
        if name in specs:
            _check_shape(
                name, shape, specs[name].shape, dims, f"{source}: damaged {kind} checkpoint"
            )


def _check_shape(
    name: str,
    shape: tuple[int, ...],
    expected: tuple[int | str, ...],
    dims: dict[str, tuple[int, str]],
    where: str,
) -> None:
    bound = {w: dims[w] for w in expected if isinstance(w, str) and w in dims}
    ok = len(shape) == len(expected) and all(
        size == want if isinstance(want, int) else bound.get(want, (size,))[0] == size
        for size, want in zip(shape, expected, strict=False)
    )
    if not ok:
        wanted = ", ".join(
            str(w) if isinstance(w, int) else f"{w}={bound[w][0]}" if w in bound else w
            for w in expected
        )
        origin = "".join(f" ({w} as in '{t}')" for w, (_, t) in bound.items())
        raise CheckpointError(
            f"{where}: tensor '{name}' has shape [{', '.join(map(str, shape))}], "
            f"expected [{wanted}]{origin}"
        )
    for size, want in zip(shape, expected, strict=True):
        if isinstance(want, str):
            dims.setdefault(want, (size, name))


def _names(names: list[str], limit: int = 6) -> str:
    shown = ", ".join(f"'{n}'" for n in names[:limit])
    return shown + (f" and {len(names) - limit} more" if len(names) > limit else "")

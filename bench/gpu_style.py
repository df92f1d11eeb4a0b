"""Image guidance on a real Stable Diffusion with an IP-Adapter, on the GPU: coarse and refine
iterations per second with and without `--style`, through the real commands.

Needs a local Stable Diffusion pipeline folder (`--sd`, default `$M3D_SD`) and an IP-Adapter
folder for it (`--ip-adapter`, default `$M3D_IP_ADAPTER`: one adapter .safetensors and its
image_encoder/, docs/style.md); without them it prints one `skipped` line and exits 0. The
style image is a world render (bench/style.py). For each of coarse (Stable Diffusion as the
coarse prior, the views resized to its size) and refine, with and without the style image:
one JSON line with the rates as bench/gpu_speed.py reads them, then the ratio of the steady
rates (the extended guidance adds one batch of the U-Net to the two of classifier-free
guidance).

    .venv/bin/python bench/gpu_style.py [--sd DIR] [--ip-adapter DIR] [--preset paper]
        [--iters 20] [--timeout S]
"""

import argparse
import os
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from common import emit  # noqa: E402
from gpu_speed import M3D, device_name, run_stage  # noqa: E402
from style import PAIRS, style_image  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--sd", default=os.environ.get("M3D_SD"))
    parser.add_argument("--ip-adapter", default=os.environ.get("M3D_IP_ADAPTER"))
    parser.add_argument("--device", choices=["cuda", "cpu"], default="cuda")
    parser.add_argument("--preset", default="paper")
    parser.add_argument("--iters", type=int, default=20)
    parser.add_argument("--prompt", default="a ceramic mug")
    parser.add_argument("--timeout", type=float, default=120, help="seconds per run")
    args = parser.parse_args()
    missing = [n for n, v in (("--sd", args.sd), ("--ip-adapter", args.ip_adapter)) if not v]
    missing += [v for v in (args.sd, args.ip_adapter) if v and not Path(v).exists()]
    if missing:
        emit(bench="gpu_style", skipped=f"no Stable Diffusion or IP-Adapter folder: {missing[0]}")
        return
    name = device_name(args.device)
    prior = f"diffusers:{args.sd}#ip-adapter={args.ip_adapter}"
    common = ["--prior", prior, "--preset", args.preset, "--iters", str(args.iters)]
    failed, rates = False, {}
    with tempfile.TemporaryDirectory() as folder:
        image = style_image(PAIRS[0][1], Path(folder))
        for styled in (False, True):
            extra = ["--style", str(image)] if styled else []
            field, mesh = Path(folder) / f"{styled}.field.m3d", Path(folder) / f"{styled}.mesh.m3d"
            group = [M3D, "--device", args.device]
            runs = {
                "coarse": [*group, "coarse", args.prompt, *common, *extra, "-o", str(field)],
                "refine": [*group, "refine", str(field), *common, *extra, "-o", str(mesh)],
            }
            for stage, command in runs.items():
                if stage == "refine" and not field.exists():
                    failed = True
                    continue
                result = run_stage(command, args.timeout)
                failed |= result["it_per_s"] is None
                rates[stage, styled] = result["steady_it_per_s"]
                emit(bench="gpu_style", stage=stage, with_style=styled, device=name, **result)
    for stage in ("coarse", "refine"):
        plain, styled = rates.get((stage, False)), rates.get((stage, True))
        if plain and styled:
            emit(bench="gpu_style_ratio", stage=stage, slowdown=round(plain / styled, 2))
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()

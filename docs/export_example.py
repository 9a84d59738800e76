"""Worked example: export a shared capture, render it in Mitsuba 3, view it in the browser.

    .venv/bin/python docs/export_example.py                 # writes into export-demo/
    .venv/bin/python docs/export_example.py --pictures docs # also the two PNGs of the README

Steps:

1. encode a 200 x 200 crop of RealRTI item3 (a gilded icon, 72 lights) with the
   cast-shadow basis (legendre-fourier order 3 plus the constant, YCbCr 16 + 4 + 4, u8);
2. ``export --target mitsuba`` and render the crop head-on in Mitsuba 3 under a
   directional light from the upper left and from the right (the plugin
   evaluates the coefficients at the light in the local frame);
3. ``export --target web`` and screenshot the WebGL2 viewer in headless Chromium
   at the same light (or run ``btfcompress view export-demo/item3.btfc`` and move
   the mouse);
4. print how far each is from the library's own decode.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

from btfcompress import BTF, codec, read
from btfcompress.export import export
from btfcompress.export.btfc_numpy import linear_to_srgb

LIGHTS = [[-0.45, 0.45, 0.77], [0.7, 0.0, 0.71]]
ZOOM = 2


def to_png(values: np.ndarray, path: Path) -> None:
    from PIL import Image

    Image.fromarray(np.rint(255 * linear_to_srgb(np.clip(values, 0, 1))).astype(np.uint8)).save(
        path, optimize=True
    )


def render_mitsuba(directory: Path, lights) -> np.ndarray:
    """Render in a child process so this one keeps no Mitsuba state."""
    code = (
        "import sys, json, numpy as np\n"
        "sys.path.insert(0, sys.argv[1])\n"
        "import btfc_mitsuba\n"
        "np.save(sys.argv[3], np.stack([btfc_mitsuba.render(sys.argv[1], l) "
        "for l in json.loads(sys.argv[2])]))\n"
    )
    out = directory / "render.npy"
    subprocess.run(
        [sys.executable, "-c", code, str(directory), json.dumps(lights), str(out)], check=True
    )
    images = np.load(out)
    out.unlink()
    return images


def screenshot(directory: Path, light, size) -> np.ndarray | None:
    from PIL import Image

    from btfcompress.export.web import serve

    chromium = shutil.which("chromium")
    if chromium is None:
        print("chromium not found: skipping the browser screenshot")
        return None
    server, url = serve(directory)
    with tempfile.TemporaryDirectory() as profile:
        shot = Path(profile) / "shot.png"
        flags = [
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--use-angle=swiftshader",
            "--enable-unsafe-swiftshader",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--force-device-scale-factor=1",
            "--force-color-profile=srgb",
            "--hide-scrollbars",
            f"--user-data-dir={profile}",
            f"--window-size={size[0]},{size[1]}",
            "--virtual-time-budget=30000",
            f"--screenshot={shot}",
        ]
        query = f"?light={','.join(f'{v:.4f}' for v in light)}&zoom={ZOOM}"
        subprocess.run([chromium, *flags, url + query], check=True, capture_output=True)
        server.shutdown()
        server.server_close()
        return np.asarray(Image.open(shot).convert("RGB"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default="../shared/data/realrti/item3")
    parser.add_argument("-o", "--output", default="export-demo")
    parser.add_argument("--pictures", metavar="DIR", help="write the README's PNGs here")
    args = parser.parse_args()
    out = Path(args.output)
    if out.exists():
        sys.exit(f"{out}: already exists; give a new directory with -o")
    out.mkdir(parents=True)

    stack = read(args.data)
    crop = BTF(
        values=stack.values[:, 100:300, 100:300].contiguous(),
        light_dirs=stack.light_dirs,
        color_space=stack.color_space,
        bit_depth=stack.bit_depth,
    )
    btfc = out / "item3.btfc"
    report = codec.encode(
        crop,
        btfc,
        basis="legendre-fourier",
        order=3,
        model_options={"constant": True},
        color="ycbcr",
        chroma_coeffs=4,
        quant="u8",
        quiet=True,
    )
    print(
        f"encoded {btfc}: {report['bytes']} bytes, {report['psnr_db']:.2f} dB on the fitted lights"
    )

    decoded = codec.open_compressed(btfc).decode(torch.tensor(LIGHTS)).values.numpy()

    export(btfc, out / "mitsuba", "mitsuba")
    rendered = render_mitsuba(out / "mitsuba", LIGHTS)
    err = np.abs(rendered - np.maximum(decoded, 0)).max()
    print(f"Mitsuba 3 (scalar_rgb) render vs decode: max |difference| = {err:.2e} (linear)")

    export(btfc, out / "web", "web")
    h, w = crop.height, crop.width
    shot = screenshot(out / "web", LIGHTS[1], (w * ZOOM, h * ZOOM + 40))
    if shot is not None:
        view = shot[ZOOM // 2 : h * ZOOM : ZOOM, ZOOM // 2 : w * ZOOM : ZOOM].astype(float)
        want = np.rint(255 * linear_to_srgb(np.clip(decoded[1], 0, 1)))
        print(f"browser vs decode: max |difference| = {np.abs(view - want).max():.0f} / 255")
    print(f"to relight it yourself: .venv/bin/btfcompress view {btfc}")

    if args.pictures:
        pictures = Path(args.pictures)
        to_png(np.concatenate([rendered[0], rendered[1]], axis=1), pictures / "export_mitsuba.png")
        if shot is not None:
            from PIL import Image

            Image.fromarray(shot).save(pictures / "export_viewer.png", optimize=True)
        print(f"pictures written to {pictures}")


if __name__ == "__main__":
    main()

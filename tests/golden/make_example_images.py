"""Writes the golden model's input image as the files a camera would give the example programs.

usage: make_example_images.py LAYERS_F32.safetensors OUT_DIR

OUT_DIR/rgb.png (8-bit RGB), depth_mm.png (16-bit, millimetres), depth_m.tiff (32-bit float, metres), the
same frame at twice the size (rgb_x2.png, depth_mm_x2.png: each pixel repeated 2 x 2, so resampling back is
exact) and a frame of another aspect (rgb_wide.png, depth_mm_wide.png: the top 3/4 of the rows), from the
tensors input.rgb and input.depth.
"""

import pathlib
import sys

import numpy as np
from PIL import Image
from safetensors.numpy import load_file


def main(layers: str, out_dir: str) -> None:
    tensors = load_file(layers)
    rgb = tensors["input.rgb"]
    depth = tensors["input.depth"].astype(np.float32)
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    Image.fromarray(rgb, "RGB").save(out / "rgb.png")
    millimetres = np.rint(depth * 1000.0).astype(np.uint16)
    Image.fromarray(millimetres).save(out / "depth_mm.png")
    Image.fromarray(depth).save(out / "depth_m.tiff")
    twice = np.ones((2, 2), dtype=np.uint8)
    Image.fromarray(np.kron(rgb, twice[..., None]), "RGB").save(out / "rgb_x2.png")
    Image.fromarray(np.kron(millimetres, twice.astype(np.uint16))).save(out / "depth_mm_x2.png")
    rows = rgb.shape[0] * 3 // 4
    Image.fromarray(rgb[:rows].copy(), "RGB").save(out / "rgb_wide.png")
    Image.fromarray(millimetres[:rows].copy()).save(out / "depth_mm_wide.png")


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__.strip().splitlines()[2])
    main(sys.argv[1], sys.argv[2])

"""Writes the golden model's input image as the files a camera would give the example programs.

usage: make_example_images.py LAYERS_F32.safetensors OUT_DIR

OUT_DIR/rgb.png (8-bit RGB), depth_mm.png (16-bit, millimetres), depth_m.tiff (32-bit float, metres) and
rgb_32.png (half size, for the wrong-size test), from the tensors input.rgb and input.depth.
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
    Image.fromarray(rgb[::2, ::2].copy(), "RGB").save(out / "rgb_32.png")


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__.strip().splitlines()[2])
    main(sys.argv[1], sys.argv[2])

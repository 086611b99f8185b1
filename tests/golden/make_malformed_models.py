"""Writes one broken variant of a valid model file per failure the loader must name.

Usage: python tests/golden/make_malformed_models.py MODEL.safetensors OUT_DIR [MEAN_MODEL.safetensors
       [PIXELS_MODEL.safetensors]]
Each OUT_DIR/<case>.safetensors differs from the valid file in exactly one way (see CASES); the MEAN_CASES
change MEAN_MODEL instead, a file under the feature-map-mean retrieval rule, and the PIXELS_CASES PIXELS_MODEL,
one under the pixels-mean rule (without it, those cases are not written).
"""

from __future__ import annotations

import json
import struct
import sys
from pathlib import Path

import numpy as np


def split(raw: bytes) -> tuple[dict, bytes]:
    (length,) = struct.unpack("<Q", raw[:8])
    return json.loads(raw[8 : 8 + length]), raw[8 + length :]


def join(header: dict, data: bytes) -> bytes:
    text = json.dumps(header).encode()
    text += b" " * (-len(text) % 8)  # keep the data section 8-byte aligned, as safetensors writes it
    return struct.pack("<Q", len(text)) + text + data


def with_metadata(header: dict, data: bytes, key: str, **fields) -> bytes:
    """The file with these fields of its JSON metadata entry `key` set."""
    entry = json.loads(header["__metadata__"][key])
    entry.update(fields)
    header["__metadata__"][key] = json.dumps(entry)
    return join(header, data)


def with_config(header: dict, data: bytes, **fields) -> bytes:
    return with_metadata(header, data, "config", **fields)


def first_weight(header: dict) -> str:
    return sorted(k for k in header if k.startswith("denoiser.") and len(header[k]["shape"]) == 4)[0]


def same_size_pair(header: dict) -> tuple[str, str]:
    by_size: dict[int, list[str]] = {}
    for name, entry in header.items():
        if name != "__metadata__":
            begin, end = entry["data_offsets"]
            by_size.setdefault(end - begin, []).append(name)
    pair = next(sorted(names)[:2] for size, names in sorted(by_size.items()) if size > 0 and len(names) >= 2)
    return pair[0], pair[1]


def truncated(raw, header, data):
    return raw[: len(raw) // 2]


def header_past_end(raw, header, data):
    return struct.pack("<Q", len(raw)) + raw[8:]


def header_over_cap(raw, header, data):
    return struct.pack("<Q", 1 << 40) + raw[8:]


def invalid_json(raw, header, data):
    (length,) = struct.unpack("<Q", raw[:8])
    return raw[:8] + b"{" + b"x" * (length - 1) + raw[8 + length :]


def overlapping_tensors(raw, header, data):
    a, b = same_size_pair(header)
    header[a]["data_offsets"] = list(header[b]["data_offsets"])
    return join(header, data)


def wrong_dtype(raw, header, data):
    header[first_weight(header)]["dtype"] = "I32"  # same width, so only the dtype check can catch it
    return join(header, data)


def missing_tensor(raw, header, data):
    del header[first_weight(header)]
    return join(header, data)


def wrong_shape(raw, header, data):
    entry = header[first_weight(header)]
    entry["shape"] = [entry["shape"][1], entry["shape"][0], *entry["shape"][2:]]  # same element count
    return join(header, data)


def nan_weight(raw, header, data):
    begin, _ = header[first_weight(header)]["data_offsets"]
    patched = bytearray(data)
    patched[begin : begin + 4] = np.array([np.nan], dtype="<f4").tobytes()
    return join(header, bytes(patched))


def wrong_format_version(raw, header, data):
    header["__metadata__"]["format_version"] = "2"
    return join(header, data)


def wrong_metadata_type(raw, header, data):
    return with_metadata(header, data, "schedule", refine_step="half")


def float_integer_config(raw, header, data):
    return with_config(header, data, num_layers=4.4e102)  # far outside any integer type: casting it is undefined


def fractional_metadata_integer(raw, header, data):
    step = json.loads(header["__metadata__"]["schedule"])["refine_step"]
    return with_metadata(header, data, "schedule", refine_step=step + 0.5)  # between two steps: a cast rounds down


def unknown_rotation(raw, header, data):
    return with_config(header, data, rotation_6d="quaternion")


def wrong_noise_spectrum(raw, header, data):
    basis = json.loads(header["__metadata__"]["config"]).get("motion_basis", 0)
    return with_config(header, data, noise_spectrum=[1.0, 0.5] + [0.1] * basis)  # two scales too many


def unknown_config_field(raw, header, data):
    return with_config(header, data, motion_wavelets=8)  # an option this engine does not know and would ignore


def unknown_basis_kind(raw, header, data):
    return with_config(header, data, motion_basis_kind="wavelet")


def too_few_bsplines(raw, header, data):
    return with_config(header, data, motion_basis=3, motion_basis_kind="bspline", noise_spectrum=[])  # needs K >= 4


def too_many_correction_terms(raw, header, data):
    return with_config(header, data, correction_terms=7)  # the golden motion has T = 6 states


def unknown_motion_point(raw, header, data):
    header["__metadata__"]["motion"] = json.dumps({"point": "fingertips", "durations": "retrieval.durations"})
    return join(header, data)


def unknown_motion_field(raw, header, data):
    header["__metadata__"]["motion"] = json.dumps({"a": 1})  # read with defaults, it would switch to the hand
    return join(header, data)


def motion_without_point(raw, header, data):
    header["__metadata__"]["motion"] = json.dumps({"durations": "retrieval.durations"})
    return join(header, data)


def unknown_retrieval_field(raw, header, data):
    return with_metadata(header, data, "retrieval", neighbors=3)  # a misspelt field would be ignored


def unknown_retrieval_rule(raw, header, data):
    return with_metadata(header, data, "retrieval", rule="dtw")


def too_many_neighbours(raw, header, data):
    return with_metadata(header, data, "retrieval", neighbours=9)  # the golden index has J = 8 entries


def pool_not_dividing(raw, header, data):
    return with_metadata(header, data, "retrieval", pool=5)  # the golden feature map is 32 x 32


def missing_pooled_maps(raw, header, data):
    return with_metadata(header, data, "retrieval", pooled_maps="retrieval.maps")


def missing_selftest_neighbours(raw, header, data):
    entry = json.loads(header["__metadata__"]["selftest"])
    del entry["neighbours"]
    header["__metadata__"]["selftest"] = json.dumps(entry)
    return join(header, data)


def with_value(header: dict, data: bytes, name: str, index: int, value: float) -> bytes:
    """The file with element `index` of float32 tensor `name` set to `value`."""
    begin, end = header[name]["data_offsets"]
    values = np.frombuffer(data[begin:end], dtype="<f4").copy()
    values[index] = value
    return join(header, data[:begin] + values.tobytes() + data[end:])


def zero_pixel_std(raw, header, data):
    return with_value(header, data, "retrieval.pixel_std", 5, 0.0)  # a query's cell would divide by zero


def nan_pixel_code(raw, header, data):
    return with_value(header, data, "retrieval.pixel_codes", 7, np.nan)  # that entry's distance could never rank


def missing_pixel_mean(raw, header, data):
    return with_metadata(header, data, "retrieval", pixel_mean="retrieval.mean")


def pixel_pool_of_other_cells(raw, header, data):
    return with_metadata(header, data, "retrieval", pool=4)  # 8 x 8 cells against the stored 16 x 16


def selftest_of_other_rule(raw, header, data):
    return with_metadata(header, data, "selftest", mode="feature-map-mean")


def failed_selftest(raw, header, data):
    begin, end = header["selftest.expected"]["data_offsets"]
    expected = np.frombuffer(data[begin:end], dtype="<f4") + np.float32(0.05)
    return join(header, data[:begin] + expected.astype("<f4").tobytes() + data[end:])


CASES = [truncated, header_past_end, header_over_cap, invalid_json, overlapping_tensors, wrong_dtype, missing_tensor,
         wrong_shape, nan_weight, wrong_format_version, wrong_metadata_type, float_integer_config,
         fractional_metadata_integer, unknown_rotation, wrong_noise_spectrum, unknown_config_field, unknown_basis_kind,
         too_few_bsplines, too_many_correction_terms,
         unknown_motion_point, unknown_motion_field, motion_without_point, unknown_retrieval_field,
         unknown_retrieval_rule, failed_selftest]
MEAN_CASES = [too_many_neighbours, pool_not_dividing, missing_pooled_maps, missing_selftest_neighbours]
PIXELS_CASES = [zero_pixel_std, nan_pixel_code, missing_pixel_mean, pixel_pool_of_other_cells, selftest_of_other_rule]


def main() -> None:
    source, out_dir = Path(sys.argv[1]), Path(sys.argv[2])
    mean_source = Path(sys.argv[3]) if len(sys.argv) > 3 else source
    sources = [(CASES, source), (MEAN_CASES, mean_source)]
    if len(sys.argv) > 4:
        sources.append((PIXELS_CASES, Path(sys.argv[4])))
    out_dir.mkdir(parents=True, exist_ok=True)
    for cases, path in sources:
        raw = path.read_bytes()
        for case in cases:
            header, data = split(raw)
            (out_dir / f"{case.__name__}.safetensors").write_bytes(case(raw, header, data))
    print(f"wrote {sum(len(cases) for cases, _ in sources)} malformed model files to {out_dir}")


if __name__ == "__main__":
    main()

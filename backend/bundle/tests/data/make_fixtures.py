"""Writes the numpy fixtures in this folder (run from here: `python3 make_fixtures.py`).

Every file is written by numpy itself (`np.save` / `np.lib.format.write_array`), so the Rust tests can
check that mnav-bundle reads what numpy writes and writes what numpy writes, byte for byte.
"""

import json
import os

import numpy as np


def save(name, array, version=None):
    if version is None:
        np.save(name, array)
    else:
        with open(name, "wb") as f:
            np.lib.format.write_array(f, array, version=version)


# Arrays mnav-bundle reads and also writes (its writer must reproduce these bytes exactly).
save("f32_2x3.npy", np.array([[1.0, -2.5, 0.0], [np.inf, 3.25, -0.0]], dtype=np.float32))
save("i32_3x4.npy", np.array([[0, 1, 2, 3], [4, 5, 6, 7], [-1, 2147483647, -2147483648, 9]], dtype=np.int32))
save("i32_0x4.npy", np.zeros((0, 4), dtype=np.int32))
save("f32_scalar.npy", np.array(3.5, dtype=np.float32))
save("u8_5.npy", np.array([0, 1, 127, 128, 255], dtype=np.uint8))
save("f32_0x320x3.npy", np.zeros((0, 320, 3), dtype=np.float32))

# Other format versions, read only (the writer emits 1.0 as numpy does).
points = np.arange(12, dtype=np.float32).reshape(2, 2, 3) / 4
save("f32_2x2x3_v2.npy", points, version=(2, 0))
save("f32_2x2x3_v3.npy", points, version=(3, 0))

# Files mnav-bundle must refuse.
save("f32_big_endian.npy", np.array([1.0, 2.0], dtype=">f4"))
save("f32_fortran.npy", np.asfortranarray(np.arange(6, dtype=np.float32).reshape(2, 3)))
save("i64_2x4.npy", np.array([[0, 0, 1, 1], [1, 0, 0, 1]], dtype=np.int64))

# A two-frame 3x2 teach bundle as a Python tool would write it.
os.makedirs("tiny_bundle/pointmaps", exist_ok=True)
os.makedirs("tiny_bundle/conf", exist_ok=True)
os.makedirs("tiny_bundle/matches", exist_ok=True)
with open("tiny_bundle/meta.json", "w") as f:
    json.dump({"version": 1, "width": 3, "height": 2, "frames": 2, "fx": 2.5, "fy": 2.5, "cx": 1.5, "cy": 1.0}, f)
for t in range(2):
    pointmap = np.zeros((2, 3, 3), dtype=np.float32)
    pointmap[..., 0] = np.arange(3)[None, :]
    pointmap[..., 1] = np.arange(2)[:, None]
    pointmap[..., 2] = 1.0 + t
    pointmap[0, 0] = np.nan
    np.save(f"tiny_bundle/pointmaps/{t:06d}.npy", pointmap)
    np.save(f"tiny_bundle/conf/{t:06d}.npy", np.full((2, 3), 1.5 + t, dtype=np.float32))
np.save("tiny_bundle/matches/000000_000001.npy", np.array([[0, 0, 1, 0], [2, 1, 2, 1]], dtype=np.int32))
with open("tiny_bundle/goal.json", "w") as f:
    json.dump({"frame": 1, "pixels": [[2, 1], [1, 1]]}, f)

"""Seed corpora for the fuzz targets: a valid in-memory manifest (matching fuzz_bundle.cc's files),
small PNG/JPEG images (gray, RGB, RGBA, 16-bit, palette, EXIF-rotated JPEG) and small scan files (OBJ,
PLY ascii/binary, STL ascii/binary; first byte = format for fuzz_mesh_read), plus every input a fuzz run
once found (regressions/<corpus>/), so each smoke run replays them. Usage: make_seeds.py OUT_DIR"""
import hashlib
import shutil
import json
import sys
from pathlib import Path

import cv2
import numpy as np

out = Path(sys.argv[1])
(out / "bundle").mkdir(parents=True, exist_ok=True)
(out / "image").mkdir(parents=True, exist_ok=True)
files = {"skull_faces.u32": bytes([0, 0, 0, 0, 1, 0, 0, 0, 2, 0, 0, 0]), "skull_parts.u8": bytes([0, 1, 3]),
         "m.onnx": bytes([8] * 16)}
io = lambda n, d, s: {"name": n, "dtype": d, "shape": s}
model = {"file": "m.onnx", "inputs": [io("x", "float32", ["N", 3])], "outputs": [io("vertices", "float32", ["N", 3, 3])]}
manifest = {
    "schema": "cranio.bundle", "schema_version": 1, "name": "fuzz", "version": "0", "units": "mm",
    "num_skull_vertices": 3, "part_names": ["cranium", "mandible", "upper_teeth", "lower_teeth"],
    "thresholds": {"detection_score": 0.5, "nms_iou": 0.3, "presence": 0.5},
    "files": [{"path": k, "sha256": hashlib.sha256(v).hexdigest(), "bytes": len(v)} for k, v in files.items()],
    "models": {k: model for k in ("detector", "landmarker", "face_fit", "skull_regressor", "skull_decoder")},
    "arrays": {"skull_faces": {"file": "skull_faces.u32", "dtype": "uint32", "shape": [1, 3]},
               "skull_parts": {"file": "skull_parts.u8", "dtype": "uint8", "shape": [3]}},
}
(out / "bundle" / "valid.json").write_text(json.dumps(manifest))
import zipfile  # noqa: E402
with zipfile.ZipFile(out / "bundle" / "valid.zip", "w", zipfile.ZIP_DEFLATED) as z:
    z.writestr("manifest.json", json.dumps(manifest))
    for k, v in files.items():
        z.writestr(k, v)
(out / "bundle" / "small.json").write_text('{"schema": "cranio.bundle", "schema_version": 1}')
rng = np.random.default_rng(0)
img = rng.integers(0, 255, (12, 9, 3), dtype=np.uint8)
cv2.imwrite(str(out / "image" / "rgb.png"), img)
cv2.imwrite(str(out / "image" / "gray.png"), img[:, :, 0])
cv2.imwrite(str(out / "image" / "rgba.png"), np.dstack([img, img[:, :, :1]]))
cv2.imwrite(str(out / "image" / "rgb16.png"), img.astype(np.uint16) * 257)
cv2.imwrite(str(out / "image" / "rgb.jpg"), img)
cv2.imwrite(str(out / "image" / "gray.jpg"), img[:, :, 0])
ok, jpg = cv2.imencode(".jpg", img)
# Insert an APP1 EXIF segment with Orientation = 6 after SOI.
tiff = b"II*\x00\x08\x00\x00\x00\x01\x00\x12\x01\x03\x00\x01\x00\x00\x00\x06\x00\x00\x00\x00\x00\x00\x00"
app1 = b"\xff\xe1" + (len(tiff) + 8).to_bytes(2, "big") + b"Exif\x00\x00" + tiff
(out / "image" / "exif6.jpg").write_bytes(jpg.tobytes()[:2] + app1 + jpg.tobytes()[2:])

# scan files for fuzz_mesh_read: byte 0 selects obj (0), ply (1), stl (2)
import struct  # noqa: E402
(out / "mesh").mkdir(parents=True, exist_ok=True)
(out / "mesh" / "quad.obj").write_bytes(b"\x00v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1/1 2/2 3/3 4/4\nf -1 -2 -3\n")
(out / "mesh" / "ascii.ply").write_bytes(
    b"\x01ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
    b"element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
body = struct.pack("<9f", 0, 0, 0, 1, 0, 0, 0, 1, 0) + struct.pack("<B3i", 3, 0, 1, 2)
(out / "mesh" / "binary.ply").write_bytes(
    b"\x01ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
    b"property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n" + body)
(out / "mesh" / "binary.stl").write_bytes(b"\x02" + b" " * 80 + struct.pack("<I", 1) + struct.pack("<12fH", *([0.0] * 3),
                                          0, 0, 0, 1, 0, 0, 0, 1, 0, 0))
(out / "mesh" / "ascii.stl").write_bytes(b"\x02solid t\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0 0\n"
                                         b"vertex 0 1 0\nendloop\nendfacet\nendsolid t\n")

# ONNX ModelProto bytes for fuzz_bundle's external-data walk (cranio::OnnxExternalData): an initializer kept
# in external data, and one inside an If node's subgraph attribute (protobuf written by hand: no onnx needed).
def field(num, payload):  # length-delimited field
    return bytes([num << 3 | 2, len(payload)]) + payload
tensor = (b"\x08\x01\x10\x01" + field(8, b"w") + field(13, field(1, b"location") + field(2, b"weights.bin"))
          + b"\x70\x01")
(out / "bundle" / "ext.onnx").write_bytes(b"\x08\x08" + field(7, field(5, tensor)))
node = field(5, field(1, b"then_branch") + b"\x20\x05" + field(6, field(5, tensor)))  # AttributeProto.g
(out / "bundle" / "nested.onnx").write_bytes(b"\x08\x08" + field(7, field(1, node)))

for found in sorted((Path(__file__).parent / "regressions").glob("*/*")):
    (out / found.parent.name).mkdir(parents=True, exist_ok=True)
    shutil.copyfile(found, out / found.parent.name / found.name)

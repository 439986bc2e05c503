"""Embed cranio in a few lines: photo in, skull mesh out.

    python examples/python/predict_skull.py PHOTO [OUT.glb] [--bundle PATH]
"""
import argparse

import cranio

ap = argparse.ArgumentParser()
ap.add_argument("photo")
ap.add_argument("out", nargs="?", default="skull.glb")
ap.add_argument("--bundle", default=None, help="bundle dir or .zip (default: the embedded one)")
args = ap.parse_args()

predictor = cranio.Predictor.from_bundle(args.bundle)     # validates the bundle, opens the ONNX sessions
faces = predictor.predict(args.photo)                      # [] when there is no face
if not faces:
    raise SystemExit(f"no face found in {args.photo}")
face = faces[0]
face.skull.save(args.out)                                  # .obj .ply .stl .glb, by extension
print(f"score {face.score:.2f}, {len(face.skull.vertices)} skull vertices -> {args.out}")
print("first skull coefficients:", face.skull_coeffs[:5].round(3).tolist())

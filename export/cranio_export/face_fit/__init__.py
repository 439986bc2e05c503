"""Face fit: 468 image-space landmarks -> face model shape, expression, jaw and weak-perspective pose.

closed_form.py  Procrustes + MAP least squares (the baseline), exportable to ONNX
regressor.py    learned MLP with in-graph normalisation
synthetic.py    synthetic landmark observations of the face model (training / evaluation data)
train.py        trains the regressor, evaluates both, exports the chosen default to face_fit.onnx
export.py       ONNX export with metadata
"""

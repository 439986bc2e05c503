"""MediaPipe vision networks (BlazeFace, Face Mesh) as torch modules and their ONNX export."""

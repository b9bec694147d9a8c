"""Torch-free core: conventions, types, geometry, preprocessing and the ONNX engine."""

"""torch: the SuperFusion network, losses, training loop, ONNX export, quantisation."""

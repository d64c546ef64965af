"""What leaves the service besides checkpoints: metric tables, TensorBoard logs, ONNX policies."""

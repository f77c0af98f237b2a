"""ONNX export of trained policies (needs torch) and the torch-free runtime that serves them."""

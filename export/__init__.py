"""Build-time tools over trained checkpoints (torch): the ONNX exporter, the served OOD score's
calibration and the int8 quantizer. What they write is served by `dmgdp_runtime`."""

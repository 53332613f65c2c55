"""The robot runtime: ONNX Runtime sessions (the accelerator), the 4-thread pipeline, the schedule of eqs. 2-4."""

"""Exported ONNX models for runtime tests (owner: the export stage)."""

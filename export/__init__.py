"""imloc.export: torch side. Matchers and retrieval nets to ONNX, padded convolutions, parity checks."""

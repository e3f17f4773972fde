"""imloc.runtime: torch-free localization: ONNX models, retrieval, matching, lifting, LO-RANSAC."""

"""Torch architectures, one model per file, loading the official checkpoint layouts."""

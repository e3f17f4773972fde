"""Absolute pose: minimal solvers (P3P, gP3P) apart from the robust LO-RANSAC loop and its backends."""

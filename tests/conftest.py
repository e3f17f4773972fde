"""Shared fixtures. Each fixtures module has one owner; add fixtures there, not here."""

pytest_plugins = ["fixtures_data", "fixtures_models", "fixtures_room"]

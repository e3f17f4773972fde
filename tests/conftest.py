"""Shared fixtures. Each fixtures module has one owner; add fixtures there, not here."""

import os

import pytest

pytest_plugins = ["fixtures_data", "fixtures_models", "fixtures_room"]


@pytest.fixture(scope="session", autouse=True)
def feature_cache(tmp_path_factory):
    """Map-side features the runtime persists (runtime.feature_store) go to this session's folder, not to the user's
    cache (tests of the store set their own)."""
    before = os.environ.get("IMLOC_FEATURE_CACHE")
    os.environ["IMLOC_FEATURE_CACHE"] = str(tmp_path_factory.mktemp("features"))
    yield
    if before is None:
        os.environ.pop("IMLOC_FEATURE_CACHE", None)
    else:
        os.environ["IMLOC_FEATURE_CACHE"] = before


def pytest_collection_modifyitems(config, items):
    """`gpu` tests need onnxruntime's CUDA provider: without it they are left out (not skipped), and said so."""
    import onnxruntime

    if "CUDAExecutionProvider" in onnxruntime.get_available_providers():
        return
    gpu = [item for item in items if item.get_closest_marker("gpu")]
    if gpu:
        items[:] = [item for item in items if not item.get_closest_marker("gpu")]
        config.hook.pytest_deselected(items=gpu)
        config._imloc_gpu_left_out = len(gpu)


def pytest_terminal_summary(terminalreporter, config):
    n = getattr(config, "_imloc_gpu_left_out", 0)
    if n:
        terminalreporter.write_line(f"{n} gpu tests left out: this onnxruntime has no CUDA provider "
                                    "(.ci/gpu runs them)")

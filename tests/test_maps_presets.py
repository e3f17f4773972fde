"""Presets, size parsing and the byte-budget solver."""

from dataclasses import replace

import pytest
from imloc.core.errors import InputError
from imloc.maps import builder, presets
from imloc.maps.presets import MapSettings, parse_size
from imloc.runtime.mapfile.reader import open_map
from maps_testdata import make_frames


def test_presets_match_the_method():
    assert presets.preset("full") == MapSettings(560, 90, 560, 8, 1)
    assert presets.preset("micro") == MapSettings(420, 30, 70, 8, 1)
    assert presets.preset("nano") == MapSettings(420, 30, 70, 8, 8)
    with pytest.raises(InputError, match="unknown preset"):
        presets.preset("huge")


@pytest.mark.parametrize(
    "text, size", [("2MB", 2_000_000), ("500KB", 500_000), ("1.5MiB", 1_572_864), ("4096", 4096), ("3 kib", 3072)]
)
def test_parse_size(text, size):
    assert parse_size(text) == size


@pytest.mark.parametrize("text", ["", "MB", "2XB", "-1MB", "0", "1e3"])
def test_parse_size_rejects(text):
    with pytest.raises(InputError):
        parse_size(text)


def test_ladder_follows_the_trade_offs():
    ladder = presets.budget_ladder()
    assert ladder[0] == presets.preset("full")
    # depth resolution goes down first, with RGB untouched...
    first_rgb_change = next(i for i, s in enumerate(ladder) if (s.rgb_size, s.quality) != (560, 90))
    assert all(s.depth_size < 560 for s in ladder[1:first_rgb_change])
    # ...and frames are dropped only after everything else reached micro.
    first_drop = next(i for i, s in enumerate(ladder) if s.stride > 1)
    assert ladder[first_drop - 1] == replace(presets.preset("micro"), rgb_size=280)  # frames go last, below micro
    assert presets.preset("micro") in ladder[:first_drop]
    assert all(s.stride > 1 for s in ladder[first_drop:])
    assert len(set(ladder)) == len(ladder)


@pytest.fixture(scope="module")
def frames():
    return make_frames(12, width=320, height=240, seed=5)


def test_budget_fits(tmp_path, frames):
    full = builder.pack(frames, tmp_path / "full.imloc", presets.preset("full"), workers=1, progress=False)
    budget = int(0.5 * full.num_bytes)
    logs = []
    res = builder.pack_to_budget(frames, tmp_path / "b.imloc", budget, workers=1, progress=False, log=logs.append)
    assert res.num_bytes == (tmp_path / "b.imloc").stat().st_size <= budget
    assert res.settings != presets.preset("full") and res.settings.stride == 1
    assert any("chose" in line for line in logs)
    with open_map(res.path) as m:
        m.verify(decode=True)
        assert m.preset == "budget" and m.settings["budget_bytes"] == budget
        assert m.settings["depth_size"] == res.settings.depth_size


def test_budget_drops_frames_only_when_needed(tmp_path, frames):
    micro = builder.pack(frames, tmp_path / "micro.imloc", presets.preset("micro"), workers=1, progress=False)
    res = builder.pack_to_budget(frames, tmp_path / "b.imloc", int(0.6 * micro.num_bytes), workers=1, progress=False,
                                 log=lambda s: None)  # fmt: skip
    assert res.settings.stride > 1 and res.num_images < len(frames)
    assert res.num_bytes <= int(0.6 * micro.num_bytes)


def test_budget_retries_one_rung_down_when_the_estimate_was_low(tmp_path, frames, monkeypatch):
    monkeypatch.setattr(presets.BudgetEstimator, "total", lambda self, s: 0)  # estimates everything fits
    full = builder.pack(frames, tmp_path / "full.imloc", presets.preset("full"), workers=1, progress=False)
    logs = []
    res = builder.pack_to_budget(frames, tmp_path / "b.imloc", int(0.8 * full.num_bytes), workers=1, progress=False,
                                 log=logs.append)  # fmt: skip
    assert res.num_bytes <= int(0.8 * full.num_bytes)
    assert sum("over budget" in line for line in logs) >= 1


def test_budget_refuses_impossible(tmp_path, frames):
    (tmp_path / "b.imloc").write_bytes(b"keep me")
    with pytest.raises(InputError, match="cannot fit"):
        builder.pack_to_budget(frames, tmp_path / "b.imloc", 2000, workers=1, progress=False, log=lambda s: None)
    assert (tmp_path / "b.imloc").read_bytes() == b"keep me"

"""Fuzzing the loader: every mutation of a real small map either fails with MapFormatError or
opens and verifies to exactly the original content (mutations in padding are harmless)."""

import numpy as np
import pytest
from imloc.core.errors import MapFormatError
from imloc.maps import builder
from imloc.maps.presets import MapSettings
from imloc.maps.writer import add_descriptor_set
from imloc.runtime.mapfile.format import RECORD
from imloc.runtime.mapfile.reader import open_map
from maps_testdata import make_frames, rewrite_toc


@pytest.fixture(scope="module")
def original(tmp_path_factory):
    path = tmp_path_factory.mktemp("fuzz") / "orig.imloc"
    builder.pack(make_frames(4, seed=11), path, MapSettings(24, 70, 12), {"preset": "fuzz"}, workers=1, progress=False)
    add_descriptor_set(path, "g", np.random.default_rng(0).normal(size=(4, 8)), {"model": "x"})
    return path.read_bytes(), content(path)


def content(path):
    """Everything a map says, decoded and verified (raises MapFormatError on any problem)."""
    with open_map(path) as m:
        m.verify(decode=True)
        images = [(im.name, im.camera, im.R.tobytes(), im.t.tobytes(), im.rgb_size, im.depth_size) for im in m.images]
        pixels = [(m.rgb(i).tobytes(), m.depth(i).tobytes()) for i in range(len(m))]
        desc = {n: m.descriptors(n).tobytes() for n in m.descriptor_sets}
        return images, pixels, desc, m.meta


def mutate_bytes(data: bytes, rng: np.random.Generator) -> bytes:
    b = bytearray(data)
    kind = rng.integers(4)
    if kind == 0:  # flip 1-4 random bytes
        for pos in rng.integers(0, len(b), rng.integers(1, 5)):
            b[pos] ^= int(rng.integers(1, 256))
    elif kind == 1:  # insert random bytes
        pos = int(rng.integers(0, len(b) + 1))
        b[pos:pos] = rng.integers(0, 256, rng.integers(1, 17), dtype=np.uint8).tobytes()
    elif kind == 2:  # delete a span
        pos = int(rng.integers(0, len(b)))
        del b[pos : pos + int(rng.integers(1, 17))]
    else:  # truncate
        del b[int(rng.integers(0, len(b))) :]
    return bytes(b)


def test_random_byte_mutations(original, tmp_path):
    data, expected = original
    rng = np.random.default_rng(1234)
    path = tmp_path / "m.imloc"
    outcomes = {"rejected": 0, "harmless": 0}
    for _ in range(400):
        path.write_bytes(mutate_bytes(data, rng))
        try:
            got = content(path)
        except MapFormatError:
            outcomes["rejected"] += 1
            continue
        assert got == expected  # opened: then nothing meaningful was hit
        outcomes["harmless"] += 1
    assert outcomes["rejected"] > 300


RECORD_FIELDS = [name for name in RECORD.names if name != "reserved"]


def edit_field(rng):
    field = RECORD_FIELDS[rng.integers(len(RECORD_FIELDS))]
    shape = RECORD[field].shape
    special = [0, 1, -1, 2**31, 2**32 - 1, 2**63, 2**64 - 1, 7, 255]

    def edit(records):
        r = records[int(rng.integers(len(records)))]
        kind = RECORD[field].base.kind
        if kind == "f":
            vals = rng.choice([np.nan, np.inf, -1e300, 0.0, -3.0, 1e9], size=shape or None)
        else:
            info = np.iinfo(RECORD[field].base)
            vals = np.array([v for v in special if info.min <= v <= info.max])
            vals = rng.choice(np.concatenate([vals, rng.integers(0, min(info.max, 2**62), 3)]), size=shape or None)
        with np.errstate(invalid="ignore"):  # out-of-range casts are part of the fuzzing
            r[field] = vals
        return records

    return edit


def test_toc_field_edits_behind_valid_checksums(original, tmp_path):
    """A buggy or hostile writer with correct checksums: validation alone must catch bad fields."""
    data, _ = original
    rng = np.random.default_rng(99)
    path = tmp_path / "m.imloc"
    rejected = 0
    for _ in range(300):
        path.write_bytes(data)
        if rng.random() < 0.8:
            rewrite_toc(path, edit_records=edit_field(rng))
        else:
            rewrite_toc(path, edit_meta=lambda m: mutate_bytes(m, rng))
        try:
            content(path)  # may legitimately succeed (e.g. an edited but valid pose or size that decodes)
        except MapFormatError:
            rejected += 1
    assert rejected > 150

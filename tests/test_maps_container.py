"""The map container: round trip, lazy open, incremental edits, atomic writes, malformed files."""

import os
import signal
import subprocess
import sys
import textwrap
import time
import tracemalloc

import numpy as np
import pytest
from imloc.core.errors import InputError, MapFormatError
from imloc.maps import builder, codecs
from imloc.maps.presets import MapSettings
from imloc.maps.writer import MapWriter, add_descriptor_set, remove_descriptor_set
from imloc.runtime.mapfile import codecs as decoding
from imloc.runtime.mapfile.codecs import decode_rgb, dequantize_depth
from imloc.runtime.mapfile.format import HEADER, RECORD, RECORD_V1, VALIDATE_CHUNK, digest
from imloc.runtime.mapfile.reader import open_map
from maps_testdata import make_frames, rewrite_toc

SMALL = MapSettings(rgb_size=32, quality=80, depth_size=16)


@pytest.fixture(scope="module")
def frames():
    return make_frames(6)


@pytest.fixture
def small_map(tmp_path, frames):
    path = tmp_path / "scene.imloc"
    builder.pack(frames, path, SMALL, {"preset": "test"}, workers=1, progress=False)
    return path


def test_round_trip(small_map, frames):
    with open_map(small_map) as m:
        assert len(m) == m.num_images == 6 and m.preset == "test"
        assert m.settings["rgb_size"] == 32 and m.settings["depth_size"] == 16
        for i, f in enumerate(sorted(frames, key=lambda f: f.name)):
            im = m.images[i]
            assert im.name == f.name and m.index(f.name) == i
            assert im.camera == f.camera
            assert np.allclose(im.R, f.R, atol=1e-12) and np.array_equal(im.t, f.t)
            assert im.rgb_size == (32, 24) and im.depth_size == (16, 12)
            rgb = m.rgb(i)
            expected = decode_rgb(codecs.encode_rgb(codecs.resize_rgb(f.image, 32), 80), 32, 24)
            assert np.array_equal(rgb, expected)
            small = codecs.resize_depth(f.depth, 16, 12)
            depth = m.depth(f.name)
            assert np.array_equal(depth > 0, small > 0) and (depth > 0).mean() > 0.3
            rel = np.abs(depth[small > 0] - small[small > 0]) / small[small > 0]
            lo, hi = m.images[i].depth_range
            assert rel.max() <= (np.exp(np.log(hi / lo) / 254 / 2) - 1) * 1.001 < 0.014
            assert m.rgb_camera(i) == f.camera.scaled(32, 24)
            assert m.depth_camera(f.name) == f.camera.scaled(16, 12)
        m.verify(decode=True)
        b = m.byte_counts()
        assert b["rgb"] + b["depth"] + b["descriptors"] + b["metadata"] == b["total"] == small_map.stat().st_size


def test_seven_bit_depth(tmp_path, frames):
    path = tmp_path / "seven.imloc"
    builder.pack(frames, path, MapSettings(32, 80, 16, depth_bits=7), workers=1, progress=False)
    with open_map(path) as m:
        f = next(f for f in frames if f.name == m.names[0])
        small = codecs.resize_depth(f.depth, 16, 12)
        depth = m.depth(0)
        assert m.images[0].depth_bits == 7
        lo, hi = m.images[0].depth_range
        assert (lo, hi) == codecs.depth_range_of(small)  # the image's own range, stored in its record
        rel = np.abs(depth[small > 0] - small[small > 0]) / small[small > 0]
        half_step = np.exp(np.log(hi / lo) / 126 / 2) - 1  # 7 bits: 127 codes over the image's range
        assert 0.5 * half_step < rel.max() <= half_step * 1.001
        assert half_step < 0.5 * (np.exp(np.log(128 / 0.25) / 254 / 2) - 1)  # finer than 8 bits over 0.25-128 m


def test_fixed_depth_range_reproduces_version_1_codes(tmp_path, frames):
    path = tmp_path / "fixed.imloc"
    builder.pack(frames, path, MapSettings(32, 80, 16, depth_range="fixed"), workers=1, progress=False)
    with open_map(path) as m:
        f = next(f for f in frames if f.name == m.names[0])
        small = codecs.resize_depth(f.depth, 16, 12)
        assert m.images[0].depth_range == codecs.LEGACY_DEPTH_RANGE
        assert np.array_equal(m.depth(0), dequantize_depth(codecs.quantize_depth(small, 8), 8))


def test_reads_format_version_1(tmp_path, frames):
    """A version 1 file (no depth range in the records, codes over 0.25-128 m) opens and decodes as before."""
    v2 = tmp_path / "v2.imloc"
    builder.pack(frames, v2, MapSettings(32, 80, 16, depth_range="fixed"), workers=1, progress=False)
    v1 = tmp_path / "v1.imloc"
    write_version_1(v2, v1)
    with open_map(v1) as old, open_map(v2) as new:
        assert old.version == 1 and new.version == 2
        old.verify(decode=True)
        for i in range(len(new)):
            assert np.array_equal(old.depth(i), new.depth(i)) and np.array_equal(old.rgb(i), new.rgb(i))
            assert old.images[i].depth_range == codecs.LEGACY_DEPTH_RANGE
        # editing a version 1 map writes version 2 with the legacy range: same depths
        add_descriptor_set(v1, "d", np.ones((len(old), 4)))
    with open_map(v1) as edited, open_map(v2) as new:
        assert edited.version == 2 and np.array_equal(edited.depth(0), new.depth(0))


def write_version_1(src, dst):
    """Rewrite a version 2 map as version 1: drop the records' depth range, fix sizes and checksums."""
    import struct
    import zlib
    from pathlib import Path

    data = bytearray(Path(src).read_bytes())
    fields = list(HEADER.unpack(bytes(data[: HEADER.size])))
    n, toc_offset, records_size = fields[3], fields[4], fields[5]
    records = np.frombuffer(bytes(data[toc_offset : toc_offset + records_size]), RECORD)
    old = np.zeros(n, RECORD_V1)
    for name in RECORD_V1.names:
        old[name] = records[name]
    rest = bytes(data[toc_offset + records_size :])
    toc = old.tobytes() + rest
    fields[1], fields[5], fields[8], fields[10] = 1, old.nbytes, RECORD_V1.itemsize, digest(toc)
    head = HEADER.pack(*fields)
    head = head[:-4] + struct.pack("<I", zlib.crc32(head[:-4]))
    Path(dst).write_bytes(head + bytes(data[HEADER.size : toc_offset]) + toc)


def test_images_without_depth(tmp_path):
    path = tmp_path / "nodepth.imloc"
    builder.pack(make_frames(2, depth=False), path, SMALL, workers=1, progress=False, require_depth=False)
    with open_map(path) as m:
        assert m.depth(0) is None and m.depth_camera(0) is None and m.images[1].depth_size is None
        m.verify(decode=True)


def test_open_is_lazy(small_map, monkeypatch):
    calls = []
    monkeypatch.setattr(decoding, "decode_rgb", lambda *a: calls.append("rgb"))
    monkeypatch.setattr(decoding, "decode_depth", lambda *a: calls.append("depth"))
    with open_map(small_map) as m:
        _ = m.images[3], m.rgb_camera(2), m.names
        assert calls == []
        m.rgb(1)
        m.depth(1)
        assert calls == ["rgb", "depth"]


def test_open_memory_does_not_grow_with_blob_bytes(tmp_path, frames):
    """Same images, blobs padded 64x (big RGB): opening costs the same, because only the TOC is read."""
    paths = []
    for k, pad in enumerate((1, 64)):
        w = MapWriter(tmp_path / f"m{k}.imloc")
        for f in frames:
            enc = builder.encode_arrays(f.name, f.camera, f.R, f.t, f.image, f.depth, SMALL)
            enc.rgb = enc.rgb * pad  # not decodable, but open never decodes
            w.add_image(enc)
        paths.append(w.commit())
    peaks = []
    for p in paths:
        tracemalloc.start()
        with open_map(p) as m:
            m.images[0]
        peaks.append(tracemalloc.get_traced_memory()[1])
        tracemalloc.stop()
    assert paths[1].stat().st_size > 20 * paths[0].stat().st_size
    assert peaks[1] < 1.5 * peaks[0] + 4096


def test_open_memory_is_flat_in_image_count(tmp_path, frames):
    f = frames[0]
    enc = builder.encode_arrays(f.name, f.camera, f.R, f.t, f.image, f.depth, SMALL)
    peaks = []
    for n in (VALIDATE_CHUNK, 4 * VALIDATE_CHUNK):  # flat once records are validated a chunk at a time
        w = MapWriter(tmp_path / f"n{n}.imloc")
        for i in range(n):
            enc.name = f"img{i:05d}"
            w.add_image(enc)
        path = w.commit()
        tracemalloc.start()
        with open_map(path) as m:
            assert len(m) == n
        peaks.append(tracemalloc.get_traced_memory()[1])
        tracemalloc.stop()
    assert peaks[1] < 1.3 * peaks[0]


def test_incremental_add_remove_copies_bytes(small_map, frames):
    with open_map(small_map) as m:
        before = {n: (m.rgb_bytes(n), m.depth_bytes(n)) for n in m.names}
    w = MapWriter.edit(small_map)
    w.remove_image("seq/frame-0002")
    extra = make_frames(1, seed=9)[0]
    extra.name = "extra/one"
    w.add_image(builder.encode_frame(extra, SMALL))
    w.commit()
    with open_map(small_map) as m:
        assert m.names == [n for n in before if n != "seq/frame-0002"] + ["extra/one"]
        for n in before:
            if n != "seq/frame-0002":
                assert (m.rgb_bytes(n), m.depth_bytes(n)) == before[n]  # copied, not re-encoded
        m.verify(decode=True)
    with pytest.raises(InputError, match="already has"):
        MapWriter.edit(small_map).add_image(builder.encode_frame(extra, SMALL))
    with pytest.raises(InputError, match="no image"):
        MapWriter.edit(small_map).remove_image("nope")


def test_descriptor_sets_follow_images(small_map):
    rng = np.random.default_rng(0)
    g = rng.normal(size=(6, 16)).astype(np.float32)
    with open_map(small_map) as m:
        rgb_before = [m.rgb_bytes(i) for i in range(len(m))]
    add_descriptor_set(small_map, "netvlad", g, {"model": "test"})
    add_descriptor_set(small_map, "other", g[:, :4])
    with open_map(small_map) as m:
        assert m.descriptor_sets == ["netvlad", "other"]
        assert np.allclose(m.descriptors("netvlad"), g.astype(np.float16).astype(np.float32))
        assert m.descriptor_info("netvlad") == {"model": "test"}
        assert [m.rgb_bytes(i) for i in range(len(m))] == rgb_before
        assert m.byte_counts()["descriptors"] == 6 * 16 * 2 + 6 * 4 * 2
        names = m.names
    w = MapWriter.edit(small_map)
    w.remove_image(names[1])
    extra = make_frames(1, seed=5)[0]
    extra.name = "zz"
    with pytest.raises(InputError, match="needs descriptors"):
        w.add_image(builder.encode_frame(extra, SMALL))
    w.add_image(builder.encode_frame(extra, SMALL), {"netvlad": np.ones(16), "other": np.zeros(4)})
    w.commit()
    with open_map(small_map) as m:
        d = m.descriptors("netvlad")
        assert d.shape == (6, 16)
        assert np.allclose(d[:5], np.delete(g, 1, 0).astype(np.float16)) and np.all(d[5] == 1)
    remove_descriptor_set(small_map, "other")
    with open_map(small_map) as m:
        assert m.descriptor_sets == ["netvlad"]
        with pytest.raises(InputError, match="no descriptor set"):
            m.descriptors("other")


def test_deterministic_across_workers(tmp_path):
    frames = make_frames(9, seed=3)
    a, b = tmp_path / "a.imloc", tmp_path / "b.imloc"
    builder.pack(frames, a, SMALL, {"preset": "x"}, workers=1, progress=False)
    builder.pack(list(reversed(frames)), b, SMALL, {"preset": "x"}, workers=2, progress=False)
    assert a.read_bytes() == b.read_bytes()


# The crash is injected here, not in the product: the writer's progress callback ends the process once
# `exit_at` bytes of the temporary file are written, or sleeps `sleep_s` after each blob (for a kill).
WRITER = textwrap.dedent(
    """
    import os, sys, time
    sys.path.insert(0, {tests!r})
    from maps_testdata import make_frames
    from imloc.maps import builder
    from imloc.maps.presets import MapSettings
    from imloc.maps.writer import MapWriter

    def on_write(written, exit_at={exit_at!r}, sleep_s={sleep_s!r}):
        if exit_at is not None and written >= exit_at:
            os._exit(86)
        time.sleep(sleep_s)

    commit = MapWriter.commit
    MapWriter.commit = lambda self, on_write_=None: commit(self, on_write)
    builder.pack(make_frames(8, seed=7), {path!r}, MapSettings(32, 80, 16), workers=1, progress=False)
    """
)


def run_writer(path, exit_at=None, sleep_s=0.0, wait_for_kill=False):
    code = WRITER.format(tests=os.path.dirname(__file__), path=str(path), exit_at=exit_at, sleep_s=sleep_s)
    proc = subprocess.Popen([sys.executable, "-c", code])
    if wait_for_kill:
        deadline = time.time() + 60
        # Kill once a partly written temporary file exists beside the map.
        while time.time() < deadline and not any(p.name.endswith(".tmp") and p.stat().st_size > 2000
                                                 for p in path.parent.iterdir()):  # fmt: skip
            time.sleep(0.02)
        proc.send_signal(signal.SIGKILL)
    return proc.wait(timeout=60)


@pytest.mark.parametrize("how", ["exit", "kill"])
def test_crash_mid_write_keeps_old_map(small_map, how):
    old = small_map.read_bytes()
    if how == "exit":
        rc = run_writer(small_map, exit_at=3000)
        assert rc == 86
    else:
        rc = run_writer(small_map, sleep_s=0.2, wait_for_kill=True)
        assert rc == -signal.SIGKILL
    assert small_map.read_bytes() == old
    with open_map(small_map) as m:
        m.verify(decode=True)
    # Without a crash the same writer replaces the map.
    assert run_writer(small_map) == 0
    with open_map(small_map) as m:
        assert len(m) == 8


def test_failed_pack_leaves_existing_map(small_map, frames):
    old = small_map.read_bytes()

    def boom(staging):
        raise InputError("descriptor model failed")

    with pytest.raises(InputError, match="descriptor model failed"):
        builder.pack(frames, small_map, SMALL, workers=1, progress=False, finalize=boom)
    assert small_map.read_bytes() == old
    assert [p.name for p in small_map.parent.iterdir()] == [small_map.name]  # no staging left behind


def corrupt(path, offset, value=None):
    data = bytearray(path.read_bytes())
    data[offset] = (data[offset] ^ 0xFF) if value is None else value
    path.write_bytes(bytes(data))


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda p: corrupt(p, 0), "not an imloc map"),
        (lambda p: corrupt(p, 9), "header checksum"),
        (lambda p: p.write_bytes(p.read_bytes()[:-10]), "truncated"),
        (lambda p: p.write_bytes(p.read_bytes() + b"\0"), "TOC ends"),
        (lambda p: p.write_bytes(p.read_bytes()[:50]), "too short"),
        (lambda p: p.write_bytes(b""), "too short"),
        (lambda p: corrupt(p, p.stat().st_size - 3), "TOC checksum"),
    ],
)
def test_malformed_files_are_rejected(small_map, mutate, message):
    mutate(small_map)
    with pytest.raises(MapFormatError, match=message):
        open_map(small_map)


def test_unknown_version(small_map):
    import struct
    import zlib

    data = bytearray(small_map.read_bytes())
    data[8:12] = struct.pack("<I", 99)
    data[92:96] = struct.pack("<I", zlib.crc32(bytes(data[:92])))
    small_map.write_bytes(bytes(data))
    with pytest.raises(MapFormatError, match="unsupported format version 99"):
        open_map(small_map)


def test_blob_checksum_checked_on_read(small_map):
    with open_map(small_map) as m:
        rec = m.records[2].copy()
    corrupt(small_map, int(rec["rgb_offset"]) + 5)
    with open_map(small_map) as m:  # open reads no blob...
        m.rgb(1)
        with pytest.raises(MapFormatError, match="checksum mismatch in RGB of image 2"):
            m.rgb(2)
        with pytest.raises(MapFormatError, match="checksum"):
            m.verify()


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda r: _set(r, "rgb_offset", 10**12), "outside"),
        (lambda r: _set(r, "rgb_nbytes", 10**9), "outside|past"),
        (lambda r: _set(r, "rgb_width", 100000), "sizes"),
        (lambda r: _set(r, "camera_model", 42), "camera model"),
        (lambda r: _set(r, "depth_bits", 3), "depth bits"),
        (lambda r: _set(r, "name_size", 10**6), "name"),
        (lambda r: _set(r, "qvec", [2, 0, 0, 0]), "unit quaternions"),
        (lambda r: _set(r, "tvec", [np.nan, 0, 0]), "non-finite"),
        (lambda r: _set(r, "has_depth", 7), "has_depth"),
        (lambda r: _set(_set(r, "rgb_width", 16000), "rgb_height", 16000), "too large for their blob"),
    ],
)
def test_bad_toc_fields_are_rejected(small_map, edit, message):
    rewrite_toc(small_map, edit_records=edit)
    with pytest.raises(MapFormatError, match=message):
        open_map(small_map)


def _set(records, field, value):
    records[1][field] = value
    return records


@pytest.mark.parametrize(
    "meta, message",
    [
        (b"{not json", "not valid UTF-8 JSON"),
        (b"\xff\xfe", "not valid UTF-8"),
        (b"[]", "JSON object"),
        (b'{"preset": 1, "settings": {}, "created": {}, "descriptor_sets": {}}', "preset"),
        (b'{"preset": null, "settings": {}, "created": {}, "descriptor_sets": {"a": {"dim": "x"}}}', "dim"),
    ],
)
def test_bad_metadata_is_rejected(small_map, meta, message):
    rewrite_toc(small_map, edit_meta=lambda _: meta)
    with pytest.raises(MapFormatError, match=message):
        open_map(small_map)


def test_bad_camera_is_a_map_format_error(small_map):
    rewrite_toc(small_map, edit_records=lambda r: _set(r, "camera_params", [-5, 1, 1, 1, 0, 0, 0, 0]))
    with open_map(small_map) as m:
        m.images[0]
        with pytest.raises(MapFormatError, match="invalid camera"):
            m.images[1]
        with pytest.raises(MapFormatError):
            m.verify()


def test_missing_and_folder_paths(tmp_path):
    with pytest.raises(MapFormatError, match="no such map"):
        open_map(tmp_path / "nope.imloc")
    with pytest.raises(MapFormatError, match="directory"):
        open_map(tmp_path)


def test_pack_pool_not_forked_once_torch_is_loaded():
    """A fork pool in a process that has loaded torch hangs; the builder must encode in-process then."""
    import subprocess
    import sys

    code = (
        "import sys, types; sys.modules['torch'] = types.ModuleType('torch');"
        "from imloc.core.parallel import fork_pool_is_safe; print(fork_pool_is_safe())"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
    out = subprocess.run(
        [sys.executable, "-c", "from imloc.core.parallel import fork_pool_is_safe; print(fork_pool_is_safe())"],
        capture_output=True, text=True, check=True,
    )
    assert out.stdout.strip() == "True"


def test_pack_pool_not_forked_once_an_onnx_session_is_open(tmp_path):
    """Same for ONNX Runtime: its thread pools do not survive a fork either."""
    import subprocess
    import sys

    import onnx
    from onnx import TensorProto, helper

    graph = helper.make_graph([helper.make_node("Relu", ["x"], ["y"])], "g",
                              [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1])])
    path = tmp_path / "relu.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), str(path))
    code = (
        "import sys; from imloc.core.parallel import fork_pool_is_safe; print(fork_pool_is_safe());"
        "from imloc.runtime.sessions import OnnxModel; OnnxModel(sys.argv[1], threads=1);"
        "print(fork_pool_is_safe())"
    )
    out = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["True", "False"]

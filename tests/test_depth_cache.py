"""The depth-result cache: what a killed writer leaves behind is never a result and does not pile up."""

import os
import time

import numpy as np
from imloc.core.atomic import create_temp
from imloc.maps.depth.cache import STALE_TEMP_S, remove_stale_temporaries, save_npz


def test_stale_temporaries_are_removed_and_young_ones_kept(tmp_path):
    result = tmp_path / "frame-0001.0123456789ab.npz"
    save_npz(result, {"depth": np.ones((2, 2), np.float32)})
    # two writers SIGKILLed mid-write: one long ago, one that may still be running
    fd, old = create_temp(tmp_path / "frame-0002.ba9876543210.npz", suffix=".npz")
    os.close(fd)
    fd, young = create_temp(tmp_path / "frame-0003.ba9876543210.npz", suffix=".npz")
    os.close(fd)
    past = time.time() - STALE_TEMP_S - 60
    os.utime(old, (past, past))
    os.utime(result, (past, past))  # an old finished result stays: it is not a temporary
    assert remove_stale_temporaries(tmp_path) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([result.name, young.name])
    assert remove_stale_temporaries(tmp_path / "missing") == 0

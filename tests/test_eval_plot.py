"""`imloc plot cdf`: the error curves and the PNG."""

import cv2
import numpy as np
from imloc.core.geometry import camera_center
from imloc.maps.readers import read_dataset
from imloc.tools.cli import main
from imloc.tools.cmd_plot import _cdf
from imloc.tools.evaluation.results import write_results


def test_cdf_counts_missing_as_never_localized():
    x, y = _cdf(np.array([2.0, 1.0, np.inf]), 3)
    assert x[0] == 0 and y[0] == 0
    assert y.max() == 2 / 3
    # the curve steps up at each error value
    assert np.interp(1.5, x, y) == 1 / 3
    x, y = _cdf(np.array([np.inf]), 1)
    assert y.max() == 0


def test_plot_cdf_png(seven_scenes, tmp_path, capsys):
    ds = read_dataset(seven_scenes, "7scenes", "s25")
    centres = np.array([camera_center(f.R, f.t) for f in ds.mapping])
    nearest = {}
    for q in ds.queries:
        m = ds.mapping[int(np.argmin(np.linalg.norm(centres - camera_center(q.R, q.t), axis=1)))]
        nearest[q.name] = (m.R, m.t)
    write_results(tmp_path / "a.txt", nearest)
    write_results(tmp_path / "b.txt", dict(list(nearest.items())[::2]))
    out = tmp_path / "plots" / "cdf.png"
    argv = ["plot", "cdf", str(tmp_path / "a.txt"), str(tmp_path / "b.txt"), "--dataset", str(seven_scenes)]
    assert main([*argv, "--split", "s25", "--out", str(out)]) == 0
    image = cv2.imread(str(out))
    assert image is not None and image.shape[0] > 300 and image.shape[1] > 600
    assert image.std() > 10  # something was drawn

    capsys.readouterr()
    assert main([*argv, "--split", "s25", "--labels", "only-one", "--out", str(out)]) == 2
    assert "--labels gives 1 labels for 2 results files" in capsys.readouterr().err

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


def test_plot_sweep_draws_one_line_per_ablation(tmp_path, capsys):
    """`imloc plot sweep`: each ablation JSON a line over the swept key, relative to its best; a label count that
    does not match the inputs is a one-line error."""
    import json

    import cv2
    from imloc.tools.cli import main

    paths = []
    for k, medians in enumerate(([0.02, 0.01, 0.03], [0.2, 0.4, None])):
        rows = [{"name": f"w{w}", "config": {"matching": {"max_size": w}}, "median_trans_m": m, "match_s": 0.1 * w}
                for w, m in zip((512, 768, 1024), medians)]
        rows.append({"name": "default", "config": {}, "median_trans_m": 0.05, "match_s": 1.0})  # no key: left out
        paths.append(tmp_path / f"a{k}.json")
        paths[-1].write_text(json.dumps({"dataset": f"set{k}", "preset": "micro", "variants": rows}))
    out = tmp_path / "sweep.png"
    assert main(["plot", "sweep", *map(str, paths), "--key", "matching.max_size", "--out", str(out)]) == 0
    image = cv2.imread(str(out))
    assert image is not None and image.shape[1] > 600 and image.std() > 10
    assert main(["plot", "sweep", *map(str, paths), "--key", "matching.max_size", "--labels", "one",
                 "--out", str(tmp_path / "b.png")]) == 2
    assert "--labels gives 1 labels for 2 inputs" in capsys.readouterr().err


def test_sweep_lines_are_relative_to_the_best():
    from imloc.tools.plot_sweep import sweep_lines

    report = {"variants": [{"config": {"k": 2}, "median_trans_m": 0.4, "match_s": 2.0},
                           {"config": {"k": 1}, "median_trans_m": 0.2, "match_s": 1.0},
                           {"config": {}, "median_trans_m": 0.1}]}
    assert sweep_lines(report, "k") == ([1.0, 2.0], [1.0, 2.0], [1.0, 2.0])

"""Probe: final Cauchy scale from the inliers' own residuals (scale = C x median residual, px), not a fixed
fraction of the threshold. argv: C JSON_OUT then bench ablation args."""
import sys

import numpy as np
from imloc.runtime.pose import numpy_kernels, ransac

C = float(sys.argv[1])
out = sys.argv[2]
orig = ransac.refine_pose


def refine_pose(R, t, data, normal_equations, loss, scale2, iters):
    r2 = numpy_kernels.squared_residuals(R, t, data)
    s = C * float(np.sqrt(np.median(r2)))  # residuals are in the same units as thr2
    return orig(R, t, data, normal_equations, loss, np.full_like(np.asarray(scale2, float), max(s * s, 1e-24)), iters)


ransac.refine_pose = refine_pose
from imloc.tools.cli import main  # noqa: E402

sys.exit(main(["bench", "ablation", *sys.argv[3:], "--json", out]))

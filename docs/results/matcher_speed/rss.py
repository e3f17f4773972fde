"""Peak RSS of one process that opens one matcher graph and runs it 3 times on `bench export`'s inputs
(RESULTS "Matcher speed regression (issue 21)"); one JSON line, MiB = ru_maxrss / 1024. The inputs are extracted
in a child process.

    python docs/results/matcher_speed/rss.py MODELS_DIR MODEL prod|old|arena|nomem

prod: `create_session` (shared arena, memory patterns off, optimised-graph cache); old: own arena, memory patterns
on, no cache; arena: shared arena with memory patterns on; nomem: own arena, memory patterns off.
"""

import json
import os
import resource
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import onnxruntime as ort

sys.path.insert(0, str(Path(__file__).parent))
from ab import features  # noqa: E402
from imloc.runtime import models as M  # noqa: E402
from imloc.runtime.denormals import keep_fp_state  # noqa: E402

models_dir, model, variant = Path(sys.argv[1]), sys.argv[2], sys.argv[3]
if variant == "--dump":  # the child that extracts the inputs, so that the extractor's memory stays out of the figure
    data = Path(os.environ.get("IMLOC_7SCENES", "../shared/data/7scenes-redkitchen"))
    np.savez(sys.argv[4], *features(models_dir, model, data, 2))
    sys.exit(0)
with tempfile.TemporaryDirectory() as tmp:
    subprocess.run([sys.executable, __file__, str(models_dir), model, "--dump", f"{tmp}/f.npz"], check=True)
    with np.load(f"{tmp}/f.npz") as f:
        k0, d0, k1, d1 = (f[f"arr_{i}"] for i in range(4))
size = np.array([[640.0, 480.0]], np.float32)
feed = dict(kpts0=k0, kpts1=k1, desc0=d0, desc1=d1, size0=size, size1=size.copy())
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
path = models_dir / f"{model}.onnx"
if variant == "prod":
    session = M.create_session(path, 2)
else:
    options = M.session_options(2, shared_arena=variant == "arena")
    options.enable_mem_pattern = variant in ("old", "arena")
    with keep_fp_state():
        session = M.Session(ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"]))
for _ in range(3):
    session.run(None, feed)
print(json.dumps(dict(model=model, variant=variant, onnxruntime=ort.__version__, before_mib=before,
                      peak_rss_mib=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)))

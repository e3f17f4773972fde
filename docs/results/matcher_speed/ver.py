"""One process, one onnxruntime (whichever is first on sys.path): a matcher graph with issue 4's session options
(own arena, memory patterns on, ORT_ENABLE_ALL, no cache); one JSON line. RESULTS "Matcher speed regression
(issue 21)". Alternate versions with versweep.sh.

    python docs/results/matcher_speed/ver.py MODELS_DIR MODEL THREADS CALLS cpu|wall
"""

import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort

sys.path.insert(0, str(Path(__file__).parent))
from ab import features  # noqa: E402
from imloc.runtime.denormals import flush_denormals, keep_fp_state  # noqa: E402
from imloc.runtime.models import session_options  # noqa: E402

models_dir, model, metric = Path(sys.argv[1]), sys.argv[2], sys.argv[5]
threads, calls = int(sys.argv[3]), int(sys.argv[4])
data = Path(os.environ.get("IMLOC_7SCENES", "../shared/data/7scenes-redkitchen"))
k0, d0, k1, d1 = features(models_dir, model, data, threads)
size = np.array([[640.0, 480.0]], np.float32)
feed = dict(kpts0=k0, kpts1=k1, desc0=d0, desc1=d1, size0=size, size1=size.copy())
with keep_fp_state():
    session = ort.InferenceSession(str(models_dir / f"{model}.onnx"), session_options(threads, shared_arena=False),
                                   providers=["CPUExecutionProvider"])
clock = time.process_time if metric == "cpu" else time.perf_counter


def call():
    with flush_denormals():
        return session.run(None, feed)


out = call()
times = []
for _ in range(calls):
    t0 = clock()
    call()
    times.append(clock() - t0)
print(json.dumps(dict(onnxruntime=ort.__version__, model=model, threads=threads, metric=metric,
                      median=statistics.median(times), times=times, matches=int((out[0] > -1).sum()),
                      load=os.getloadavg()[0])))

# ruff: noqa  (a lab script kept beside the notes it measured; not part of the package)
import time, numpy as np, onnxruntime as ort, sys
p=sys.argv[1]; opt='/tmp/fp/'+p.split('/')[-1].replace('.onnx','.opt.ort.onnx')
o=ort.SessionOptions(); o.graph_optimization_level=ort.GraphOptimizationLevel.ORT_ENABLE_ALL; o.optimized_model_filepath=opt; o.intra_op_num_threads=2
ort.InferenceSession(p,o,providers=['CPUExecutionProvider'])
def make(path, level):
    o=ort.SessionOptions(); o.graph_optimization_level=level; o.intra_op_num_threads=2; o.add_session_config_entry("session.intra_op.allow_spinning","0")
    t=time.perf_counter(); s=ort.InferenceSession(path,o,providers=['CPUExecutionProvider']); return s, time.perf_counter()-t
x=np.random.default_rng(0).random((1,3,480,640),dtype=np.float32)
a=[];b=[]
for _ in range(5):
    s1,t1=make(p,ort.GraphOptimizationLevel.ORT_ENABLE_ALL); a.append(t1)
    s2,t2=make(opt,ort.GraphOptimizationLevel.ORT_DISABLE_ALL); b.append(t2)
r1=s1.run(None,{'image':x}); r2=s2.run(None,{'image':x})
print(p.split('/')[-1], f"create: optimize at load {min(a)*1e3:.0f} ms, pre-optimized {min(b)*1e3:.0f} ms; identical outputs: {all(np.array_equal(u,v) for u,v in zip(r1,r2))}")

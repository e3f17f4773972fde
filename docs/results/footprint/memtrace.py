# ruff: noqa  (a lab script kept beside the notes it measured; not part of the package)
import sys, time, resource
def rss(): return int(open('/proc/self/statm').read().split()[1])*4096/1e6
def mx(): return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss/1024
def mark(s): print(f"{s:34s} rss {rss():5.0f} MB  maxrss {mx():5.0f} MB", flush=True)
mark("start")
import numpy; mark("numpy")
import cv2; mark("cv2")
import onnxruntime as ort; mark("onnxruntime")
import imagecodecs; mark("imagecodecs")
from imloc.maps.readers import read_dataset
from imloc.runtime.images import read_query
from imloc.runtime.localizer import Localizer; mark("imloc localizer+readers")
print(sorted(m for m in sys.modules if m.split('.')[0] in ('PIL','scipy','tqdm','matplotlib','pycolmap','torch','faiss','usearch','ray','pyopencl','poselib')))
ds = read_dataset("/work/shared/data/7scenes-redkitchen", "7scenes", "s25")
loc = Localizer("/work/main/out/ba/maps/7scenes-redkitchen-s25-micro-triangulate.imloc", sys.argv[1], {"threads": 2}); mark("Localizer (sessions)")
im, cam = read_query(ds.queries[0].image_path, ds.queries[0].camera); mark("read query")
q = loc.retriever.describe(im); mark("retrieval run")
f = loc.matcher.extract_query(im); mark("extractor run (query)")
m = loc.matcher.match(f, 0); mark("map feats + MNN 1 image")
r = loc.localize(im, cam); mark("first localize")
for qq in ds.queries[1:10]: loc.localize(*read_query(qq.image_path, qq.camera))
mark("10 queries"); print(loc.cache_bytes())

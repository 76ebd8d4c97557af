import numpy as np, time, sys
from avrcl.ocl import get_runtime
from avrcl.clip import Clipper
from avrcl.segments import make_segments
rt = get_runtime()
n = int(sys.argv[1]); bits = int(sys.argv[2])
grid = {"origin": (10.0, -20.0, 5.0), "voxel_size": 0.1, "dims": (32, 32, 32), "block_size": 32}
c = Clipper(rt, grid, radix_bits=bits)
rng = np.random.default_rng(2)
p0 = np.array(grid["origin"]) + rng.uniform(0, 3.2, (n,3))
d = rng.normal(size=(n,3)); d /= np.linalg.norm(d, axis=1)[:,None]
p1 = p0 + d * 0.1 * rng.uniform(0.5, 1.5, (n,1))   # ~1 voxel long
seg = make_segments(p0, p1, 0.01)
c.clip(seg[:1000], (0,0,0))
q = rt.queue
ts=[]
for r in range(3):
    q.finish(); t=time.perf_counter(); d_ = c.clip_device(seg, (0,0,0)); q.finish(); ts.append(time.perf_counter()-t)
npieces = len(d_)
print(n, npieces, ["%.3f"%t for t in ts], "median pieces/s %.3g" % (npieces/np.median(ts)))
# breakdown
import pyopencl as cl
sd = c.upload(seg); q.finish()
fr = c.frame((0,0,0))
from avrcl.clip import _split
corners = [np.float32(x) for c_ in (*_split(fr.origin), *_split(fr.top)) for x in c_]
t=time.perf_counter(); sd = c.upload(seg); q.finish(); print("upload %.3f"%(time.perf_counter()-t))
t=time.perf_counter()
lists, evt = c._k.builder(q, n, sd, *corners, np.float32(fr.h), *(np.int32(x) for x in fr.n), np.int32(32), allocator=c._pool)
q.finish(); print("build lists %.3f"%(time.perf_counter()-t))
t=time.perf_counter()
(v,s,l), e = c._k.sort(lists["voxel"].lists, lists["seg"].lists, lists["length"].lists, queue=q, allocator=c._pool, key_bits=c.key_bits)
q.finish(); print("sort %.3f"%(time.perf_counter()-t))
t=time.perf_counter(); h=d_.get(); print("get %.3f"%(time.perf_counter()-t))

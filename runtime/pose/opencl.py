"""OpenCL kernels of the pose loop (pyopencl; tested on the PoCL CPU device). Same functions and meaning
as `numpy_kernels`: hypothesis scoring, residuals over the full set, and the robust normal equations of
the refinements. Device buffers of a `Correspondences` are uploaded once and cached on it."""

from __future__ import annotations

from importlib import resources

import numpy as np
from imloc.runtime.pose.data import Correspondences
from imloc.runtime.pose.kernels import Kernels

_TRIU = np.triu_indices(6)
_CHUNK = 256  # points per work-item
_LOCAL = 64  # fixed work-group size: one compiled kernel variant


def _padded(count: int) -> tuple[int]:
    return (max(_LOCAL, -(-count // _LOCAL) * _LOCAL),)


class OpenCLUnavailable(RuntimeError):
    """No pyopencl, no platform, no device, or no double precision."""


class _Device:
    def __init__(self):
        try:
            import pyopencl as cl
        except ImportError as e:
            raise OpenCLUnavailable(f"pyopencl is not installed: {e}") from None
        self.cl = cl
        try:
            devices = [d for p in cl.get_platforms() for d in p.get_devices()]
        except cl.Error as e:
            raise OpenCLUnavailable(f"no OpenCL platform: {e}") from None
        devices = [d for d in devices if "cl_khr_fp64" in d.extensions]
        if not devices:
            raise OpenCLUnavailable("no OpenCL device with double precision (cl_khr_fp64)")
        # Prefer a GPU or accelerator when there is one; PoCL's CPU device otherwise.
        devices.sort(key=lambda d: 0 if d.type & (cl.device_type.GPU | cl.device_type.ACCELERATOR) else 1)
        self.device = devices[0]
        source = resources.files("imloc.runtime.pose").joinpath("pose_kernels.cl").read_text()
        try:
            self.ctx = cl.Context([self.device])
            self.queue = cl.CommandQueue(self.ctx)
            self.program = cl.Program(self.ctx, source).build()
        except cl.Error as e:
            raise OpenCLUnavailable(f"OpenCL setup or kernel build failed on {self.device.name}: {e}") from None
        self.k_score = self.program.score_hypotheses
        self.k_resid = self.program.squared_residuals
        self.k_normal = self.program.normal_equations
        self.k_p3p = self.program.p3p

    def to_device(self, a: np.ndarray):
        mf = self.cl.mem_flags
        return self.cl.Buffer(self.ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=np.ascontiguousarray(a))

    def buffers(self, data: Correspondences) -> dict:
        cached = data.cache.get("opencl_buffers")
        if cached is None:
            cached = {
                "X": self.to_device(data.X.astype(np.float64)),
                "x": self.to_device(data.x.astype(np.float64)),
                "w": self.to_device(data.w.astype(np.float64)),
                "thr2": self.to_device(data.thr2.astype(np.float64)),
                "cam": self.to_device(data.cam_index.astype(np.int32)),
                "cam_R": self.to_device(data.cam_R.reshape(-1).astype(np.float64)),
            }
            data.cache["opencl_buffers"] = cached
        return cached


def _camera_poses(R: np.ndarray, t: np.ndarray, data: Correspondences) -> np.ndarray:
    """[M, C, 12] world-to-camera poses (R row-major, t) of rig poses R [M, 3, 3], t [M, 3]."""
    Rc = np.einsum("cij,mjk->mcik", data.cam_R, R)
    tc = np.einsum("cij,mj->mci", data.cam_R, t) + data.cam_t[None]
    return np.concatenate([Rc.reshape(len(R), -1, 9), tc], axis=2)


def make_opencl_kernels() -> Kernels:
    dev = _Device()
    cl = dev.cl

    def score_hypotheses(R, t, data, rows=None):
        b = dev.buffers(data)
        if rows is None:
            if "all_rows" not in b:
                b["all_rows"] = dev.to_device(np.arange(len(data), dtype=np.int32))
            rows_buf, n = b["all_rows"], len(data)
        else:
            rows_buf, n = dev.to_device(np.asarray(rows, dtype=np.int32)), len(rows)
        M = len(R)
        if M == 0 or n == 0:
            return np.zeros(M), np.zeros(M, dtype=np.int64)
        nchunks = max(1, min(64, n // _CHUNK))
        poses = dev.to_device(_camera_poses(R, t, data).reshape(-1))
        score = np.empty(M * nchunks)
        count = np.empty(M * nchunks, dtype=np.int32)
        s_buf = cl.Buffer(dev.ctx, cl.mem_flags.WRITE_ONLY, score.nbytes)
        c_buf = cl.Buffer(dev.ctx, cl.mem_flags.WRITE_ONLY, count.nbytes)
        dev.k_score(dev.queue, _padded(M * nchunks), (_LOCAL,), poses, np.int32(len(data.cam_slices)), b["X"],
                    b["x"], b["w"], b["thr2"], b["cam"], rows_buf, np.int32(n), np.int32(M), np.int32(nchunks),
                    s_buf, c_buf)
        cl.enqueue_copy(dev.queue, score, s_buf)
        cl.enqueue_copy(dev.queue, count, c_buf).wait()
        return score.reshape(M, nchunks).sum(axis=1), count.reshape(M, nchunks).sum(axis=1).astype(np.int64)

    def squared_residuals(R, t, data):
        n = len(data)
        if n == 0:
            return np.empty(0)
        b = dev.buffers(data)
        poses = dev.to_device(_camera_poses(R[None], t[None], data).reshape(-1))
        r2 = np.empty(n)
        out = cl.Buffer(dev.ctx, cl.mem_flags.WRITE_ONLY, r2.nbytes)
        dev.k_resid(dev.queue, _padded(n), (_LOCAL,), poses, b["X"], b["x"], b["cam"], np.int32(n), out)
        cl.enqueue_copy(dev.queue, r2, out).wait()
        return r2

    def normal_equations(R, t, data, loss, scale2):
        n = len(data)
        b = dev.buffers(data)
        s_buf = data.cache.get("opencl_scale2")
        if s_buf is None or s_buf[0] is not scale2:
            s_buf = (scale2, dev.to_device(np.asarray(scale2, dtype=np.float64)))
            data.cache["opencl_scale2"] = s_buf
        nchunks = max(1, min(1024, n // _CHUNK))
        rig = dev.to_device(np.concatenate([R.reshape(-1), t]).astype(np.float64))
        poses = dev.to_device(_camera_poses(R[None], t[None], data).reshape(-1))
        part = np.empty(nchunks * 28)
        out = cl.Buffer(dev.ctx, cl.mem_flags.WRITE_ONLY, part.nbytes)
        dev.k_normal(dev.queue, _padded(nchunks), (_LOCAL,), rig, b["cam_R"], poses, b["X"], b["x"], b["w"], s_buf[1],
                     b["cam"], np.int32(n), np.int32(nchunks), np.int32(loss == "cauchy"), out)
        cl.enqueue_copy(dev.queue, part, out).wait()
        total = part.reshape(nchunks, 28).sum(axis=0)
        H = np.zeros((6, 6))
        H[_TRIU] = total[:21]
        H = H + np.triu(H, 1).T
        return float(total[27]), H, total[21:27].copy()

    def p3p(samples, data):
        B = len(samples)
        b = dev.buffers(data)
        s_buf = dev.to_device(np.asarray(samples, dtype=np.int32).reshape(-1))
        poses = np.empty(B * 4 * 12)
        valid = np.empty(B * 4, dtype=np.int32)
        p_buf = cl.Buffer(dev.ctx, cl.mem_flags.WRITE_ONLY, poses.nbytes)
        v_buf = cl.Buffer(dev.ctx, cl.mem_flags.WRITE_ONLY, valid.nbytes)
        dev.k_p3p(dev.queue, _padded(B), (_LOCAL,), b["x"], b["X"], s_buf, np.int32(B), p_buf, v_buf)
        cl.enqueue_copy(dev.queue, poses, p_buf)
        cl.enqueue_copy(dev.queue, valid, v_buf).wait()
        poses = poses.reshape(-1, 12)[valid.astype(bool)]
        return poses[:, :9].reshape(-1, 3, 3), poses[:, 9:].copy()

    return Kernels(f"opencl:{dev.device.name.strip()}", score_hypotheses, squared_residuals, normal_equations, p3p)

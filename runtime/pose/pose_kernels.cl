// OpenCL kernels of the pose loop (double precision), same meaning as numpy_kernels.py.
// Points are stored as separate arrays: X [n*3] world, x [n*2] focal-normalised, w [n], thr2 [n],
// cam [n] (camera index). A pose is 12 doubles: R row-major then t. Each work-item reduces a
// contiguous chunk of points and writes partial sums; the host adds the partials. Launches are 1-D
// with a fixed work-group size and padded global sizes (PoCL compiles one variant per local size).
#pragma OPENCL EXTENSION cl_khr_fp64 : enable

// score[h * nchunks + c], count[...]: MSAC partial sums of hypothesis h over chunk c of the n points
// rows[0..n) (indices into the point arrays).
// poses [M * C * 12]: world-to-camera pose of every (hypothesis, camera).
__kernel void score_hypotheses(__global const double *poses, const int num_cams,
                               __global const double *X, __global const double *x,
                               __global const double *w, __global const double *thr2,
                               __global const int *cam, __global const int *rows, const int n,
                               const int num_hyp, const int nchunks, __global double *score,
                               __global int *count) {
    const int gid = get_global_id(0);
    if (gid >= num_hyp * nchunks) return;
    const int h = gid / nchunks;
    const int c = gid % nchunks;
    const int chunk = (n + nchunks - 1) / nchunks;
    const int start = c * chunk;
    const int stop = min(n, start + chunk);
    double s = 0.0;
    int k = 0;
    for (int j = start; j < stop; ++j) {
        const int i = rows[j];
        __global const double *P = poses + (h * num_cams + cam[i]) * 12;
        const double X0 = X[3 * i], X1 = X[3 * i + 1], X2 = X[3 * i + 2];
        const double z = P[6] * X0 + P[7] * X1 + P[8] * X2 + P[11];
        const double t2 = thr2[i];
        double r2 = t2;
        if (z > 0.0) {
            const double iz = 1.0 / z;
            const double u = (P[0] * X0 + P[1] * X1 + P[2] * X2 + P[9]) * iz - x[2 * i];
            const double v = (P[3] * X0 + P[4] * X1 + P[5] * X2 + P[10]) * iz - x[2 * i + 1];
            const double e = u * u + v * v;
            if (e < t2) {
                r2 = e;
                ++k;
            }
        }
        s += w[i] * r2;
    }
    score[h * nchunks + c] = s;
    count[h * nchunks + c] = k;
}

// r2[i]: squared residual of one pose (poses: C * 12, one per camera); INFINITY behind the camera.
__kernel void squared_residuals(__global const double *poses, __global const double *X,
                                __global const double *x, __global const int *cam, const int n,
                                __global double *r2) {
    const int i = get_global_id(0);
    if (i >= n) return;
    __global const double *P = poses + cam[i] * 12;
    const double X0 = X[3 * i], X1 = X[3 * i + 1], X2 = X[3 * i + 2];
    const double z = P[6] * X0 + P[7] * X1 + P[8] * X2 + P[11];
    if (!(z > 0.0)) {
        r2[i] = INFINITY;
        return;
    }
    const double u = (P[0] * X0 + P[1] * X1 + P[2] * X2 + P[9]) / z - x[2 * i];
    const double v = (P[3] * X0 + P[4] * X1 + P[5] * X2 + P[10]) / z - x[2 * i + 1];
    r2[i] = u * u + v * v;
}

// Robust Gauss-Newton system for the left update of the rig pose (params [w, d]).
// rig: 12 doubles (rig pose), cam_R: C * 9 rig-to-camera rotations, poses: C * 12 camera poses.
// out[c * 28 + ...]: 21 entries of the upper triangle of H (row-major), 6 of g, then the cost.
__kernel void normal_equations(__global const double *rig, __global const double *cam_R,
                               __global const double *poses, __global const double *X,
                               __global const double *x, __global const double *w,
                               __global const double *scale2, __global const int *cam, const int n,
                               const int nchunks, const int cauchy, __global double *out) {
    const int c = get_global_id(0);
    if (c >= nchunks) return;
    const int chunk = (n + nchunks - 1) / nchunks;
    const int start = c * chunk;
    const int stop = min(n, start + chunk);
    double H[21];
    double g[6];
    double cost = 0.0;
    for (int a = 0; a < 21; ++a) H[a] = 0.0;
    for (int a = 0; a < 6; ++a) g[a] = 0.0;
    for (int i = start; i < stop; ++i) {
        const double X0 = X[3 * i], X1 = X[3 * i + 1], X2 = X[3 * i + 2];
        const double r0 = rig[0] * X0 + rig[1] * X1 + rig[2] * X2 + rig[9];
        const double r1 = rig[3] * X0 + rig[4] * X1 + rig[5] * X2 + rig[10];
        const double r2_ = rig[6] * X0 + rig[7] * X1 + rig[8] * X2 + rig[11];
        __global const double *P = poses + cam[i] * 12;
        const double z = P[6] * X0 + P[7] * X1 + P[8] * X2 + P[11];
        const double s2 = scale2[i];
        if (!(z > 1e-12)) {
            if (!cauchy) cost += w[i] * s2;
            continue;
        }
        const double iz = 1.0 / z;
        const double px = (P[0] * X0 + P[1] * X1 + P[2] * X2 + P[9]) * iz;
        const double py = (P[3] * X0 + P[4] * X1 + P[5] * X2 + P[10]) * iz;
        const double rx = px - x[2 * i], ry = py - x[2 * i + 1];
        const double e = rx * rx + ry * ry;
        double wt;
        if (cauchy) {
            cost += w[i] * s2 * log1p(e / s2);
            wt = w[i] / (1.0 + e / s2);
        } else if (e < s2) {
            cost += w[i] * e;
            wt = w[i];
        } else {
            cost += w[i] * s2;
            continue;
        }
        // a = d(projection)/d(camera point) * R_cam, then J = [Xr x a, a] for both rows.
        __global const double *Rc = cam_R + cam[i] * 9;
        const double ax[3] = {iz * Rc[0] - px * iz * Rc[6], iz * Rc[1] - px * iz * Rc[7],
                              iz * Rc[2] - px * iz * Rc[8]};
        const double ay[3] = {iz * Rc[3] - py * iz * Rc[6], iz * Rc[4] - py * iz * Rc[7],
                              iz * Rc[5] - py * iz * Rc[8]};
        const double Jx[6] = {r1 * ax[2] - r2_ * ax[1], r2_ * ax[0] - r0 * ax[2], r0 * ax[1] - r1 * ax[0],
                              ax[0], ax[1], ax[2]};
        const double Jy[6] = {r1 * ay[2] - r2_ * ay[1], r2_ * ay[0] - r0 * ay[2], r0 * ay[1] - r1 * ay[0],
                              ay[0], ay[1], ay[2]};
        int idx = 0;
        for (int a = 0; a < 6; ++a) {
            for (int b = a; b < 6; ++b) H[idx++] += wt * (Jx[a] * Jx[b] + Jy[a] * Jy[b]);
            g[a] += wt * (Jx[a] * rx + Jy[a] * ry);
        }
    }
    __global double *o = out + c * 28;
    for (int a = 0; a < 21; ++a) o[a] = H[a];
    for (int a = 0; a < 6; ++a) o[21 + a] = g[a];
    o[27] = cost;
}

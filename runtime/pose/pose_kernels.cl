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

// ---------------------------------------------------------------------------------------------
// P3P (Lambda Twist), one minimal sample per work-item; the same steps as p3p.py.
// samples [B*3] indices into the points; out poses [B*4*12], valid [B*4] (slots: sign +/-, two roots).

#define P3P_DOUBLE_ROOT_TOL 1e-12

static double3 col3(const double M[9], int j) { return (double3)(M[j], M[3 + j], M[6 + j]); }

static void adjugate_columns(const double D[9], double out[9]) {
    const double3 c0 = col3(D, 0), c1 = col3(D, 1), c2 = col3(D, 2);
    const double3 a = cross(c1, c2), b = cross(c2, c0), c = cross(c0, c1);
    out[0] = a.x; out[3] = a.y; out[6] = a.z;
    out[1] = b.x; out[4] = b.y; out[7] = b.z;
    out[2] = c.x; out[5] = c.y; out[8] = c.z;
}

static double one_cubic_root(double c2, double c1, double c0) {
    const double a = c1 - c2 * c2 / 3.0;
    const double b = (2.0 * c2 * c2 * c2 - 9.0 * c2 * c1) / 27.0 + c0;
    const double disc = b * b / 4.0 + a * a * a / 27.0;
    double g;
    if (disc > 0) {
        const double sq = sqrt(disc);
        g = cbrt(-0.5 * b + sq) + cbrt(-0.5 * b - sq) - c2 / 3.0;
    } else {
        const double arg = clamp(3.0 * b / (2.0 * a) * sqrt(-3.0 / fmin(a, -1e-300)), -1.0, 1.0);
        g = 2.0 * sqrt(fmax(-a / 3.0, 0.0)) * cos(acos(arg) / 3.0) - c2 / 3.0;
    }
    const double f = ((g + c2) * g + c1) * g + c0;
    const double df = (3.0 * g + 2.0 * c2) * g + c1;
    const double step = f / df;
    return isfinite(step) ? g - step : g;
}

static double3 eigvec_known_zero(const double M[9], double sig) {
    const double c = sig * sig + M[0] * M[4] - sig * (M[0] + M[4]) - M[1] * M[1];
    const double a1 = (sig * M[2] + M[1] * M[5] - M[2] * M[4]) / c;
    const double a2 = (sig * M[5] + M[1] * M[2] - M[0] * M[5]) / c;
    const double n = 1.0 / sqrt(1.0 + a1 * a1 + a2 * a2);
    return (double3)(a1 * n, a2 * n, n);
}

static void refine_depths(double *l1, double *l2, double *l3, double a12, double a13, double a23,
                          double b12, double b13, double b23) {
    for (int it = 0; it < 3; ++it) {
        const double r1 = *l1 * *l1 - 2.0 * *l1 * *l2 * b12 + *l2 * *l2 - a12;
        const double r2 = *l1 * *l1 - 2.0 * *l1 * *l3 * b13 + *l3 * *l3 - a13;
        const double r3 = *l2 * *l2 - 2.0 * *l2 * *l3 * b23 + *l3 * *l3 - a23;
        const double x11 = *l1 - *l2 * b12, x12 = *l2 - *l1 * b12;
        const double x21 = *l1 - *l3 * b13, x23 = *l3 - *l1 * b13;
        const double x32 = *l2 - *l3 * b23, x33 = *l3 - *l2 * b23;
        const double det = 0.5 / (x11 * x23 * x32 + x12 * x21 * x33);
        const double d1 = (-x23 * x32 * r1 - x12 * x33 * r2 + x12 * x23 * r3) * det;
        const double d2 = (-x21 * x33 * r1 + x11 * x33 * r2 - x11 * x23 * r3) * det;
        const double d3 = (x21 * x32 * r1 - x11 * x32 * r2 - x12 * x21 * r3) * det;
        if (isfinite(d1) && isfinite(d2) && isfinite(d3)) {
            *l1 += d1;
            *l2 += d2;
            *l3 += d3;
        }
    }
}

__kernel void p3p(__global const double *x, __global const double *X, __global const int *samples,
                  const int B, __global double *out, __global int *valid) {
    const int b = get_global_id(0);
    if (b >= B) return;
    for (int k = 0; k < 4; ++k) valid[4 * b + k] = 0;
    double3 y[3], P[3];
    for (int k = 0; k < 3; ++k) {
        const int i = samples[3 * b + k];
        y[k] = normalize((double3)(x[2 * i], x[2 * i + 1], 1.0));
        P[k] = (double3)(X[3 * i], X[3 * i + 1], X[3 * i + 2]);
    }
    const double3 dX12 = P[0] - P[1], dX13 = P[0] - P[2], dX23 = P[1] - P[2];
    const double a12 = dot(dX12, dX12), a13 = dot(dX13, dX13), a23 = dot(dX23, dX23);
    const double b12 = dot(y[0], y[1]), b13 = dot(y[0], y[2]), b23 = dot(y[1], y[2]);
    const double D1[9] = {a23, -a23 * b12, 0.0, -a23 * b12, a23 - a12, a12 * b23, 0.0, a12 * b23, -a12};
    const double D2[9] = {a23, 0.0, -a23 * b13, 0.0, -a13, a13 * b23, -a23 * b13, a13 * b23, a23 - a13};
    double DX1[9], DX2[9];
    adjugate_columns(D1, DX1);
    adjugate_columns(D2, DX2);
    const double c3 = dot(col3(D2, 0), col3(DX2, 0));
    double c2 = 0.0, c1 = 0.0;
    for (int k = 0; k < 9; ++k) {
        c2 += D1[k] * DX2[k];
        c1 += D2[k] * DX1[k];
    }
    c2 /= c3;
    c1 /= c3;
    const double c0 = dot(col3(D1, 0), col3(DX1, 0)) / c3;
    const double gamma = one_cubic_root(c2, c1, c0);
    double D0[9];
    for (int k = 0; k < 9; ++k) D0[k] = D1[k] + gamma * D2[k];
    const double p1 = -D0[0] - D0[4] - D0[8];
    const double p0 = -D0[1] * D0[1] - D0[2] * D0[2] - D0[5] * D0[5] + D0[0] * (D0[4] + D0[8]) + D0[4] * D0[8];
    const double disc = sqrt(p1 * p1 / 4.0 - p0);
    double sig1 = -p1 / 2.0 + disc, sig2 = -p1 / 2.0 - disc;
    if (fabs(sig1) < fabs(sig2)) {
        const double tmp = sig1;
        sig1 = sig2;
        sig2 = tmp;
    }
    const double3 E0 = eigvec_known_zero(D0, sig1), E1 = eigvec_known_zero(D0, sig2);
    const double s = sqrt(-sig2 / sig1);

    const double3 A2 = cross(dX12, dX13);
    const double det = dot(A2, A2);
    const double scale = fmax(a12, a13);
    if (!(isfinite(det) && det > 1e-12 * scale * scale)) return;
    // Rows of the inverse of the column matrix [dX12, dX13, A2].
    const double3 XX0 = cross(dX13, A2) / det, XX1 = cross(A2, dX12) / det, XX2 = A2 / det;

    int slot = 0;
    for (int sgn = 0; sgn < 2; ++sgn) {
        const double3 u = E0 - (sgn == 0 ? s : -s) * E1;
        const int sw = fabs(u.x) < fabs(u.y);
        double w0, w1, a, bb, c;
        if (sw) {
            w0 = -u.x / u.y;
            w1 = -u.z / u.y;
            a = -a13 * w1 * w1 + 2 * a13 * b23 * w1 - a13 + a23;
            bb = 2 * a13 * b23 * w0 - 2 * a23 * b13 - 2 * a13 * w0 * w1;
            c = -a13 * w0 * w0 + a23;
        } else {
            w0 = -u.y / u.x;
            w1 = -u.z / u.x;
            a = (a13 - a12) * w1 * w1 + 2.0 * a12 * b13 * w1 - a12;
            bb = -2.0 * a13 * b12 * w1 + 2.0 * a12 * b13 * w0 - 2.0 * w0 * w1 * (a12 - a13);
            c = (a13 - a12) * w0 * w0 - 2.0 * a13 * b12 * w0 + a13;
        }
        const double b2m4ac = bb * bb - 4.0 * a * c;
        const int real = b2m4ac >= -P3P_DOUBLE_ROOT_TOL;
        const double sq = sqrt(fmax(b2m4ac, 0.0));
        const double tau1 = bb > 0 ? 2.0 * c / (-bb - sq) : 2.0 * c / (-bb + sq);
        const double tau2 = c / (a * tau1);
        for (int k = 0; k < 2; ++k, ++slot) {
            const double tau = k == 0 ? tau1 : tau2;
            int ok = real && tau > 0;
            if (k == 1) ok = ok && b2m4ac >= P3P_DOUBLE_ROOT_TOL;
            if (!ok) continue;
            const double first = sw ? sqrt(a13 / (tau * (tau - 2.0 * b13) + 1.0))
                                    : sqrt(a23 / (tau * (tau - 2.0 * b23) + 1.0));
            const double third = tau * first;
            const double other = w0 * first + w1 * third;
            double l1 = sw ? first : other, l2 = sw ? other : first, l3 = third;
            if (!(other > 0 && isfinite(l1) && isfinite(l2) && isfinite(l3))) continue;
            refine_depths(&l1, &l2, &l3, a12, a13, a23, b12, b13, b23);
            const double3 v1 = l1 * y[0] - l2 * y[1], v2 = l1 * y[0] - l3 * y[2], v3 = cross(v1, v2);
            // R = [v1 v2 v3] (columns) times XX (rows XX0..XX2).
            const double3 R0 = v1.x * XX0 + v2.x * XX1 + v3.x * XX2;
            const double3 R1 = v1.y * XX0 + v2.y * XX1 + v3.y * XX2;
            const double3 R2 = v1.z * XX0 + v2.z * XX1 + v3.z * XX2;
            const double3 t = l1 * y[0] - (double3)(dot(R0, P[0]), dot(R1, P[0]), dot(R2, P[0]));
            const double vals[12] = {R0.x, R0.y, R0.z, R1.x, R1.y, R1.z, R2.x, R2.y, R2.z, t.x, t.y, t.z};
            int finite = 1;
            for (int q = 0; q < 12; ++q) finite = finite && isfinite(vals[q]);
            if (!finite) continue;
            __global double *o = out + (4 * b + slot) * 12;
            for (int q = 0; q < 12; ++q) o[q] = vals[q];
            valid[4 * b + slot] = 1;
        }
    }
}

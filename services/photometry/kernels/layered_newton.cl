// The layered Newton solve of services/photometry/layers.py::_layered_newton_block, one work
// item per pixel, in double precision: a F_s,g(n) + b F_d,g(n) = g for (nx, ny, a) over the
// calibration's bilinear tables (the coefficients of RigCalibration._coefficients, per cell
// c0 + tx c1 + ty c2 + tx ty c3 of the 6 channels: F_s,g then F_d,g). The operations and their
// order are NumPy's (no contraction into fma); np_max / np_min keep NumPy's NaN propagation.
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
#pragma OPENCL FP_CONTRACT OFF

#define CH 6

static inline double np_max(double a, double b) { return (a > b || isnan(a)) ? a : b; }
static inline double np_min(double a, double b) { return (a < b || isnan(a)) ? a : b; }

// np.hypot: the plain root where squares cannot overflow (PoCL's hypot costs as much as the
// rest of an iteration), hypot itself beyond (and for inf, NaN)
static inline double norm2(double x, double y)
{
    return (fabs(x) < 1e150 && fabs(y) < 1e150) ? sqrt(x * x + y * y) : hypot(x, y);
}

// RigCalibration._cells: cell index and position in the cell, clamped radially to the disc.
static inline int cell(double x, double y, int g, double axis0, double step, double alim,
                       double eps, double *tx, double *ty)
{
    double s = np_min(1.0, alim / np_max(norm2(x, y), eps));
    double hi = (double)g - 1.000001;
    double fx = np_min(np_max((x * s - axis0) / step, 0.0), hi);
    double fy = np_min(np_max((y * s - axis0) / step, 0.0), hi);
    int ix = isnan(fx) ? 0 : (int)fx;
    int iy = isnan(fy) ? 0 : (int)fy;
    *tx = fx - (double)ix;
    *ty = fy - (double)iy;
    return iy * g + ix;
}

__kernel void layered_newton(__global const double *coef,  // (G G, 4, 6)
                             __global const double *gv,    // (P, 3) gradient vectors
                             __global const double *bv,    // (P,) single-scattering albedo
                             __global const double *n0,    // (P, 3) start normals
                             __global double *n_out,       // (P, 3)
                             __global double *a_out,       // (P,)
                             const int count, const int g, const double axis0, const double step,
                             const double alim, const double lim, const double eps,
                             const int iterations)
{
    const int i = get_global_id(0);
    if (i >= count)
        return;
    double x = n0[3 * i], y = n0[3 * i + 1];
    const double g0 = gv[3 * i], g1 = gv[3 * i + 1], g2 = gv[3 * i + 2], b = bv[i];
    double tx, ty, t[CH], dx[CH], dy[CH];

    __global const double *c = coef + (size_t)cell(x, y, g, axis0, step, alim, eps, &tx, &ty) * (4 * CH);
    for (int k = 0; k < CH; ++k)
        t[k] = (c[k] + tx * c[CH + k]) + ty * (c[2 * CH + k] + tx * c[3 * CH + k]);
    double e0 = g0 - b * t[3], e1 = g1 - b * t[4], e2 = g2 - b * t[5];
    double a = sqrt((e0 * e0 + e1 * e1) + e2 * e2)
               / np_max(sqrt((t[0] * t[0] + t[1] * t[1]) + t[2] * t[2]), eps);

    for (int it = 0; it < iterations; ++it) {
        c = coef + (size_t)cell(x, y, g, axis0, step, alim, eps, &tx, &ty) * (4 * CH);
        for (int k = 0; k < CH; ++k) {
            t[k] = (c[k] + tx * c[CH + k]) + ty * (c[2 * CH + k] + tx * c[3 * CH + k]);
            dx[k] = (c[CH + k] + ty * c[3 * CH + k]) / step;
            dy[k] = (c[2 * CH + k] + tx * c[3 * CH + k]) / step;
        }
        // residual r = a F_s,g + b F_d,g - g; Jacobian columns u = d/dnx, v = d/dny, s = d/da
        double r0 = (a * t[0] + b * t[3]) - g0, r1 = (a * t[1] + b * t[4]) - g1,
               r2 = (a * t[2] + b * t[5]) - g2;
        double u0 = a * dx[0] + b * dx[3], u1 = a * dx[1] + b * dx[4], u2 = a * dx[2] + b * dx[5];
        double v0 = a * dy[0] + b * dy[3], v1 = a * dy[1] + b * dy[4], v2 = a * dy[2] + b * dy[5];
        double s0 = t[0], s1 = t[1], s2 = t[2];
        double w0 = v1 * s2 - v2 * s1, w1 = v2 * s0 - v0 * s2, w2 = v0 * s1 - v1 * s0;  // v x s
        double det = (u0 * w0 + u1 * w1) + u2 * w2;
        const int ok = fabs(det) > 1e-300;
        det = ok ? det : 1.0;
        double q0 = r1 * s2 - r2 * s1, q1 = r2 * s0 - r0 * s2, q2 = r0 * s1 - r1 * s0;  // r x s
        // step = J^-1 (-r): Cramer with columns (u, v, s)
        double d0 = -((r0 * w0 + r1 * w1) + r2 * w2) / det;
        double d1 = -((u0 * q0 + u1 * q1) + u2 * q2) / det;
        double p0 = v1 * r2 - v2 * r1, p1 = v2 * r0 - v0 * r2, p2 = v0 * r1 - v1 * r0;  // v x r
        double d2 = -((u0 * p0 + u1 * p1) + u2 * p2) / det;
        if (!(ok && isfinite(d0) && isfinite(d1) && isfinite(d2))) {
            d0 = 0.0;  // singular: no step
            d1 = 0.0;
            d2 = 0.0;
        }
        double size = norm2(d0, d1);
        double k = np_min(1.0, 0.05 / np_max(size, eps));
        double xa = x + d0 * k, ya = y + d1 * k;
        a = a + d2 * k;
        double kr = np_min(1.0, lim / np_max(norm2(xa, ya), eps));
        x = xa * kr;
        y = ya * kr;
        if (!(size >= 1e-8))
            break;
    }
    n_out[3 * i] = x;
    n_out[3 * i + 1] = y;
    n_out[3 * i + 2] = sqrt(np_max((1.0 - x * x) - y * y, 1e-12));
    a_out[i] = a;
}

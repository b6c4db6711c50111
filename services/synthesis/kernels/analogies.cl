/* Constrained Image Analogies: one correction sub-pass (services/synthesis/analogies.py,
 * correct_subpass_numpy, is the reference; keep the two in step).
 *
 * Compile-time constants:
 *   N, R       window side and radius (R = N / 2)
 *   VW, HW     vector width of feature blocks (8 or 16) and its half
 *   DPB, DAB   blocks of the A'/B' term and of the A/B term (DAB = 0 when alpha = 1)
 *   K          k-coherence candidates per neighbour
 *   JUMP2      1: a jump-flood ring besides the unit ring (coarsest level)
 *   IDENTITY   1: no PCA; filt holds the diagonal weights of the raw window (N*N floats)
 *   PEN        1: add the usage penalty pen[p] (He x We floats) to every candidate's
 *              distance (matching.level_penalty: the occurrence and histogram terms)
 *
 * Exemplar features are stored as half floats (the reference rounds them the same way) and
 * decoded into VW-wide vectors. Coordinates are int2 (.x = row, .y = column). A work item is one pixel of the colour class
 * (cy0 + 2 i, cx0 + 2 j). It reads S and Bp (the current B' = A'(S)) and writes Sout and
 * Bpout, so the result does not depend on scheduling or thread count. Feature blocks are
 * VW-wide vectors, so each window tap and each candidate costs a few SIMD instructions on
 * CPUs (PoCL) and plain arithmetic on GPUs. Random numbers: the lowbias32 hash of
 * (key, global row, global column, sample), as hash_u32 in analogies.py.
 */

#define CAT_(a, b) a##b
#define CAT(a, b) CAT_(a, b)
#define floatv CAT(float, VW)
#define DB (DPB + DAB)

inline uint mix32(uint x) {
    x ^= x >> 16;
    x *= 0x7feb352du;
    x ^= x >> 15;
    x *= 0x846ca68bu;
    x ^= x >> 16;
    return x;
}

inline uint hash4(uint key, uint gy, uint gx, uint sample) {
    uint h = mix32(key ^ gy);
    h = mix32(h ^ gx);
    return mix32(h + (sample + 1u) * 0x9E3779B9u);
}

/* Builtins such as clamp() and vload_half() are not inlined by PoCL's CPU driver (a call per
 * use), so the hot paths use plain operators. */
inline int iclamp(int v, int lo, int hi) { return v < lo ? lo : (v > hi ? hi : v); }

inline int2 clamp_valid(int2 s, int He, int We) {
    return (int2)(iclamp(s.x, R, He - 1 - R), iclamp(s.y, R, We - 1 - R));
}

/* A block of VW half floats, stored as VW / 2 uints holding dims (k, k + VW / 2) in their low
 * and high halves (cl.py interleaves them so), decoded with integer operations: exact for
 * normal and subnormal halves (features are finite). */
#define uinth CAT(uint, HW)
#define floath CAT(float, HW)
#define as_floath CAT(as_float, HW)
#if defined(__F16C__) && defined(__x86_64__)
/* x86 with F16C (PoCL's CPU device defines __F16C__ for its host CPU): the hardware
 * conversion, exact like the integer decode below, two instructions a block instead of a
 * dozen (the finest level's correct: 7 % fewer instructions, the same maps); the block's
 * order (k, k + VW / 2) is undone with .even / .odd. Other devices (GPUs) decode as below. */
inline floatv load_block(__global const uinth* restrict f, size_t i) {
    const uinth u = f[i];
#if VW == 16
    const float16 x = (float16)(__builtin_ia32_vcvtph2ps256(as_short8(u.lo)),
                                __builtin_ia32_vcvtph2ps256(as_short8(u.hi)));
    return (float16)(x.even, x.odd);
#else
    const float8 x = __builtin_ia32_vcvtph2ps256(as_short8(u));
    return (float8)(x.even, x.odd);
#endif
}
#else
inline floatv load_block(__global const uinth* restrict f, size_t i) {
    const uinth u = f[i];
    const uinth lo = u & 0xffffu, hi = u >> 16;
    const floath flo = as_floath(((lo & 0x7fffu) << 13) | ((lo & 0x8000u) << 16)) * 0x1p112f;
    const floath fhi = as_floath(((hi & 0x7fffu) << 13) | ((hi & 0x8000u) << 16)) * 0x1p112f;
    return (floatv)(flo, fhi);
}
#endif

inline float hsum(floatv a) {
#if VW == 16
    float8 a8 = a.lo + a.hi;
#else
    float8 a8 = a;
#endif
    float4 a4 = a8.lo + a8.hi;
    float2 a2 = a4.lo + a4.hi;
    return a2.x + a2.y;
}

#if IDENTITY
/* No PCA: the full window, in DB blocks. */
inline float dist(__global const uinth* restrict fex, int2 p, int We, const floatv* q) {
    const size_t base = ((size_t)p.x * We + p.y) * DB;
    floatv acc = (floatv)(0.0f);
    for (int b = 0; b < DB; ++b) {
        const floatv t = load_block(fex, base + b) - q[b];
        acc += t * t;
    }
    return hsum(acc);
}
#define DIST(c) dist(fex, (c), We, q)
#else
/* PCA: at most two blocks per term, held in registers. */
inline float dist(__global const uinth* restrict fex, int2 p, int We,
                  floatv p0, floatv p1, floatv a0, floatv a1) {
    const size_t base = ((size_t)p.x * We + p.y) * DB;
    floatv t = load_block(fex, base) - p0;
    floatv acc = t * t;
#if DPB > 1
    t = load_block(fex, base + 1) - p1;
    acc += t * t;
#endif
#if DAB > 0
    t = load_block(fex, base + DPB) - a0;
    acc += t * t;
#endif
#if DAB > 1
    t = load_block(fex, base + DPB + 1) - a1;
    acc += t * t;
#endif
    return hsum(acc);
}
#define DIST(c) dist(fex, (c), We, q0, q1, qa0, qa1)
#endif
#if PEN
#define PDIST(c) (DIST(c) + pen[(size_t)(c).x * We + (c).y])
#else
#define PDIST(c) DIST(c)
#endif

__kernel void correct(
    __global const int2* restrict S,
    __global int2* restrict Sout,
    __global const float* restrict Bp,
    __global float* restrict Bpout,
    __global const float* restrict ex,
    __global const uinth* restrict fex,
    __global const floatv* restrict fb,
    __global const float* restrict filt,
    __global const int2* restrict kset,
    __global const float* restrict pen,
    const int h, const int w, const int He, const int We,
    const int oy, const int ox, const int cy0, const int cx0,
    const uint key, const int jump, const float coh,
    const int rs_radius, const int rs_samples, const float tg)
{
    const int y = cy0 + 2 * (int)get_global_id(1);
    const int x = cx0 + 2 * (int)get_global_id(0);
    if (y >= h || x >= w) return;

    /* F_B'(q): the current B' window projected on the A' basis. */
    const bool inside = y >= R && y < h - R && x >= R && x < w - R;
#if IDENTITY
    floatv q[DB];
    float qs[DPB * VW];
    for (int k = 0; k < DPB * VW; ++k) qs[k] = 0.0f;
    int i = 0;
    for (int dy = -R; dy <= R; ++dy) {
        __global const float* row = Bp + (size_t)iclamp(y + dy, 0, h - 1) * w;
        for (int dx = -R; dx <= R; ++dx, ++i) qs[i] = filt[i] * row[iclamp(x + dx, 0, w - 1)];
    }
    if (tg != 1.0f)
        for (int k = 0; k < DPB * VW; ++k) qs[k] *= tg;
    for (int b = 0; b < DPB; ++b) q[b] = CAT(vload, VW)(b, qs);
    for (int b = 0; b < DAB; ++b) q[DPB + b] = fb[((size_t)y * w + x) * DAB + b];
#else
    __global const floatv* fv = (__global const floatv*)filt;
    floatv q0 = (floatv)(0.0f), q1 = (floatv)(0.0f), qa0 = (floatv)(0.0f), qa1 = (floatv)(0.0f);
    if (inside) {
        int i = 0;
        for (int dy = -R; dy <= R; ++dy) {
            __global const float* row = Bp + (size_t)(y + dy) * w + x;
            /* Unrolled (the sums keep their order, so the features are bit-identical): a tap
             * is one broadcast and DPB multiply-adds, without the loop's counter and test. */
#pragma unroll
            for (int dx = -R; dx <= R; ++dx, ++i) {
                const float v = row[dx];
                q0 += v * fv[i * DPB];
#if DPB > 1
                q1 += v * fv[i * DPB + 1];
#endif
            }
        }
    } else {
        int i = 0;
        for (int dy = -R; dy <= R; ++dy) {
            __global const float* row = Bp + (size_t)iclamp(y + dy, 0, h - 1) * w;
            for (int dx = -R; dx <= R; ++dx, ++i) {
                const float v = row[iclamp(x + dx, 0, w - 1)];
                q0 += v * fv[i * DPB];
#if DPB > 1
                q1 += v * fv[i * DPB + 1];
#endif
            }
        }
    }
    if (tg != 1.0f) { q0 *= tg; q1 *= tg; }
#if DAB > 0
    qa0 = fb[((size_t)y * w + x) * DAB];
#endif
#if DAB > 1
    qa1 = fb[((size_t)y * w + x) * DAB + 1];
#endif
#endif

    /* BestCoherenceMatch: S(q + d) - d over the 8 neighbours (and the jump ring). */
    const int ry[8] = {-1, -1, -1, 0, 0, 1, 1, 1};
    const int rx[8] = {-1, 0, 1, -1, 1, -1, 0, 1};
    const int2 s0 = S[y * w + x];
    const int2 cur = clamp_valid(s0, He, We);
    const float dcur = PDIST(cur);
    float dc = INFINITY;
    int2 pc = (int2)(R, R);
    for (int ring = 0; ring < 1 + JUMP2; ++ring) {
        const int j = ring == 0 ? 1 : jump;
        for (int o = 0; o < 8; ++o) {
            const int yy = iclamp(y + j * ry[o], 0, h - 1);
            const int xx = iclamp(x + j * rx[o], 0, w - 1);
            const int2 c = clamp_valid(S[yy * w + xx] - (int2)(j * ry[o], j * rx[o]), He, We);
            const float d = (c.x == cur.x && c.y == cur.y) ? dcur : PDIST(c);
            if (d < dc) { dc = d; pc = c; }
        }
    }

    /* BestApproximateMatch: current match, k-coherence sets, random search. */
    float da = dcur;
    int2 pa = cur;
#if K > 0
    const int ky[5] = {0, -1, 0, 0, 1};
    const int kx[5] = {0, 0, -1, 1, 0};
    for (int o = 0; o < 5; ++o) {
        const int yy = iclamp(y + ky[o], 0, h - 1);
        const int xx = iclamp(x + kx[o], 0, w - 1);
        const int2 s = S[yy * w + xx];
        __global const int2* ks = kset + ((size_t)s.x * We + s.y) * K;
        for (int j = 0; j < K; ++j) {
            const int2 c = clamp_valid(ks[j] - (int2)(ky[o], kx[o]), He, We);
            const float d = PDIST(c);
            if (d < da) { da = d; pa = c; }
        }
    }
#endif
    const uint gy = (uint)(y + oy), gx = (uint)(x + ox);
    for (int r = 0; r < rs_samples; ++r) {
        const int rad = (rs_radius >> r) > 1 ? (rs_radius >> r) : 1;
        const uint hv = hash4(key, gy, gx, (uint)r);
        const uint m = (uint)(2 * rad + 1);
        const int2 off = (int2)((int)((hv & 0xFFFFu) % m) - rad, (int)((hv >> 16) % m) - rad);
        const int2 c = clamp_valid(s0 + off, He, We);
        const float d = PDIST(c);
        if (d < da) { da = d; pa = c; }
    }

    const int2 best = (dc <= da * coh) ? pc : pa;
    Sout[y * w + x] = best;
    Bpout[y * w + x] = ex[(size_t)best.x * We + best.y];
}

/* Features of a fixed image (the scan's band B at a level): out[q] = sum_w filt[w] * img[q + w],
 * img is (h + 2R) x (w + 2R) (the domain and a margin), out (h, w, DAB blocks). Used for the
 * A/B term, once per level. A work item computes PX horizontally adjacent pixels, so each
 * filter tap is loaded once for all of them (every pixel's sum runs over the taps in the same
 * order as one pixel alone: the result does not depend on PX). */
#ifndef PX
#define PX 8
#endif
__kernel void project(
    __global const float* restrict img,
    __global const float* restrict filt,
    __global floatv* restrict out,
    const int h, const int w)
{
    const int x0 = PX * (int)get_global_id(0), y = (int)get_global_id(1);
    if (y >= h || x0 >= w) return;
    const int iw = w + 2 * R;
    __global const floatv* fv = (__global const floatv*)filt;
    floatv a0[PX], a1[PX];
    for (int p = 0; p < PX; ++p) { a0[p] = (floatv)(0.0f); a1[p] = (floatv)(0.0f); }
    /* The last item of a row may hang over the image: it reads the margin's columns (img has
     * 2R more), or fewer pixels where even those end. */
    const int np = (w - x0) < PX ? (w - x0) : PX;
    if (np == PX && x0 + PX - 1 + N - 1 < iw) {
        int i = 0;
        for (int dy = 0; dy < N; ++dy) {
            __global const float* row = img + (size_t)(y + dy) * iw + x0;
#pragma unroll
            for (int dx = 0; dx < N; ++dx, ++i) {
                const floatv f0 = fv[i * DAB];
#if DAB > 1
                const floatv f1 = fv[i * DAB + 1];
#endif
                for (int p = 0; p < PX; ++p) {
                    const float v = row[dx + p];
                    a0[p] += v * f0;
#if DAB > 1
                    a1[p] += v * f1;
#endif
                }
            }
        }
    } else {
        for (int p = 0; p < np; ++p) {
            int i = 0;
            for (int dy = 0; dy < N; ++dy) {
                __global const float* row = img + (size_t)(y + dy) * iw + x0 + p;
                for (int dx = 0; dx < N; ++dx, ++i) {
                    const float v = row[dx];
                    a0[p] += v * fv[i * DAB];
#if DAB > 1
                    a1[p] += v * fv[i * DAB + 1];
#endif
                }
            }
        }
    }
    for (int p = 0; p < np; ++p) {
        out[((size_t)y * w + x0 + p) * DAB] = a0[p];
#if DAB > 1
        out[((size_t)y * w + x0 + p) * DAB + 1] = a1[p];
#endif
    }
}

/* B' from the source map with the 3x3 seam vote (analogies.render_band): coords over a domain
 * (dh, dw), the box starting at (oy, ox) in it, values (He, We) with NCH channels. pv = 1: the
 * variance-preserving blend (Heitz & Neyret 2018), mean + sum w (v - mean) / sqrt(sum_ij w_i w_j
 * [p_i == p_j]) with w normalized, votes from one exemplar pixel counted as one. */
__kernel void vote(
    __global const int2* restrict S,
    __global const float* restrict values,
    __global float* restrict out,
    const int dh, const int dw, const int oy, const int ox, const int h, const int w,
    const int He, const int We, const int nch, const float w1, const float w2,
    const int pv, const float mean, const float half_exp)
{
    const int x = (int)get_global_id(0), y = (int)get_global_id(1);
    if (y >= h || x >= w) return;
    const int ys = y + oy, xs = x + ox;
    size_t src[9];
    float wts[9];
    float wsum = 0.0f;
    int i = 0;
    for (int dy = -1; dy <= 1; ++dy) {
        const int yy = iclamp(ys + dy, 0, dh - 1);
        for (int dx = -1; dx <= 1; ++dx, ++i) {
            const int xx = iclamp(xs + dx, 0, dw - 1);
            const int2 s = S[yy * dw + xx];
            const int cy = iclamp(s.x - (yy - ys), 0, He - 1);
            const int cx = iclamp(s.y - (xx - xs), 0, We - 1);
            src[i] = (size_t)cy * We + cx;
            wts[i] = (dy == 0 && dx == 0) ? 1.0f : ((dy == 0 || dx == 0) ? w1 : w2);
            wsum += wts[i];
        }
    }
    float den = 1.0f;
    if (pv) {
        /* sum_ij w_i w_j [p_i == p_j] = sum over distinct sources of (their weights' sum)^2 */
        float d2 = 0.0f;
        uint done = 0u;
        for (int a = 0; a < 9; ++a) {
            if (done & (1u << a)) continue;
            float g = wts[a];
            for (int b = a + 1; b < 9; ++b)
                if (!(done & (1u << b)) && src[b] == src[a]) {
                    g += wts[b];
                    done |= 1u << b;
                }
            d2 += g * g;
        }
        d2 /= wsum * wsum;
        den = half_exp == 0.5f ? sqrt(d2)
            : half_exp == 0.25f ? sqrt(sqrt(d2)) : exp2(half_exp * log2(d2)); /* d2 > 0; pow() took 2.3x the vote's time */
    }
    for (int c = 0; c < nch; ++c) {
        float acc = 0.0f;
        for (int k = 0; k < 9; ++k) acc += wts[k] * values[src[k] * nch + c];
        const float m = acc / wsum;
        out[((size_t)y * w + x) * nch + c] = pv ? mean + (m - mean) / den : m;
    }
}

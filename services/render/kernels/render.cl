// Point-light shading of a displacement tile, fused with the factor x factor box average.
// The arithmetic of services/render/shade.py:_shade_numpy (the reference), one work item per
// output pixel. Built with -DN_MU, -DMAX_LOBES, -DSET_STRIDE and, per configuration (so the
// loops unroll and the branches fold, which lets PoCL vectorize across work items):
// -DNLOBES (lobes used), -DNCH (output channels), -DFACTOR, -DDMODE (0: blurred heights,
// 1: given normals, 2: the specular normal), -DLIGHT_POS (0: direction, 1: position),
// -DHAS_IDX (per-pixel lobe sets), -DHAS_SS (a single-scattering term to add).
//
// Per lobe set (SET_STRIDE floats): eta, abar, F(v.h) for a distant light, then per lobe
// 1/m^2 and w/(pi m^2). For a distant light the half vector (``hdir``) and F are uniform and
// come from the host.
// Albedo maps: px_stride floats per pixel (0: one constant value per channel), ch channels.

#define INV_PI 0.31830988618379067f

inline float lookup(__global const float *tab, float mu) {
    float x = clamp(mu, 0.0f, 1.0f) * (float)(N_MU - 1);
    int i = min((int)x, N_MU - 2);
    float t = x - (float)i;
    return tab[i] * (1.0f - t) + tab[i + 1] * t;
}

__kernel void shade(
    __global const float *z,        // (h + 2 halo) x zw heights (um)
    __global const float *zb,       // the same, blurred (dmode 0)
    __global const float *dn,       // h x w x 3 diffuse normals (dmode 1)
    __global const uchar *idx,      // h x w lobe-set index (HAS_IDX)
    const int w, const int h, const int zw, const int halo,
    const float inv2dx,
    __global const float *sets,
    __global const float *tabs,     // N_MU per lobe set
    __global const float *spec, const int s_px, const int s_ch,
    __global const float *diff, const int d_px, const int d_ch,
    __global const float *sss, const int ss_px, const int ss_ch,
    const float4 light, const float4 hdir, const float irr_scale,
    const float dx, const float cx, const float cy,
    const float4 view,
    const float ks, const float kd, const float kss,
    __global float *out)
{
    const int ox = get_global_id(0), oy = get_global_id(1);
    const int factor = FACTOR;
    const int ow = w / factor, oh = h / factor;
    if (ox >= ow || oy >= oh) return;
    const float3 v = view.xyz;
    float acc0 = 0.0f, acc1 = 0.0f, acc2 = 0.0f;
    for (int sy = 0; sy < factor; ++sy) {
        for (int sx = 0; sx < factor; ++sx) {
            const int i = oy * factor + sy, j = ox * factor + sx;
            const int r = i + halo, c = j + halo;
            const float p = (z[r * zw + c + 1] - z[r * zw + c - 1]) * inv2dx;
            const float q = (z[(r - 1) * zw + c] - z[(r + 1) * zw + c]) * inv2dx;
            const float ninv = 1.0f / sqrt(1.0f + p * p + q * q);
            const float3 n = (float3)(-p * ninv, -q * ninv, ninv);
            float3 l;
            float irr = 1.0f;
            if (LIGHT_POS) {
                const float3 X = (float3)(cx + (float)j * dx, cy - (float)i * dx, z[r * zw + c]);
                const float3 d = light.xyz - X;
                const float d2 = dot(d, d);
                l = d * (1.0f / sqrt(d2));
                irr = irr_scale / d2;
            } else {
                l = light.xyz;
            }
            const int set = HAS_IDX ? (int)idx[i * w + j] : 0;
            __global const float *P = sets + set * SET_STRIDE;
            __global const float *tab = tabs + set * N_MU;
            const float eta = P[0], abar = P[1];
#if LIGHT_POS
            float3 hv = l + v;
            hv = hv * (1.0f / sqrt(dot(hv, hv)));
            const float vh = dot(hv, v);
            // exact dielectric Fresnel at v.h
            const float ci = clamp(vh, 0.0f, 1.0f);
            const float ct = sqrt(fmax(1.0f - (1.0f - ci * ci) / (eta * eta), 0.0f));
            const float rs = (ci - eta * ct) / (ci + eta * ct);
            const float rp = (eta * ci - ct) / (eta * ci + ct);
            const float F = 0.5f * (rs * rs + rp * rp);
#else
            const float3 hv = hdir.xyz;
            const float vh = hdir.w;
            const float F = P[2];
#endif
            const float nl = dot(n, l), nv = dot(n, v), nh = dot(n, hv);
            // Beckmann D (Walter et al. 2007, eq. 25)
            const float c2 = fmax(nh * nh, 1e-12f);
            const float tan2 = (1.0f - c2) / c2;
            float D = 0.0f;
            for (int k = 0; k < NLOBES; ++k) D += P[4 + 2 * k] * exp(-tan2 * P[3 + 2 * k]);
            D = nh > 0.0f ? D / (c2 * c2) : 0.0f;
            // Cook-Torrance shadowing-masking
            const float vhs = fmax(vh, 1e-6f);
            const float G = clamp(fmin(2.0f * nh * nv / vhs, 2.0f * nh * nl / vhs), 0.0f, 1.0f);
            const int ok = nl > 0.0f && nv > 0.0f;
            const float spec_geo = ok ? D * F * G / (4.0f * nv) * irr : 0.0f;
#if HAS_SS
            const float ss_geo = ok ? nl * irr * INV_PI : 0.0f;
#endif
            float3 nd;
            if (DMODE == 1) {
                const int o = (i * w + j) * 3;
                const float3 g = (float3)(dn[o], dn[o + 1], dn[o + 2]);
                const float len = sqrt(dot(g, g));
                nd = len > 0.0f ? g / len : (float3)(0.0f, 0.0f, 1.0f);
            } else if (DMODE == 0) {
                const float pd = (zb[r * zw + c + 1] - zb[r * zw + c - 1]) * inv2dx;
                const float qd = (zb[(r - 1) * zw + c] - zb[(r + 1) * zw + c]) * inv2dx;
                const float dinv = 1.0f / sqrt(1.0f + pd * pd + qd * qd);
                nd = (float3)(-pd * dinv, -qd * dinv, dinv);
            } else {
                nd = n;
            }
            const float mul = fmax(dot(nd, l), 0.0f), muv = fmax(dot(nd, v), 0.0f);
            const float diff_geo = mul * irr * INV_PI;
            const float a_dl = lookup(tab, mul), a_dv = lookup(tab, muv);
#if HAS_SS
            const float a_sl = lookup(tab, fmax(nl, 0.0f)), a_sv = lookup(tab, fmax(nv, 0.0f));
#endif
            const int pix = i * w + j;
            for (int ch = 0; ch < NCH; ++ch) {
                const float rho_s = spec[pix * s_px + min(ch, s_ch - 1)];
                const float rho_d = diff[pix * d_px + min(ch, d_ch - 1)];
#if HAS_SS
                const float rho_ss = sss[pix * ss_px + min(ch, ss_ch - 1)];
#endif
                const float tb = fmax(1.0f - rho_s * abar, 1e-6f);
                const float t_dl = fmax(1.0f - rho_s * a_dl, 0.0f), t_dv = fmax(1.0f - rho_s * a_dv, 0.0f);
                float val = ks * rho_s * spec_geo + kd * rho_d * t_dl * t_dv / tb * diff_geo;
#if HAS_SS
                const float t_sl = fmax(1.0f - rho_s * a_sl, 0.0f), t_sv = fmax(1.0f - rho_s * a_sv, 0.0f);
                val += kss * rho_ss * t_sl * t_sv / tb * ss_geo;
#endif
                if (ch == 0) acc0 += val; else if (ch == 1) acc1 += val; else acc2 += val;
            }
        }
    }
    const float inv = 1.0f / (float)(factor * factor);
    const int o = (oy * ow + ox) * NCH;
    out[o] = acc0 * inv;
    if (NCH > 1) out[o + 1] = acc1 * inv;
    if (NCH > 2) out[o + 2] = acc2 * inv;
}

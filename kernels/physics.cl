#line 1 "physics.cl"
// Physics on demand (issue 22): materials per brick, polychromatic transmission, scatter and
// noise on the image. Rust mirror: nodes/kernels/physics.rs (f32 steps in the same order; the
// noise in double, as nodes/physics/noise.rs).
#pragma OPENCL FP_CONTRACT OFF

// ---- Materials (a PreFilter op, in place on a HU brick) ------------------------------------

// g/cm^3 at hu: piecewise linear through np <= 4 points (HU, g/cm^3, slope to the next), the
// end segments extended, clamped at 0 (nodes/physics/materials.rs density_at).
float density_at(float hu, int np, float4 ph, float4 pr, float4 ps) {
    float h[4] = {ph.x, ph.y, ph.z, ph.w};
    float r[4] = {pr.x, pr.y, pr.z, pr.w};
    float s[4] = {ps.x, ps.y, ps.z, ps.w};
    int k = 1;
    while (k < np - 1 && h[k] <= hu) k++;
    return fmax(0.0f, r[k - 1] + (hu - h[k - 1]) * s[k - 1]);
}

// The density of material `shape.x` where the voxel is that material, else 0. Material k is
// the one for HU <= upper[k] (shape.y ascending bounds), the last above every bound.
__kernel void material_density(__global float* v, uint n, int4 shape, float4 upper, float4 ph,
                               float4 pr, float4 ps) {
    uint i = get_global_id(0);
    if (i >= n) return;
    float hu = v[i];
    float u[4] = {upper.x, upper.y, upper.z, upper.w};
    int m = 0;
    for (int k = 0; k < shape.y; k++) m += u[k] < hu ? 1 : 0;
    v[i] = m == shape.x ? density_at(hu, shape.z, ph, pr, ps) : 0.0f;
}

// The density of material `m` in a voxel coded from a label volume, 0 where it is another
// material: material k of density rho is stored as rho 2^(40k - 60), so the binary exponent
// names k (nodes/physics/labels.rs, the same integer steps).
__kernel void coded_density(__global float* v, uint n, int m) {
    uint i = get_global_id(0);
    if (i >= n) return;
    float x = v[i];
    int k = -1;
    if (x > 0.0f) k = ((int)((as_uint(x) >> 23) & 0xffu) - 127 + 80) / 40;
    v[i] = k == m ? x * as_float((uint)(60 - 40 * m + 127) << 23) : 0.0f;
}

// ---- Polychromatic transmission (the Polychromatic node) -----------------------------------

// -ln(I/I0) from CHANNELS line integrals of density (g/cm^3 mm), over `bins` bins of weight
// w[b] and coefficients c[b] (1/mm per g/cm^3), factored by the least attenuated bin so that
// nothing underflows (nodes/physics/transmission.rs BinTable::line_integral). With
// OUTPUT_INTENSITY, I/I0 instead. PACKED: l0 holds the CHANNELS planes, n floats apart (a
// material march's image); l1 to l3 are unused.
__kernel void polychromatic(__global float* out, __global const float* l0,
                            __global const float* l1, __global const float* l2,
                            __global const float* l3, uint n, uint bins,
                            __global const float* w, __global const float4* c, float total) {
    uint i = get_global_id(0);
    if (i >= n) return;
    float4 l = (float4)(l0[i], 0.0f, 0.0f, 0.0f);
#if PACKED
#define PLANE(k, lk) (l0[(size_t)(k) * n + i])
#else
#define PLANE(k, lk) ((lk)[i])
#endif
#if CHANNELS > 1
    l.y = PLANE(1, l1);
#endif
#if CHANNELS > 2
    l.z = PLANE(2, l2);
#endif
#if CHANNELS > 3
    l.w = PLANE(3, l3);
#endif
    float a_min = INFINITY;
    for (uint b = 0; b < bins; b++) {
        float4 k = c[b];
        a_min = fmin(a_min, k.x * l.x + k.y * l.y + k.z * l.z + k.w * l.w);
    }
    float s = 0.0f;
    for (uint b = 0; b < bins; b++) {
        float4 k = c[b];
        s += w[b] * exp(a_min - (k.x * l.x + k.y * l.y + k.z * l.z + k.w * l.w));
    }
    float li = a_min - log(s / total);
#if OUTPUT_INTENSITY
    out[i] = exp(-li);
#else
    out[i] = li;
#endif
}

// ---- Scatter (a GlobalFilter op): S = spr (q * k) / (1 * k), added to the primary ----------

// The scatter source q of each primary pixel (SINGLE: p ln(1/p), else p) and a field of ones
// to normalise the blur where the kernel leaves the image.
__kernel void scatter_source(__global const float* p, __global float* q, __global float* ones,
                             uint n, int single) {
    uint i = get_global_id(0);
    if (i >= n) return;
    float x = fmax(p[i], 0.0f);
    q[i] = single ? (x > 0.0f ? x * fmax(-log(x), 0.0f) : 0.0f) : x;
    ones[i] = 1.0f;
}

// p += spr * max(q / norm, 0): the blurred source over the blurred ones.
__kernel void scatter_add(__global float* p, uint n, __global const float* q,
                          __global const float* norm, float spr) {
    uint i = get_global_id(0);
    if (i >= n) return;
    float d = norm[i];
    p[i] = p[i] + spr * (d > 0.0f ? fmax(q[i] / d, 0.0f) : 0.0f);
}

// -ln(max(I/I0, floor)): a noisy intensity back to a line integral.
__kernel void line_integral_of(__global float* v, uint n, float floor_) {
    uint i = get_global_id(0);
    if (i >= n) return;
    v[i] = -log(fmax(v[i], floor_));
}

// ---- Noise (a GlobalFilter op): Poisson counts and Gaussian electronic noise per pixel ------
// Philox4x32-10 keyed by the seed at counters (pixel, j, stream, 0): the image depends on the
// seed and the pixel index alone. Inversion below lambda 10, PTRS above, Box-Muller; doubles,
// so a device without cl_khr_fp64 has no `noise` kernel (the rest of the file builds).

#ifdef cl_khr_fp64
#pragma OPENCL EXTENSION cl_khr_fp64 : enable

uint4 philox(uint4 c, uint2 k) {
    for (int round = 0; round < 10; round++) {
        if (round > 0) {
            k.x += 0x9E3779B9u;
            k.y += 0xBB67AE85u;
        }
        ulong p0 = (ulong)0xD2511F53u * c.x;
        ulong p1 = (ulong)0xCD9E8D57u * c.z;
        c = (uint4)((uint)(p1 >> 32) ^ c.y ^ k.x, (uint)p1, (uint)(p0 >> 32) ^ c.w ^ k.y,
                    (uint)p0);
    }
    return c;
}

double unit(uint hi, uint lo) {
    ulong x = ((ulong)(hi >> 5) << 26) | (ulong)(lo >> 6);
    return ((double)x + 0.5) * (1.0 / 9007199254740992.0);
}

double log_gamma(double x) {
    const double a[10] = {8.333333333333333e-02, -2.777777777777778e-03,
                          7.936507936507937e-04, -5.952380952380952e-04,
                          8.417508417508418e-04, -1.917526917526918e-03,
                          6.410256410256410e-03, -2.955065359477124e-02,
                          1.796443723688307e-01, -1.39243221690590e+00};
    if (x == 1.0 || x == 2.0) return 0.0;
    double x0 = x;
    long n = 0;
    if (x <= 7.0) {
        n = (long)(7.0 - x);
        x0 = x + (double)n;
    }
    double x2 = 1.0 / (x0 * x0);
    double gl0 = a[9];
    for (int k = 8; k >= 0; k--) {
        gl0 *= x2;
        gl0 += a[k];
    }
    double gl = gl0 / x0 + 0.5 * log(6.283185307179586) + (x0 - 0.5) * log(x0) - x0;
    for (long j = 0; j < n; j++) {
        gl -= log(x0 - 1.0);
        x0 -= 1.0;
    }
    return gl;
}

double poisson(double lambda, uint index, uint2 key) {
    if (lambda <= 0.0) return 0.0;
    if (lambda < 10.0) {
        uint4 b = philox((uint4)(index, 0u, 0u, 0u), key);
        double u = unit(b.x, b.y);
        double p = exp(-lambda);
        double f = p;
        double k = 0.0;
        while (u > f && k < 100.0) {
            k += 1.0;
            p *= lambda / k;
            f += p;
        }
        return k;
    }
    double slam = sqrt(lambda);
    double loglam = log(lambda);
    double b = 0.931 + 2.53 * slam;
    double a = -0.059 + 0.02483 * b;
    double invalpha = 1.1239 + 1.1328 / (b - 3.4);
    double vr = 0.9277 - 3.6224 / (b - 2.0);
    for (uint j = 0;; j++) {
        uint4 r = philox((uint4)(index, j, 0u, 0u), key);
        double u = unit(r.x, r.y) - 0.5;
        double v = unit(r.z, r.w);
        double us = 0.5 - fabs(u);
        double k = floor((2.0 * a / us + b) * u + lambda + 0.43);
        if (us >= 0.07 && v <= vr) return k;
        if (k < 0.0 || (us < 0.013 && v > us)) continue;
        double lhs = log(v) + log(invalpha) - log(a / (us * us) + b);
        if (lhs <= -lambda + k * loglam - log_gamma(k + 1.0)) return k;
    }
}

// seed: (low word, high word, 0, 0); photons: N0 and sigma as double bit patterns (lo, hi).
__kernel void noise(__global float* v, uint n, int4 seed, int4 photons) {
    uint i = get_global_id(0);
    if (i >= n) return;
    uint2 key = (uint2)((uint)seed.x, (uint)seed.y);
    double n0 = as_double(((ulong)(uint)photons.y << 32) | (ulong)(uint)photons.x);
    double sigma = as_double(((ulong)(uint)photons.w << 32) | (ulong)(uint)photons.z);
    double lambda = n0 * clamp((double)v[i], 0.0, 1e3);
    double k = poisson(lambda, i, key);
    if (sigma > 0.0) {
        uint4 b = philox((uint4)(i, 0u, 1u, 0u), key);
        double u1 = unit(b.x, b.y), u2 = unit(b.z, b.w);
        k += sigma * (sqrt(-2.0 * log(u1)) * cos(6.283185307179586 * u2));
    }
    v[i] = (float)(k / n0);
}
#endif

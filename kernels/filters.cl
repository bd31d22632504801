// Element-wise filters, in place, on bricks (pre-filters), tiles (post-filters) and images
// (global filters). A filter node copies its input to its output, then runs its operations on
// the output in order. Rust mirror: nodes/kernels/filters.rs.
#pragma OPENCL FP_CONTRACT OFF

// Linear HU -> attenuation (1/mm): mu = mu_water * (1 + HU / 1000), clamped at 0 (air and
// below attenuate nothing).
__kernel void hu_to_mu(__global float* v, uint n, float mu_water_per_mm) {
    uint i = get_global_id(0);
    if (i >= n) return;
    v[i] = fmax(0.0f, mu_water_per_mm * (1.0f + v[i] / 1000.0f));
}

__kernel void gain_offset(__global float* v, uint n, float gain, float offset) {
    uint i = get_global_id(0);
    if (i >= n) return;
    v[i] = v[i] * gain + offset;
}

// Voxels below `below` become 0 (for example keeping only bone).
__kernel void threshold(__global float* v, uint n, float below) {
    uint i = get_global_id(0);
    if (i >= n) return;
    v[i] = v[i] < below ? 0.0f : v[i];
}

// Named clamp_range: `clamp` is an OpenCL built-in.
__kernel void clamp_range(__global float* v, uint n, float low, float high) {
    uint i = get_global_id(0);
    if (i >= n) return;
    v[i] = fmin(fmax(v[i], low), high);
}

// Beer-Lambert: transmitted fraction exp(-integral). exp underflows to 0 on dense paths,
// never to NaN.
__kernel void beer_lambert(__global float* v, uint n) {
    uint i = get_global_id(0);
    if (i >= n) return;
    v[i] = exp(-v[i]);
}

__kernel void invert(__global float* v, uint n) {
    uint i = get_global_id(0);
    if (i >= n) return;
    v[i] = 1.0f - v[i];
}

// Maps [low, high] to [0, 65535] (clamped, rounded half to even): the 16-bit display window.
// With AUTO_WINDOW, low and high come from limits[0], limits[1] (see min_max).
__kernel void window16(__global float* v, uint n, float low, float high, __global const float* limits) {
    uint i = get_global_id(0);
    if (i >= n) return;
#if AUTO_WINDOW
    low = limits[0];
    high = limits[1];
#endif
    float span = high - low;
    float x = span > 0.0f ? (v[i] - low) / span : 0.0f;
    v[i] = rint(clamp(x, 0.0f, 1.0f) * 65535.0f);
}

// Maps [low, low + span] to [0, 1], clamped (a window/level). With AUTO_WINDOW, the image's
// own range: low = limits[0], span = limits[1] - limits[0] (see min_max); a flat image gives 0.
__kernel void unit_window(__global float* v, uint n, float low, float span, __global const float* limits) {
    uint i = get_global_id(0);
    if (i >= n) return;
#if AUTO_WINDOW
    low = limits[0];
    span = limits[1] - limits[0];
#endif
    float x = span > 0.0f ? (v[i] - low) / span : 0.0f;
    v[i] = clamp(x, 0.0f, 1.0f);
}

// x^gamma on [0, 1]: values are clamped first, so the curve is defined everywhere.
__kernel void gamma_curve(__global float* v, uint n, float gamma) {
    uint i = get_global_id(0);
    if (i >= n) return;
    v[i] = pow(clamp(v[i], 0.0f, 1.0f), gamma);
}

// Minimum and maximum of v into limits[0..2]; run as one work-group of WG items.
#ifndef WG
#define WG 256
#endif
__kernel void min_max(__global const float* v, uint n, __global float* limits) {
    __local float lmin[WG];
    __local float lmax[WG];
    uint l = get_local_id(0);
    float a = INFINITY, b = -INFINITY;
    for (uint i = l; i < n; i += WG) {
        a = fmin(a, v[i]);
        b = fmax(b, v[i]);
    }
    lmin[l] = a;
    lmax[l] = b;
    barrier(CLK_LOCAL_MEM_FENCE);
    for (uint s = WG / 2; s > 0; s >>= 1) {
        if (l < s) {
            lmin[l] = fmin(lmin[l], lmin[l + s]);
            lmax[l] = fmax(lmax[l], lmax[l + s]);
        }
        barrier(CLK_LOCAL_MEM_FENCE);
    }
    if (l == 0) {
        limits[0] = lmin[0];
        limits[1] = lmax[0];
    }
}

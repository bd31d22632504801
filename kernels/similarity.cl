#line 2 "similarity.cl" // (the next line is line 2: ProgramSource::labelled adds its own #line 1)
// Similarity between a rendered DRR and a target, on the device: only the moments cross to the
// host. Rust mirror and host driver: nodes/register/device.rs; the metrics built on the
// moments: nodes/register/metric.rs.
//
// `moments` reduces six weighted sums over the pixels,
//   [sum w, sum w a, sum w b, sum w a^2, sum w b^2, sum w a b],  a = moving - A0, b = target - B0,
// one set per work-group (a tree in local memory); the host adds the groups' sets in double.
// The shifts A0 and B0 (the target's mean, a guess of the DRR's) keep the float sums of squares
// from cancelling. NCC, and each gradient component's NCC, follow from the six sums.
// `sobel` makes the x and y gradients (zero on the border) the gradient NCC correlates.
//
// Defines: WG, the work-group size the host launches with (a power of two).
#pragma OPENCL FP_CONTRACT OFF

#ifndef WG
#define WG 128
#endif

#define MOMENTS 6

__kernel __attribute__((reqd_work_group_size(WG, 1, 1)))
void moments(__global const float* moving, __global const float* target,
             __global const float* weight, uint n, float a0, float b0,
             __global float* partials) {
    __local float scratch[MOMENTS * WG];
    const uint lid = get_local_id(0);
    const uint stride = get_global_size(0);
    float s[MOMENTS] = {0.0f, 0.0f, 0.0f, 0.0f, 0.0f, 0.0f};
    // Grid-stride: item l of group g takes pixels g * WG + l, then every `stride` after.
    for (uint i = get_global_id(0); i < n; i += stride) {
        const float w = weight[i];
        const float a = moving[i] - a0;
        const float b = target[i] - b0;
        const float wa = w * a;
        const float wb = w * b;
        s[0] += w;
        s[1] += wa;
        s[2] += wb;
        s[3] += wa * a;
        s[4] += wb * b;
        s[5] += wa * b;
    }
    for (int k = 0; k < MOMENTS; k++) {
        scratch[k * WG + lid] = s[k];
    }
    barrier(CLK_LOCAL_MEM_FENCE);
    for (uint span = WG / 2; span > 0; span >>= 1) {
        if (lid < span) {
            for (int k = 0; k < MOMENTS; k++) {
                scratch[k * WG + lid] += scratch[k * WG + lid + span];
            }
        }
        barrier(CLK_LOCAL_MEM_FENCE);
    }
    if (lid == 0) {
        const uint g = get_group_id(0);
        for (int k = 0; k < MOMENTS; k++) {
            partials[g * MOMENTS + k] = scratch[k * WG];
        }
    }
}

// Launched over (cols, rows).
__kernel void sobel(__global const float* image, uint rows, uint cols, __global float* gx,
                    __global float* gy) {
    const uint c = get_global_id(0);
    const uint r = get_global_id(1);
    if (r >= rows || c >= cols) {
        return;
    }
    const uint i = r * cols + c;
    if (r == 0 || c == 0 || r + 1 == rows || c + 1 == cols) {
        gx[i] = 0.0f;
        gy[i] = 0.0f;
        return;
    }
#define AT(dr, dc) image[(r + (dr)) * cols + (c + (dc))]
    // The same order of additions as metric.rs's `sobel`.
    gx[i] = (AT(-1, 1) + 2.0f * AT(0, 1) + AT(1, 1)) - (AT(-1, -1) + 2.0f * AT(0, -1) + AT(1, -1));
    gy[i] = (AT(1, -1) + 2.0f * AT(1, 0) + AT(1, 1)) - (AT(-1, -1) + 2.0f * AT(-1, 0) + AT(-1, 1));
#undef AT
}

#line 2 "similarity.cl" // (the next line is line 2: ProgramSource::labelled adds its own #line 1)
// Similarity between a rendered DRR (the "moving" image) and a target, on the device, so that
// only a few hundred floats cross to the host per candidate pose. The graph node that records
// these launches: nodes/vocab/similarity.rs; their CPU mirrors: nodes/kernels/similarity.rs; the
// f64 references of the metrics built on them: nodes/register/metric.rs.
//
// Every target-side array (the target, its weights, its gradients, its bin coordinates) lives
// in one buffer `data` uploaded at setup, at the offsets the node passes (`*_at`, in floats).
// Results go to the node's output `out` at offsets too; kernels that need an earlier kernel's
// partial sums (the global moments, the range) add them up themselves in local memory.
//
//   moments        six weighted sums per work-group: [w, w a, w b, w a^2, w b^2, w a b] with
//                  a = moving - a0, b = target - b0 (NCC, and each gradient component's NCC)
//   sobel          the x and y gradients of the moving image (0 on the border)
//   patch_ncc      mNCC's patches: per patch a two-pass (mean, then centred) NCC with the
//                  variance epsilons, summed per work-group
//   masked_range   the moving image's [min, max] where the weight is > 0, per work-group
//   joint_histogram  MI's Parzen (cubic B-spline) joint histogram, per work-group
//   hist_reduce    the work-groups' histograms added
//   residual       z(moving) - z(target) on the mask, 0 elsewhere
//
// A frame of several views (a batch of candidate poses) holds their images one after the other:
// `moving_at` (and sobel's `image_at` / `gradient_at`, the histogram's `partials_at`) is where
// this launch's view starts, in floats; the node launches the kernels once per view.
//
// Defines: WG, the work-group size of the reductions (a power of two); BINS, the histogram's
// bins (its work-group size).
#pragma OPENCL FP_CONTRACT OFF

#ifndef WG
#define WG 128
#endif
#ifndef BINS
#define BINS 32
#endif

#define MOMENTS 6
// Pixels whose mean is the moving image's shift a0: keeps the float sums of squares from
// cancelling (the DRR's level is unknown until it is rendered).
#define SHIFT_SAMPLES 16

float shift_of(__global const float* x, uint n) {
    float s = 0.0f;
    for (uint k = 0; k < SHIFT_SAMPLES; k++) {
        s += x[(uint)(((ulong)(2 * k + 1) * n) / (2 * SHIFT_SAMPLES))];
    }
    return s / (float)SHIFT_SAMPLES;
}

// The global moments from `groups` partial sets at out[at...], in local memory (item 0 adds
// them in order; every item waits for it).
void global_moments(__global const float* out, uint at, uint groups, __local float* m) {
    if (get_local_id(0) == 0) {
        float s[MOMENTS] = {0.0f, 0.0f, 0.0f, 0.0f, 0.0f, 0.0f};
        for (uint g = 0; g < groups; g++) {
            for (int k = 0; k < MOMENTS; k++) {
                s[k] += out[at + g * MOMENTS + k];
            }
        }
        for (int k = 0; k < MOMENTS; k++) {
            m[k] = s[k];
        }
    }
    barrier(CLK_LOCAL_MEM_FENCE);
}

// Launched over groups * WG items (grid-stride). shift_moving: 1 subtracts shift_of(moving),
// 0 nothing (gradients, whose mean is about 0).
__kernel __attribute__((reqd_work_group_size(WG, 1, 1)))
void moments(__global const float* moving, __global const float* data, uint target_at,
             uint weight_at, uint n, uint shift_moving, float b0, __global float* out,
             uint out_at, uint moving_at) {
    __local float scratch[MOMENTS * WG];
    moving += moving_at;
    const uint lid = get_local_id(0);
    const uint stride = get_global_size(0);
    const float a0 = shift_moving ? shift_of(moving, n) : 0.0f;
    float s[MOMENTS] = {0.0f, 0.0f, 0.0f, 0.0f, 0.0f, 0.0f};
    // Grid-stride: item l of group g takes pixels g * WG + l, then every `stride` after.
    for (uint i = get_global_id(0); i < n; i += stride) {
        const float w = data[weight_at + i];
        const float a = moving[i] - a0;
        const float b = data[target_at + i] - b0;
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
            out[out_at + g * MOMENTS + k] = scratch[k * WG];
        }
    }
}

// Launched over (cols, rows).
__kernel void sobel(__global const float* image, uint rows, uint cols, __global float* gx,
                    __global float* gy, uint image_at, uint gradient_at) {
    image += image_at;
    gx += gradient_at;
    gy += gradient_at;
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

// mNCC's patch term: the patches are `size` x `size` with top-left pixel corners[k] (row-major
// index; the target's mask chose them at setup). Per patch, the weighted means, then the
// centred sums: cov / sqrt((var_a + eps_a) (var_b + eps_b)), eps = PATCH_EPSILON x each image's
// variance on the mask (eps_b from the host, eps_a from the global moments at out[moments_at]).
// Launched over groups * WG items (grid-stride over the patches); each group's sum goes to
// out[patch_at + group].
__kernel __attribute__((reqd_work_group_size(WG, 1, 1)))
void patch_ncc(__global const float* moving, __global const float* data, uint target_at,
               uint weight_at, uint cols, uint size, __global const uint* corners,
               uint corners_at, uint patches, float eps_rel, float eps_b, uint moments_at, uint moment_groups,
               __global float* out, uint patch_at, uint moving_at) {
    __local float m[MOMENTS];
    moving += moving_at;
    __local float scratch[WG];
    const uint lid = get_local_id(0);
    global_moments(out, moments_at, moment_groups, m);
    // The variance does not depend on the shift: (sum w a^2 - (sum w a)^2 / sum w) / sum w.
    const float var_a = m[0] > 0.0f ? fmax(0.0f, (m[3] - m[1] * m[1] / m[0]) / m[0]) : 0.0f;
    const float eps_a = eps_rel * var_a;
    float sum = 0.0f;
    for (uint p = get_global_id(0); p < patches && eps_a > 0.0f; p += get_global_size(0)) {
        const uint corner = corners[corners_at + p];
        float sw = 0.0f, sa = 0.0f, sb = 0.0f;
        for (uint r = 0; r < size; r++) {
            for (uint c = 0; c < size; c++) {
                const uint i = corner + r * cols + c;
                const float w = data[weight_at + i];
                sw += w;
                sa += w * moving[i];
                sb += w * data[target_at + i];
            }
        }
        const float pa = sa / sw;
        const float pb = sb / sw;
        float cov = 0.0f, va = 0.0f, vb = 0.0f;
        for (uint r = 0; r < size; r++) {
            for (uint c = 0; c < size; c++) {
                const uint i = corner + r * cols + c;
                const float w = data[weight_at + i];
                const float da = moving[i] - pa;
                const float db = data[target_at + i] - pb;
                cov += w * da * db;
                va += w * da * da;
                vb += w * db * db;
            }
        }
        sum += (cov / sw) / sqrt((va / sw + eps_a) * (vb / sw + eps_b));
    }
    scratch[lid] = sum;
    barrier(CLK_LOCAL_MEM_FENCE);
    for (uint span = WG / 2; span > 0; span >>= 1) {
        if (lid < span) {
            scratch[lid] += scratch[lid + span];
        }
        barrier(CLK_LOCAL_MEM_FENCE);
    }
    if (lid == 0) {
        out[patch_at + get_group_id(0)] = scratch[0];
    }
}

// The moving image's [min, max] over the pixels of weight > 0, one pair per group at
// out[range_at + 2 group]. Launched over groups * WG items (grid-stride).
__kernel __attribute__((reqd_work_group_size(WG, 1, 1)))
void masked_range(__global const float* moving, __global const float* data, uint weight_at,
                  uint n, __global float* out, uint range_at, uint moving_at) {
    __local float lo[WG];
    moving += moving_at;
    __local float hi[WG];
    const uint lid = get_local_id(0);
    float a = INFINITY, b = -INFINITY;
    for (uint i = get_global_id(0); i < n; i += get_global_size(0)) {
        if (data[weight_at + i] > 0.0f) {
            a = fmin(a, moving[i]);
            b = fmax(b, moving[i]);
        }
    }
    lo[lid] = a;
    hi[lid] = b;
    barrier(CLK_LOCAL_MEM_FENCE);
    for (uint span = WG / 2; span > 0; span >>= 1) {
        if (lid < span) {
            lo[lid] = fmin(lo[lid], lo[lid + span]);
            hi[lid] = fmax(hi[lid], hi[lid + span]);
        }
        barrier(CLK_LOCAL_MEM_FENCE);
    }
    if (lid == 0) {
        out[range_at + 2 * get_group_id(0)] = lo[0];
        out[range_at + 2 * get_group_id(0) + 1] = hi[0];
    }
}

// The cubic B-spline, support (-2, 2).
float bspline3(float u) {
    u = fabs(u);
    if (u < 1.0f) {
        return (4.0f - 6.0f * u * u + 3.0f * u * u * u) / 6.0f;
    }
    if (u < 2.0f) {
        const float v = 2.0f - u;
        return v * v * v / 6.0f;
    }
    return 0.0f;
}

// The first of the four bins a value at bin coordinate t adds to.
int first_bin(float t) {
    return clamp((int)floor(t) - 1, 0, BINS - 4);
}

// MI's joint histogram (row: the moving image's bin). The moving image's bin coordinate maps
// its range on the mask (from masked_range's groups at out[range_at]) to [1, BINS - 2]; the
// target's (data[tbin_at + i]) was made alike at setup. Group g takes pixels [g chunk,
// (g + 1) chunk); its item p owns row p of a local histogram, so no two items add to one cell.
// Launched as groups of BINS items; group g's histogram goes to partials[g BINS^2 ...].
__kernel __attribute__((reqd_work_group_size(BINS, 1, 1)))
void joint_histogram(__global const float* moving, __global const float* data, uint tbin_at,
                     uint weight_at, uint n, uint chunk, __global const float* out,
                     uint range_at, uint range_groups, __global float* partials,
                     uint moving_at, uint partials_at) {
    __local float h[BINS * BINS];
    moving += moving_at;
    partials += partials_at;
    __local float range[2];
    const uint p = get_local_id(0);
    for (uint k = p; k < BINS * BINS; k += BINS) {
        h[k] = 0.0f;
    }
    if (p == 0) {
        float a = INFINITY, b = -INFINITY;
        for (uint g = 0; g < range_groups; g++) {
            a = fmin(a, out[range_at + 2 * g]);
            b = fmax(b, out[range_at + 2 * g + 1]);
        }
        range[0] = a;
        range[1] = b;
    }
    barrier(CLK_LOCAL_MEM_FENCE);
    const float lo = range[0];
    const float span = range[1] - range[0];
    const uint begin = get_group_id(0) * chunk;
    const uint end = min(n, begin + chunk);
    for (uint i = begin; i < end; i++) {
        const float w = data[weight_at + i];
        if (w <= 0.0f) {
            continue;
        }
        const float ta =
            span > 0.0f ? clamp((moving[i] - lo) / span, 0.0f, 1.0f) * (float)(BINS - 3) + 1.0f
                        : 1.0f;
        const int ka = first_bin(ta);
        if ((int)p < ka || (int)p > ka + 3) {
            continue;
        }
        const float wa = w * bspline3((float)p - ta);
        const float tb = data[tbin_at + i];
        const int kb = first_bin(tb);
        for (int j = 0; j < 4; j++) {
            h[p * BINS + kb + j] += wa * bspline3((float)(kb + j) - tb);
        }
    }
    barrier(CLK_LOCAL_MEM_FENCE);
    for (uint k = p; k < BINS * BINS; k += BINS) {
        partials[get_group_id(0) * BINS * BINS + k] = h[k];
    }
}

// The groups' histograms added, into out[hist_at ...]. Launched over `cells` items.
__kernel void hist_reduce(__global const float* partials, uint groups, uint cells,
                          __global float* out, uint hist_at, uint partials_at) {
    partials += partials_at;
    const uint k = get_global_id(0);
    if (k >= cells) {
        return;
    }
    float s = 0.0f;
    for (uint g = 0; g < groups; g++) {
        s += partials[g * cells + k];
    }
    out[hist_at + k] = s;
}

// z(moving) - z(target) where the weight is > 0 (0 elsewhere), z standardised by the intensity
// moments at out[moments_at] (a0: shift_of(moving), b0 as they were made with). Launched over
// groups of WG items covering n.
__kernel __attribute__((reqd_work_group_size(WG, 1, 1)))
void residual(__global const float* moving, __global const float* data, uint target_at,
              uint weight_at, uint n, float b0, uint moments_at, uint moment_groups,
              __global float* out, uint residual_at, uint moving_at) {
    __local float m[MOMENTS];
    moving += moving_at;
    global_moments(out, moments_at, moment_groups, m);
    const uint i = get_global_id(0);
    if (i >= n) {
        return;
    }
    const float a0 = shift_of(moving, n);
    const float w = m[0] > 0.0f ? m[0] : 1.0f;
    const float mean_a = m[1] / w;
    const float mean_b = m[2] / w;
    const float sd_a = sqrt(fmax(0.0f, m[3] / w - mean_a * mean_a));
    const float sd_b = sqrt(fmax(0.0f, m[4] / w - mean_b * mean_b));
    const float za = sd_a > 0.0f ? (moving[i] - a0 - mean_a) / sd_a : 0.0f;
    const float zb = sd_b > 0.0f ? (data[target_at + i] - b0 - mean_b) / sd_b : 0.0f;
    out[residual_at + i] = data[weight_at + i] > 0.0f ? za - zb : 0.0f;
}

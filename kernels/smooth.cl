// Neighbourhood filters: separable Gaussian passes over bricks and images, and box-average
// downsampling of bricks. Values outside the buffer count as 0. Taps come from a host-computed
// weight buffer (normalised in f64), so devices and the Rust mirror (nodes/kernels/smooth.rs)
// use bit-identical weights and add them in the same order.
#pragma OPENCL FP_CONTRACT OFF

// One axis of a separable 3D Gaussian over a brick of dims.xyz voxels (x fastest), along axis
// dims.w: dst[i] = sum over k in [-radius, radius] of w[w0 + k + radius] * src[i + k e_axis],
// skipping taps outside the brick.
__kernel void gauss3d_pass(__global const float* src, __global float* dst, int4 dims,
                           __global const float* w, int w0, int radius) {
    int x = get_global_id(0), y = get_global_id(1), z = get_global_id(2);
    if (x >= dims.x || y >= dims.y || z >= dims.z) return;
    int p = dims.w == 0 ? x : (dims.w == 1 ? y : z);
    int len = dims.w == 0 ? dims.x : (dims.w == 1 ? dims.y : dims.z);
    long stride = dims.w == 0 ? 1 : (dims.w == 1 ? (long)dims.x : (long)dims.x * dims.y);
    long i = x + (long)dims.x * (y + (long)dims.y * z);
    float acc = 0.0f;
    for (int k = -radius; k <= radius; k++) {
        int q = p + k;
        if (q < 0 || q >= len) continue;
        acc += w[w0 + k + radius] * src[i + k * stride];
    }
    dst[i] = acc;
}

// Box average of factor^3 fine voxels into each coarse voxel. src holds src_dims.xyz fine
// voxels, factor = src_dims.w; coarse voxel (cx, cy, cz) covers fine voxels base + factor c +
// [0, factor) per axis; fine voxels beyond src_dims (outside the volume) count as 0.
__kernel void downsample3d(__global const float* src, __global float* dst, int4 src_dims,
                           int4 base, int4 dst_dims) {
    int cx = get_global_id(0), cy = get_global_id(1), cz = get_global_id(2);
    if (cx >= dst_dims.x || cy >= dst_dims.y || cz >= dst_dims.z) return;
    int f = src_dims.w;
    float acc = 0.0f;
    for (int dz = 0; dz < f; dz++) {
        int z = base.z + f * cz + dz;
        if (z >= src_dims.z) break;
        for (int dy = 0; dy < f; dy++) {
            int y = base.y + f * cy + dy;
            if (y >= src_dims.y) break;
            for (int dx = 0; dx < f; dx++) {
                int x = base.x + f * cx + dx;
                if (x >= src_dims.x) break;
                acc += src[x + (long)src_dims.x * (y + (long)src_dims.y * z)];
            }
        }
    }
    dst[cx + (long)dst_dims.x * (cy + (long)dst_dims.y * cz)] = acc / (float)(f * f * f);
}

// One axis of a separable 2D Gaussian from a tile covering detector rectangle src_rect to one
// covering dst_rect (rects: row0, col0, rows, cols; tiles packed row by row). taps = (w0,
// radius, axis: 0 along columns, 1 along rows). Pixels outside src_rect count as 0.
__kernel void gauss2d_pass(__global const float* src, __global float* dst, int4 src_rect,
                           int4 dst_rect, __global const float* w, int4 taps) {
    int c = get_global_id(0), r = get_global_id(1);
    if (c >= dst_rect.w || r >= dst_rect.z) return;
    int gr = dst_rect.x + r, gc = dst_rect.y + c;
    int w0 = taps.x, radius = taps.y;
    float acc = 0.0f;
    for (int k = -radius; k <= radius; k++) {
        int sr = gr - src_rect.x + (taps.z == 1 ? k : 0);
        int sc = gc - src_rect.y + (taps.z == 0 ? k : 0);
        if (sr < 0 || sr >= src_rect.z || sc < 0 || sc >= src_rect.w) continue;
        acc += w[w0 + k + radius] * src[(long)sr * src_rect.w + sc];
    }
    dst[(long)r * dst_rect.w + c] = acc;
}

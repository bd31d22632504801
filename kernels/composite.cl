// Sort-last compositing: line integrals are additive, so the image is the sum of the tiles.
// Rust mirror: nodes/kernels/composite.rs.
#pragma OPENCL FP_CONTRACT OFF

__kernel void zero(__global float* dst, uint n) {
    uint i = get_global_id(0);
    if (i < n) dst[i] = 0.0f;
}

// Adds a tile covering rows [rect.x, rect.x + rect.z) and columns [rect.y, rect.y + rect.w)
// into an image with `cols` columns. A batch (global size z: its views) adds tile v, the v-th
// rectangle of the tile buffer, into image v, `pixels` floats after image v - 1.
__kernel void accumulate(__global float* image, __global const float* tile, int4 rect, uint cols, uint pixels) {
    int c = get_global_id(0), r = get_global_id(1);
    size_t v = get_global_id(2);
    if (c >= rect.w || r >= rect.z) return;
    image[v * pixels + (size_t)(rect.x + r) * cols + (size_t)(rect.y + c)] +=
        tile[(v * (size_t)rect.z + (size_t)r) * (size_t)rect.w + (size_t)c];
}

// One tile alone: writes the whole image, the tile inside its rectangle and 0 outside, as zero
// and accumulate would (0 + x, so -0 and NaN come out as they would), in one launch instead of
// two. Global size: cols, rows, views.
__kernel void place(__global float* image, __global const float* tile, int4 rect, uint cols, uint pixels) {
    int c = get_global_id(0), r = get_global_id(1);
    size_t v = get_global_id(2);
    if (c >= (int)cols || (size_t)r * cols >= pixels) return;
    int tr = r - rect.x, tc = c - rect.y;
    float x = 0.0f;
    if (tr >= 0 && tr < rect.z && tc >= 0 && tc < rect.w)
        x += tile[(v * (size_t)rect.z + (size_t)tr) * (size_t)rect.w + (size_t)tc];
    image[v * pixels + (size_t)r * cols + (size_t)c] = x;
}

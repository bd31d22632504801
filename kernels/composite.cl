// Sort-last compositing: line integrals are additive, so the image is the sum of the tiles.
// Rust mirror: nodes/kernels/composite.rs.
#pragma OPENCL FP_CONTRACT OFF

__kernel void zero(__global float* dst, uint n) {
    uint i = get_global_id(0);
    if (i < n) dst[i] = 0.0f;
}

// Adds a tile covering rows [rect.x, rect.x + rect.z) and columns [rect.y, rect.y + rect.w)
// into an image with `cols` columns.
__kernel void accumulate(__global float* image, __global const float* tile, int4 rect, uint cols) {
    int c = get_global_id(0), r = get_global_id(1);
    if (c >= rect.w || r >= rect.z) return;
    image[(size_t)(rect.x + r) * cols + (size_t)(rect.y + c)] += tile[r * rect.w + c];
}

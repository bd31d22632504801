// The guard against silent zeros (see nodes/vocab/guard.rs): the smallest value of each
// occupancy block, over the same voxels `occupancy` in march.cl reads (the block and its
// one-voxel apron on the high side). A block whose smallest value is positive is solid: every
// ray that crosses it far enough must come back nonzero.
//
// Rust mirror: nodes/kernels/guard.rs.
#pragma OPENCL FP_CONTRACT OFF

__kernel void block_min(__global const float* vol, int4 dims, __global float* out, int4 blocks) {
    int bx = get_global_id(0), by = get_global_id(1), bz = get_global_id(2);
    if (bx >= blocks.x || by >= blocks.y || bz >= blocks.z) return;
    int s = 1 << blocks.w;
    float m = INFINITY;
    for (int z = bz * s; z < min(bz * s + s + 1, dims.z); ++z)
        for (int y = by * s; y < min(by * s + s + 1, dims.y); ++y)
            for (int x = bx * s; x < min(bx * s + s + 1, dims.x); ++x)
                m = fmin(m, vol[((size_t)z * (size_t)dims.y + (size_t)y) * (size_t)dims.x + (size_t)x]);
    out[(bz * blocks.y + by) * blocks.x + bx] = m;
}

// Copies up to four pixels of a tile (index < 0: none), the witnesses of a tile that stays on
// its device (added there, so the host never sees it whole): each the sum of its `planes`
// planes, `plane` floats apart (a material march's tile; 1 plane otherwise). One work item per
// pixel.
__kernel void pick(__global const float* tile, int4 at, __global float* out, uint plane, int planes) {
    int i = get_global_id(0);
    if (i >= 4) return;
    int k = i == 0 ? at.x : i == 1 ? at.y : i == 2 ? at.z : at.w;
    float v = 0.0f;
    for (int m = 0; m < planes && k >= 0; ++m) v += tile[(size_t)k + (size_t)m * plane];
    out[i] = v;
}

// Ray march of one brick into one tile.
//
// Coordinates are voxel indices of the whole volume (voxel (i,j,k) has its centre at
// (i,j,k)), so every brick samples the same global lattice along a ray and bricks add up to
// the unsplit volume exactly. Sample k of a ray sits at t_k = (k + 0.5) * dt, t measured from
// the ray origin; a brick takes the samples with t_k in [t_enter, t_exit) of its region.
//
// Specialisation:
//   MODEL    0 nearest, 1 trilinear
//   SAMPLER  0 buffer (CPU devices: software image sampling is slow), 1 image3d (GPUs)
//
// Rust mirror: nodes/kernels.rs (march_cpu). Keep the arithmetic in the same order: with
// FP_CONTRACT off and correctly rounded division the two agree to the last bit.
#pragma OPENCL FP_CONTRACT OFF

#ifndef MODEL
#define MODEL 1
#endif
#ifndef SAMPLER
#define SAMPLER 0
#endif

#if SAMPLER == 1
__constant sampler_t vol_sampler = CLK_NORMALIZED_COORDS_FALSE | CLK_ADDRESS_CLAMP |
#if MODEL == 1
    CLK_FILTER_LINEAR;
#else
    CLK_FILTER_NEAREST;
#endif
#define VOLUME_ARG __read_only image3d_t vol
#else
#define VOLUME_ARG __global const float* vol
#endif

#if SAMPLER == 0
inline float voxel(__global const float* vol, int4 dims, int x, int y, int z) {
    if (x < 0 || y < 0 || z < 0 || x >= dims.x || y >= dims.y || z >= dims.z) return 0.0f;
    return vol[((size_t)z * (size_t)dims.y + (size_t)y) * (size_t)dims.x + (size_t)x];
}
#endif

// Value at global position p. `origin` is the global index of the brick's first stored voxel.
inline float sample(VOLUME_ARG, int4 origin, int4 dims, float px, float py, float pz) {
#if SAMPLER == 1
    float4 q = (float4)(px - (float)origin.x + 0.5f, py - (float)origin.y + 0.5f, pz - (float)origin.z + 0.5f, 0.0f);
    return read_imagef(vol, vol_sampler, q).x;
#elif MODEL == 0
    int x = (int)floor(px + 0.5f) - origin.x;
    int y = (int)floor(py + 0.5f) - origin.y;
    int z = (int)floor(pz + 0.5f) - origin.z;
    return voxel(vol, dims, x, y, z);
#else
    float fx = floor(px), fy = floor(py), fz = floor(pz);
    float wx = px - fx, wy = py - fy, wz = pz - fz;
    int x = (int)fx - origin.x, y = (int)fy - origin.y, z = (int)fz - origin.z;
    float c000 = voxel(vol, dims, x, y, z),         c100 = voxel(vol, dims, x + 1, y, z);
    float c010 = voxel(vol, dims, x, y + 1, z),     c110 = voxel(vol, dims, x + 1, y + 1, z);
    float c001 = voxel(vol, dims, x, y, z + 1),     c101 = voxel(vol, dims, x + 1, y, z + 1);
    float c011 = voxel(vol, dims, x, y + 1, z + 1), c111 = voxel(vol, dims, x + 1, y + 1, z + 1);
    float c00 = c000 + wx * (c100 - c000), c10 = c010 + wx * (c110 - c010);
    float c01 = c001 + wx * (c101 - c001), c11 = c011 + wx * (c111 - c011);
    float c0 = c00 + wy * (c10 - c00), c1 = c01 + wy * (c11 - c01);
    return c0 + wz * (c1 - c0);
#endif
}

// Entry and exit parameters of the ray o + t d in the slab [lo, hi) of one axis.
inline void slab(float o, float d, float lo, float hi, float* t0, float* t1) {
    if (d == 0.0f) {
        if (!(o >= lo && o < hi)) { *t0 = INFINITY; *t1 = -INFINITY; }
        return;
    }
    float a = (lo - o) / d, b = (hi - o) / d;
    *t0 = fmax(*t0, fmin(a, b));
    *t1 = fmin(*t1, fmax(a, b));
}

__kernel void march(
    VOLUME_ARG,
    __global float* tile,
    int4 origin,        // global index of stored voxel (0,0,0)
    int4 dims,          // stored voxels per axis
    float4 lo,          // brick region, global index coordinates
    float4 hi,
    float4 src,         // w = 1: ray origin shared by all pixels (cone beam);
                        // w = 0: ray direction shared by all pixels (parallel beam)
    float4 p00,         // centre of detector pixel (row 0, col 0)
    float4 dcol,        // step to the next column
    float4 drow,        // step to the next row
    float4 mx,          // rows of the linear part of world_from_index, to turn a
    float4 my,          //   direction in index units into millimetres
    float4 mz,
    int4 rect,          // (first row, first col, rows, cols) of this tile on the detector
    float step_mm)
{
    int c = get_global_id(0), r = get_global_id(1);
    if (c >= rect.w || r >= rect.z) return;
    float cc = (float)(rect.y + c), rr = (float)(rect.x + r);
    float px = p00.x + cc * dcol.x + rr * drow.x;
    float py = p00.y + cc * dcol.y + rr * drow.y;
    float pz = p00.z + cc * dcol.z + rr * drow.z;
    float ox, oy, oz, dx, dy, dz;
    if (src.w != 0.0f) {
        ox = src.x; oy = src.y; oz = src.z;
        dx = px - ox; dy = py - oy; dz = pz - oz;
    } else {
        dx = src.x; dy = src.y; dz = src.z;
        ox = px - dx; oy = py - dy; oz = pz - dz;
    }
    float wx = mx.x * dx + mx.y * dy + mx.z * dz;
    float wy = my.x * dx + my.y * dy + my.z * dz;
    float wz = mz.x * dx + mz.y * dy + mz.z * dz;
    float len_mm = sqrt(wx * wx + wy * wy + wz * wz);
    float dt = step_mm / len_mm;

    // The ray runs from its origin (t = 0) to the detector (t = 1); a parallel ray's origin is
    // one ray length before the detector and it continues as far beyond (t = 2).
    float t0 = 0.0f, t1 = src.w != 0.0f ? 1.0f : 2.0f;
    slab(ox, dx, lo.x, hi.x, &t0, &t1);
    slab(oy, dy, lo.y, hi.y, &t0, &t1);
    slab(oz, dz, lo.z, hi.z, &t0, &t1);

    float sum = 0.0f, comp = 0.0f;  // Kahan: rays of thousands of samples stay accurate
    if (t0 < t1 && dt > 0.0f) {
        int k0 = (int)ceil(t0 / dt - 0.5f);
        int k1 = (int)ceil(t1 / dt - 0.5f);
        for (int k = k0; k < k1; ++k) {
            float t = ((float)k + 0.5f) * dt;
            float v = sample(vol, origin, dims, ox + t * dx, oy + t * dy, oz + t * dz);
            float y = v - comp;
            float s = sum + y;
            comp = (s - sum) - y;
            sum = s;
        }
    }
    tile[r * rect.w + c] = sum * step_mm;
}

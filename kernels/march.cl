// Ray march of one brick into one tile.
//
// Positions are in voxel index units of the whole volume, relative to its centre: voxel
// (i,j,k) has its centre at (i,j,k) - centre. Cell faces are then exact half-integers, and
// each ray is anchored where it crosses a virtual detector through the volume centre (computed
// in double precision on the host), so every float stays small and precise. All bricks see the
// same rays: sample k sits at t_k = (k + 0.5) * dt from the anchor, and a brick takes the
// samples with t_k in [t_enter, t_exit) of its region, so bricks add up to the unsplit volume.
// The exact model instead walks the cells of the brick's core (Amanatides-Woo) and adds
// value x length for each.
//
// Specialisation:
//   MODEL    0 nearest, 1 trilinear, 2 exact (piecewise-constant voxels, radiological path)
//   SAMPLER  0 buffer (CPU devices: software image sampling is slow), 1 image3d (GPUs)
//   STORAGE  0 float; 1 int16, each brick normalised by its largest |value| (qscale[0]);
//            2 half
//
// Rust mirror: nodes/kernels/march.rs (march_pixel). Keep the arithmetic in the same order: with
// FP_CONTRACT off and correctly rounded division the two agree to the last bit.
#pragma OPENCL FP_CONTRACT OFF

#ifndef MODEL
#define MODEL 1
#endif
#ifndef SAMPLER
#define SAMPLER 0
#endif
#ifndef STORAGE
#define STORAGE 0
#endif

// Buffer voxels as float: raw values (int16 ones are scaled after sampling, see vscale).
#if STORAGE == 1
#define VOXEL_T short
#define LD(p, i) ((float)(p)[i])
#elif STORAGE == 2
#define VOXEL_T half
#define LD(p, i) vload_half((i), (p))
#else
#define VOXEL_T float
#define LD(p, i) ((p)[i])
#endif

#if SAMPLER == 1
__constant sampler_t vol_sampler = CLK_NORMALIZED_COORDS_FALSE | CLK_ADDRESS_CLAMP |
#if MODEL == 1
    CLK_FILTER_LINEAR;
#else // nearest and exact read voxels whole
    CLK_FILTER_NEAREST;
#endif
#define VOLUME_ARG __read_only image3d_t vol
#else
#define VOLUME_ARG __global const VOXEL_T* vol
#endif

#if SAMPLER == 0
inline float voxel(__global const VOXEL_T* vol, int4 dims, int x, int y, int z) {
    if (x < 0 || y < 0 || z < 0 || x >= dims.x || y >= dims.y || z >= dims.z) return 0.0f;
    return LD(vol, ((size_t)z * (size_t)dims.y + (size_t)y) * (size_t)dims.x + (size_t)x);
}
#endif

// Value at position p (global index coordinates). `origin` is the global index of the brick's
// first stored voxel.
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
    if (x >= 0 && y >= 0 && z >= 0 && x + 1 < dims.x && y + 1 < dims.y && z + 1 < dims.z) {
        // The whole 2x2x2 footprint is stored: no bounds checks.
        size_t sy = (size_t)dims.x, sz = (size_t)dims.x * (size_t)dims.y;
        size_t i = (size_t)z * sz + (size_t)y * sy + (size_t)x;
        float v0 = LD(vol, i), v1 = LD(vol, i + 1), v2 = LD(vol, i + sy), v3 = LD(vol, i + sy + 1);
        float v4 = LD(vol, i + sz), v5 = LD(vol, i + sz + 1), v6 = LD(vol, i + sz + sy), v7 = LD(vol, i + sz + sy + 1);
        float c00 = v0 + wx * (v1 - v0), c10 = v2 + wx * (v3 - v2);
        float c01 = v4 + wx * (v5 - v4), c11 = v6 + wx * (v7 - v6);
        float c0 = c00 + wy * (c10 - c00), c1 = c01 + wy * (c11 - c01);
        return c0 + wz * (c1 - c0);
    }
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

// Value of local voxel (x, y, z), which the caller guarantees is stored in this brick.
inline float cell(VOLUME_ARG, int4 dims, int x, int y, int z) {
#if SAMPLER == 1
    return read_imagef(vol, vol_sampler, (float4)((float)x + 0.5f, (float)y + 0.5f, (float)z + 0.5f, 0.0f)).x;
#else
    return LD(vol, ((size_t)z * (size_t)dims.y + (size_t)y) * (size_t)dims.x + (size_t)x);
#endif
}

// Parameter of the next cell face along one axis (r = 1/d), computed afresh (no drift); the
// face of cell i is (i +- 0.5) - centre, exact in float.
inline float face(float o, float d, float r, int i, float centre) {
    if (d == 0.0f) return INFINITY;
    float b = ((float)i - centre) + (d > 0.0f ? 0.5f : -0.5f);
    return (b - o) * r;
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

inline float kahan_add(float sum, float v, float* comp) {
    float y = v - *comp;
    float s = sum + y;
    *comp = (s - sum) - y;
    return s;
}

// First voxel of the walk along one axis: the cell holding the entry point (relative
// coordinate x), kept inside the brick's core (the entry point lies on the core's face up to
// rounding).
inline int first_cell(float x, float centre, int core_lo, int core_hi) {
    return clamp((int)floor(x + centre + 0.5f), core_lo, core_hi - 1);
}


// The int16 scale of a brick: its largest |value|, from its occupancy blocks (one work item).
__kernel void abs_max(__global const float* occ, uint n, __global float* qscale) {
    if (get_global_id(0) != 0) return;
    float m = 0.0f;
    for (uint i = 0; i < n; ++i) m = fmax(m, occ[i]);
    qscale[0] = m;
}

// Stores a float brick as int16 (round(v / max|v| * 32767)) or half (round to nearest even).
__kernel void quantize(__global const float* src, __global VOXEL_T* dst, uint n, __global const float* qscale) {
    uint i = get_global_id(0);
    if (i >= n) return;
#if STORAGE == 1
    float m = qscale[0];
    dst[i] = m > 0.0f ? (short)clamp(rint(src[i] / m * 32767.0f), -32767.0f, 32767.0f) : (short)0;
#elif STORAGE == 2
    vstore_half_rte(src[i], i, dst);
#else
    dst[i] = src[i];
#endif
}

// Largest |value| of each block of 2^blocks.w voxels per side, with the one-voxel apron on the
// high side that interpolation reads: a block of 0 means every sample whose lower corner voxel
// lies in it reads only zeros. One work item per block.
__kernel void occupancy(__global const float* vol, int4 dims, __global float* occ, int4 blocks) {
    int bx = get_global_id(0), by = get_global_id(1), bz = get_global_id(2);
    if (bx >= blocks.x || by >= blocks.y || bz >= blocks.z) return;
    int s = 1 << blocks.w;
    float m = 0.0f;
    for (int z = bz * s; z < min(bz * s + s + 1, dims.z); ++z)
        for (int y = by * s; y < min(by * s + s + 1, dims.y); ++y)
            for (int x = bx * s; x < min(bx * s + s + 1, dims.x); ++x)
                m = fmax(m, fabs(vol[((size_t)z * (size_t)dims.y + (size_t)y) * (size_t)dims.x + (size_t)x]));
    occ[(bz * blocks.y + by) * blocks.x + bx] = m;
}

// Parameter where the ray o + t d leaves the box [lo, hi) of one axis.
inline float leave(float o, float d, float lo, float hi) {
    if (d > 0.0f) return (hi - o) / d;
    if (d < 0.0f) return (lo - o) / d;
    return INFINITY;
}

// Whether the block holding local voxel (x, y, z) is empty.
inline int block_empty(__global const float* occ, int4 blocks, int4 dims, int x, int y, int z) {
    int bx = clamp(x, 0, dims.x - 1) >> blocks.w;
    int by = clamp(y, 0, dims.y - 1) >> blocks.w;
    int bz = clamp(z, 0, dims.z - 1) >> blocks.w;
    return occ[(bz * blocks.y + by) * blocks.x + bx] <= 0.0f;
}

__kernel void march(
    VOLUME_ARG,
    __global float* tile,
    int4 origin,        // global index of stored voxel (0,0,0)
    int4 dims,          // stored voxels per axis
    float4 lo,          // brick region, relative to the centre
    float4 hi,
    float4 d00,         // ray vector of pixel (0, 0): anchor minus source (cone beam, w = 1; it
                        //   then steps with the anchor) or the common ray vector (parallel, w = 0)
    float4 a00,         // anchor of pixel (row 0, col 0) on the virtual detector
    float4 dcol,        // anchor step to the next column
    float4 drow,        // anchor step to the next row
    float4 mx,          // rows of the linear part of world_from_index, to turn a
    float4 my,          //   direction in index units into millimetres
    float4 mz,
    int4 rect,          // (first row, first col, rows, cols) of this tile on the detector
    float step_mm,
    float4 centre,      // centre of the whole volume in global index coordinates; .x, .y, .z
    float4 trange,      // ray parameter at the ray's start (x) and at the detector (y)
    int4 core_lo,       // voxels this brick owns (exact model): [core_lo, core_hi)
    int4 core_hi,
    __global const float* occ,  // occupancy blocks (see occupancy)
    int4 blocks,        // blocks per axis; w = log2 of the block size
    __global const float* qscale)  // STORAGE 1: the brick's largest |value|
{
    // What a raw sample is multiplied by: int16 buffers hold value / max * 32767, int16 images
    // read back as value / max (snorm).
#if STORAGE == 1 && SAMPLER == 1
    float vscale = qscale[0];
#elif STORAGE == 1
    float vscale = qscale[0] / 32767.0f;
#endif
    int c = get_global_id(0), r = get_global_id(1);
    if (c >= rect.w || r >= rect.z) return;
    float cc = (float)(rect.y + c), rr = (float)(rect.x + r);
    float ox = a00.x + cc * dcol.x + rr * drow.x;
    float oy = a00.y + cc * dcol.y + rr * drow.y;
    float oz = a00.z + cc * dcol.z + rr * drow.z;
    float dx = d00.x, dy = d00.y, dz = d00.z;
    if (d00.w != 0.0f) {
        dx = d00.x + cc * dcol.x + rr * drow.x;
        dy = d00.y + cc * dcol.y + rr * drow.y;
        dz = d00.z + cc * dcol.z + rr * drow.z;
    }
    float wx = mx.x * dx + mx.y * dy + mx.z * dz;
    float wy = my.x * dx + my.y * dy + my.z * dz;
    float wz = mz.x * dx + mz.y * dy + mz.z * dz;
    float len_mm = sqrt(wx * wx + wy * wy + wz * wz);

    float t0 = trange.x, t1 = trange.y;
    slab(ox, dx, lo.x, hi.x, &t0, &t1);
    slab(oy, dy, lo.y, hi.y, &t0, &t1);
    slab(oz, dz, lo.z, hi.z, &t0, &t1);

    float sum = 0.0f, comp = 0.0f;  // Kahan: rays of thousands of samples stay accurate
#if MODEL == 2
    if (t0 < t1) {
        // 1/d once per ray; each step recomputes only the face of the axis it crossed.
        float rx = 1.0f / dx, ry = 1.0f / dy, rz = 1.0f / dz;
        int sx = dx > 0.0f ? 1 : -1, sy = dy > 0.0f ? 1 : -1, sz = dz > 0.0f ? 1 : -1;
        float t = t0;
        int bs = 1 << blocks.w;
        int ix = first_cell(ox + t * dx, centre.x, core_lo.x, core_hi.x);
        int iy = first_cell(oy + t * dy, centre.y, core_lo.y, core_hi.y);
        int iz = first_cell(oz + t * dz, centre.z, core_lo.z, core_hi.z);
        float nx = face(ox, dx, rx, ix, centre.x), ny = face(oy, dy, ry, iy, centre.y), nz = face(oz, dz, rz, iz, centre.z);
        int checked = -1;  // the block last found occupied
        // Each step enters a new cell; a ray crosses at most the sum of the core's extents.
        int steps = (core_hi.x - core_lo.x) + (core_hi.y - core_lo.y) + (core_hi.z - core_lo.z) + 3;
        for (int n = 0; n < steps; ++n) {
            int lx = ix - origin.x, ly = iy - origin.y, lz = iz - origin.z;
            int b = ((lz >> blocks.w) * blocks.y + (ly >> blocks.w)) * blocks.x + (lx >> blocks.w);
            if (b != checked) {
                if (occ[b] <= 0.0f) {
                    // An empty block: jump to where the ray leaves it (its cell faces) and find
                    // the cell there; a jump that would not advance is not taken.
                    float bx0 = (float)(origin.x + (lx >> blocks.w) * bs) - centre.x - 0.5f;
                    float by0 = (float)(origin.y + (ly >> blocks.w) * bs) - centre.y - 0.5f;
                    float bz0 = (float)(origin.z + (lz >> blocks.w) * bs) - centre.z - 0.5f;
                    float tb = fmin(fmin(leave(ox, dx, bx0, bx0 + (float)bs), leave(oy, dy, by0, by0 + (float)bs)),
                                    leave(oz, dz, bz0, bz0 + (float)bs));
                    if (tb >= t1) break;
                    if (tb > t) {
                        t = tb;
                        ix = first_cell(ox + t * dx, centre.x, core_lo.x, core_hi.x);
                        iy = first_cell(oy + t * dy, centre.y, core_lo.y, core_hi.y);
                        iz = first_cell(oz + t * dz, centre.z, core_lo.z, core_hi.z);
                        nx = face(ox, dx, rx, ix, centre.x);
                        ny = face(oy, dy, ry, iy, centre.y);
                        nz = face(oz, dz, rz, iz, centre.z);
                        continue;
                    }
                } else {
                    checked = b;
                }
            }
            float te = fmin(fmin(nx, ny), fmin(nz, t1));
            if (te > t) {
                float v = cell(vol, dims, lx, ly, lz);
#if STORAGE == 1
                v = v * vscale;
#endif
                sum = kahan_add(sum, v * (te - t), &comp);
                t = te;
            }
            if (te >= t1) break;
            // Advance every axis whose face is reached here (a corner crosses two or three).
            if (nx <= te) { ix += sx; nx = face(ox, dx, rx, ix, centre.x); }
            if (ny <= te) { iy += sy; ny = face(oy, dy, ry, iy, centre.y); }
            if (nz <= te) { iz += sz; nz = face(oz, dz, rz, iz, centre.z); }
            if (ix < core_lo.x || ix >= core_hi.x || iy < core_lo.y || iy >= core_hi.y || iz < core_lo.z || iz >= core_hi.z) break;
        }
    }
    tile[r * rect.w + c] = sum * len_mm;
#else
    float dt = step_mm / len_mm;
    if (t0 < t1 && dt > 0.0f) {
        int k0 = (int)ceil(t0 / dt - 0.5f);
        int k1 = (int)ceil(t1 / dt - 0.5f);
        int bs = 1 << blocks.w;
        for (int k = k0; k < k1;) {
            float t = ((float)k + 0.5f) * dt;
            float px = (ox + t * dx) + centre.x, py = (oy + t * dy) + centre.y, pz = (oz + t * dz) + centre.z;
            int lx = (int)floor(px) - origin.x, ly = (int)floor(py) - origin.y, lz = (int)floor(pz) - origin.z;
            if (block_empty(occ, blocks, dims, lx, ly, lz)) {
                // Samples whose lower corner lies in this block read zeros: skip to the first
                // sample past it.
                int cx = clamp(lx, 0, dims.x - 1) >> blocks.w, cy = clamp(ly, 0, dims.y - 1) >> blocks.w;
                int cz = clamp(lz, 0, dims.z - 1) >> blocks.w;
                float bx0 = (float)(origin.x + cx * bs) - centre.x, by0 = (float)(origin.y + cy * bs) - centre.y;
                float bz0 = (float)(origin.z + cz * bs) - centre.z;
                float tb = fmin(fmin(leave(ox, dx, bx0, bx0 + (float)bs), leave(oy, dy, by0, by0 + (float)bs)),
                                leave(oz, dz, bz0, bz0 + (float)bs));
                int kn = isfinite(tb) ? (int)ceil(tb / dt - 0.5f) : k1;
                k = max(kn, k + 1);
                continue;
            }
            float v = sample(vol, origin, dims, px, py, pz);
#if STORAGE == 1
            v = v * vscale;
#endif
            sum = kahan_add(sum, v, &comp);
            ++k;
        }
    }
    tile[r * rect.w + c] = sum * step_mm;
#endif
}

// Ray march of one brick into one tile.
//
// Positions are in voxel index units of the whole volume, relative to its centre: voxel
// (i,j,k) has its centre at (i,j,k) - centre. Cell faces are then exact half-integers, and
// each ray is anchored where it crosses a virtual detector through the volume centre (computed
// in double precision on the host; one farther from the centre than the volume's diagonal then
// moves along its ray to the point nearest the centre, see reanchor), so every float stays
// small and precise. All bricks see the same rays: sample k sits at t_k = (k + 0.5) * dt from
// the anchor, and a brick takes the samples with t_k in [t_enter, t_exit) of its region, so
// bricks add up to the unsplit volume.
// The exact model instead walks the cells of the brick's core (Amanatides-Woo) and adds
// value x length for each.
//
// Specialisation:
//   MODEL    0 nearest, 1 trilinear, 2 exact (piecewise-constant voxels, radiological path)
//   SAMPLER  0 buffer (CPU devices: software image sampling is slow), 1 image3d (GPUs)
//   STORAGE  0 float; 1 int16, each brick normalised by its largest |value| (qscale[0]);
//            2 half
//   GROUP    image path: samples read per occupancy look-up (1: one at a time)
//   SEGMENTS sampled models: work items per ray (the work group's third axis), each taking an
//            equal share of the ray's samples; the shares are added in order in local memory
//   MATERIALS 0: the brick's values are integrated as they are. M in 1..4: they are HU less
//            `base_hu` (the volume's smallest HU, so that its air reads 0 and its blocks are
//            empty); each sample (or cell) turns its HU into a density and a material (HU
//            thresholds `mat_upper`, the density curve's knots, nodes/physics/materials.rs) and
//            adds the density into that material's sum; the tile holds M planes (plane c of
//            view v at (c * nviews + v) * rows * cols). A skipped empty stretch adds base_hu's
//            density for its length. The exact and nearest models classify voxels, so they
//            equal one march per material; trilinear interpolates the HU and then classifies
//            (beyond the volume's faces the HU is base_hu), which differs from interpolating
//            each material's density at material boundaries.
//
// Rust mirror: nodes/kernels/march.rs (march_pixel). Keep the arithmetic in the same order: with
// FP_CONTRACT off and correctly rounded division the two agree to the last bit (on the buffer
// path; the image path's interpolation, and its segments' sums, agree to rounding).
#pragma OPENCL FP_CONTRACT OFF
#if ACC_DOUBLE
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
#endif

#ifndef MODEL
#define MODEL 1
#endif
#ifndef SAMPLER
#define SAMPLER 0
#endif
#ifndef STORAGE
#define STORAGE 0
#endif
#ifndef GROUP
#define GROUP 1
#endif
#ifndef SEGMENTS
#define SEGMENTS 1
#endif
#if SEGMENTS > 1 && MODEL == 2
#error "the exact walk takes a ray whole (SEGMENTS 1)"
#endif
#ifndef MATERIALS
#define MATERIALS 0
#endif
#if MATERIALS > 4
#error "at most 4 materials"
#endif

#if MATERIALS
// The march's extra arguments: HU bounds of materials 0 to M - 2 (upper, inclusive) and the
// density curve's knots (HU, g/cm^3, slope to the next; shape.x knots, 2 to 4). base_hu is
// qscale[1], set at setup.
#define MATERIAL_ARGS , float4 mat_upper, float4 mat_hu, float4 mat_rho, float4 mat_slope, int4 mat_shape

// g/cm^3 at hu: piecewise linear through the knots, end segments extended, clamped at 0
// (nodes/physics/materials.rs density_at, in the same f32 steps).
inline float mat_density(float hu, float4 h, float4 r, float4 s, int np) {
    float h0 = h.x, r0 = r.x, s0 = s.x;
    if (np > 2 && h.y <= hu) { h0 = h.y; r0 = r.y; s0 = s.y; }
    if (np > 3 && h.z <= hu) { h0 = h.z; r0 = r.z; s0 = s.z; }
    return fmax(0.0f, r0 + (hu - h0) * s0);
}

// The material of hu: k for hu <= upper[k], the last above every bound.
inline int mat_index(float hu, float4 u) {
    int m = 0;
#if MATERIALS > 1
    m += u.x < hu ? 1 : 0;
#endif
#if MATERIALS > 2
    m += u.y < hu ? 1 : 0;
#endif
#if MATERIALS > 3
    m += u.z < hu ? 1 : 0;
#endif
    return m;
}
#define MAT_DENSITY(hu) mat_density((hu), mat_hu, mat_rho, mat_slope, mat_shape.x)
#else
#define MATERIAL_ARGS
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

// How far to move the anchor o along the ray o + t d: to the ray's point nearest the volume
// centre when o lies farther than sqrt(far2) voxels from it, else not at all. The virtual
// detector is parallel to the real one, so in index units of strongly anisotropic voxels (1e-3
// by 1e3 mm) it can be nearly parallel to the rays and meet them a million voxels from the
// volume, where a float parameter cannot resolve a voxel; from the nearest point, parameters
// stay as small as the volume. (Moving near anchors would only add rounding.)
inline float reanchor(float ox, float oy, float oz, float dx, float dy, float dz, float far2) {
    float dd = dx * dx + dy * dy + dz * dz;
    int far = ox * ox + oy * oy + oz * oz > far2;
    return far && dd > 0.0f && dd < INFINITY ? -(ox * dx + oy * dy + oz * dz) / dd : 0.0f;
}

// Once the sum overflows, (s - sum) - y is inf - inf or inf: a compensation that is not finite
// would turn the next sum into NaN (inf - inf), so it is dropped and the sum stays inf, which
// the renderer refuses by name (and Beer-Lambert takes to 0).
inline float kahan_add(float sum, float v, float* comp) {
    float y = v - *comp;
    float s = sum + y;
    float c = (s - sum) - y;
    *comp = isfinite(c) ? c : 0.0f;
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

// Stores a float brick less `offset` (a material march's base_hu, else 0) as int16
// (round(v / max|v| * 32767)), half (round to nearest even) or float.
__kernel void quantize(__global const float* src, __global VOXEL_T* dst, uint n, __global const float* qscale, float offset) {
    uint i = get_global_id(0);
    if (i >= n) return;
    float v = src[i] - offset;
#if STORAGE == 1
    float m = qscale[0];
    dst[i] = m > 0.0f ? (short)clamp(rint(v / m * 32767.0f), -32767.0f, 32767.0f) : (short)0;
#elif STORAGE == 2
    vstore_half_rte(v, i, dst);
#else
    dst[i] = v;
#endif
}

// Largest |value - offset| (offset: a material march's base_hu, else 0) of each block of
// 2^blocks.w voxels per side, with the one-voxel apron on the high side that interpolation
// reads: a block of 0 means every sample whose lower corner voxel lies in it reads only zeros.
// One work item per block.
__kernel void occupancy(__global const float* vol, int4 dims, __global float* occ, int4 blocks, float offset) {
    int bx = get_global_id(0), by = get_global_id(1), bz = get_global_id(2);
    if (bx >= blocks.x || by >= blocks.y || bz >= blocks.z) return;
    int s = 1 << blocks.w;
    float m = 0.0f;
    for (int z = bz * s; z < min(bz * s + s + 1, dims.z); ++z)
        for (int y = by * s; y < min(by * s + s + 1, dims.y); ++y)
            for (int x = bx * s; x < min(bx * s + s + 1, dims.x); ++x)
                m = fmax(m, fabs(vol[((size_t)z * (size_t)dims.y + (size_t)y) * (size_t)dims.x + (size_t)x] - offset));
    occ[(bz * blocks.y + by) * blocks.x + bx] = m;
}

// Parameter where the ray o + t d leaves the box [lo, hi) of one axis.
inline float leave(float o, float d, float lo, float hi) {
    if (d > 0.0f) return (hi - o) / d;
    if (d < 0.0f) return (lo - o) / d;
    return INFINITY;
}

// The box (relative coordinates) of the empty blocks a ray in empty block b may skip:
// occupancy -d says every block within d - 1 of it on each axis is empty (see occ_distance).
// face_off is 0.5 for cell faces (exact walk), 0 for the sampled models.
inline void skip_cube(int4 origin, float4 centre, int4 blocks, int4 b, float occ, float face_off, float4* lo, float4* hi) {
    int h = max((int)(-occ) - 1, 0), bs = 1 << blocks.w;
    *lo = (float4)((float)(origin.x + (b.x - h) * bs) - centre.x - face_off, (float)(origin.y + (b.y - h) * bs) - centre.y - face_off,
                   (float)(origin.z + (b.z - h) * bs) - centre.z - face_off, 0.0f);
    *hi = (float4)((float)(origin.x + (b.x + h + 1) * bs) - centre.x - face_off, (float)(origin.y + (b.y + h + 1) * bs) - centre.y - face_off,
                   (float)(origin.z + (b.z + h + 1) * bs) - centre.z - face_off, 0.0f);
}

// Empty-space distances, in place of the empty blocks' zeros: each empty block gets -(the
// Chebyshev distance, in blocks, to the nearest occupied block), so a ray in it may skip the
// cube of blocks within that distance - 1 in one jump instead of one block at a time.
// Separable, one pass per axis: pass 0 reads the occupancy, pass 2 writes the result into it
// (occupied blocks keep their largest |value|).
#define FAR_BLOCKS 65536.0f
__kernel void occ_distance(__global const float* src, __global float* dst, int4 blocks, int axis, int pass) {
    int x = get_global_id(0), y = get_global_id(1), z = get_global_id(2);
    if (x >= blocks.x || y >= blocks.y || z >= blocks.z) return;
    int n = axis == 0 ? blocks.x : axis == 1 ? blocks.y : blocks.z;
    int p = axis == 0 ? x : axis == 1 ? y : z;
    int stride = axis == 0 ? 1 : axis == 1 ? blocks.x : blocks.x * blocks.y;
    int self = (z * blocks.y + y) * blocks.x + x;
    int base = self - p * stride;
    float best = FAR_BLOCKS;
    for (int q = 0; q < n; ++q) {
        float v = src[base + q * stride];
        float d = pass == 0 ? (v > 0.0f ? 0.0f : FAR_BLOCKS) : v;
        best = fmin(best, fmax((float)abs(p - q), d));
    }
    if (pass != 2) {
        dst[self] = best;
    } else if (!(dst[self] > 0.0f)) {
        dst[self] = -best;
    }
}

// Per-view ray parameters: VIEW_F4 float4s per view in the `views` buffer, in this order.
#define VIEW_D00 0     // ray vector of pixel (0, 0): anchor minus source (cone beam, w = 1; it
                       //   then steps with the anchor) or the common ray vector (parallel, w = 0)
#define VIEW_A00 1     // anchor of pixel (row 0, col 0) on the virtual detector
#define VIEW_DCOL 2    // anchor step to the next column
#define VIEW_DROW 3    // anchor step to the next row
#define VIEW_MX 4      // rows of the linear part of world_from_index, to turn a direction in
#define VIEW_MY 5      //   index units into millimetres
#define VIEW_MZ 6
#define VIEW_TRANGE 7  // ray parameter at the ray's start (x) and at the detector (y); z: anchors
                       //   farther than sqrt(z) voxels from the centre move (see reanchor)
#define VIEW_F4 8

// A batch of views marches in one launch. Work items take columns in blocks of MARCH_COLS (the
// work group's width), and the views of one block follow each other in the launch order, so the
// rays of every view through the same part of the detector run together and share the volume's
// cache lines (nearby poses cross nearby voxels). Returns (view, column).
#define MARCH_COLS 16
inline int2 view_and_col(int gx, int block, int nviews) {
    int b = gx / block;
    return (int2)(b % nviews, (b / nviews) * block + gx % block);
}

// The kernel's launch: global size (nviews * round_up(rect.w, MARCH_COLS), rect.z, SEGMENTS),
// work groups (MARCH_COLS, 16 / SEGMENTS, SEGMENTS). The tile holds one rect.z x rect.w tile per
// view, view after view.
__kernel void march(
    VOLUME_ARG,
    __global float* tile,
    int4 origin,        // global index of stored voxel (0,0,0)
    int4 dims,          // stored voxels per axis
    float4 lo,          // brick region, relative to the centre
    float4 hi,
    __global const float4* views,  // VIEW_F4 float4s per view (see VIEW_D00 ...)
    int nviews,
    int4 rect,          // (first row, first col, rows, cols) of every view's tile on the detector
    float step_mm,
    float4 centre,      // centre of the whole volume in global index coordinates; .x, .y, .z
    int4 core_lo,       // voxels this brick owns (exact model): [core_lo, core_hi)
    int4 core_hi,
    __global const float* occ,  // occupancy blocks (see occupancy)
    int4 blocks,        // blocks per axis; w = log2 of the block size
    __global const float* qscale  // STORAGE 1: the brick's largest |value|
    MATERIAL_ARGS)
{
    // What a raw sample is multiplied by: int16 buffers hold value / max * 32767, int16 images
    // read back as value / max (snorm).
#if STORAGE == 1 && SAMPLER == 1
    float vscale = qscale[0];
#elif STORAGE == 1
    float vscale = qscale[0] / 32767.0f;
#endif
    int2 vc = view_and_col(get_global_id(0), MARCH_COLS, nviews);
    int c = vc.y, r = get_global_id(1);
    __global const float4* view = views + vc.x * VIEW_F4;
    float4 d00 = view[VIEW_D00], a00 = view[VIEW_A00], dcol = view[VIEW_DCOL], drow = view[VIEW_DROW];
    float4 mx = view[VIEW_MX], my = view[VIEW_MY], mz = view[VIEW_MZ], trange = view[VIEW_TRANGE];
    __global float* out = tile + (size_t)vc.x * (size_t)rect.z * (size_t)rect.w;
    // Out-of-tile items of a segmented ray still meet the barrier below.
    int inside = c < rect.w && r < rect.z;
#if SEGMENTS == 1
    if (!inside) return;
#endif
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

    float ts = reanchor(ox, oy, oz, dx, dy, dz, trange.z);
    ox = ox + ts * dx;
    oy = oy + ts * dy;
    oz = oz + ts * dz;
    float t0 = trange.x - ts, t1 = trange.y - ts;
    slab(ox, dx, lo.x, hi.x, &t0, &t1);
    slab(oy, dy, lo.y, hi.y, &t0, &t1);
    slab(oz, dz, lo.z, hi.z, &t0, &t1);
    if (!inside) t1 = t0;  // no samples

    // Rays of thousands of samples stay accurate: a double accumulator where the device has
    // fast doubles (CPUs), Kahan-compensated floats elsewhere.
#if ACC_DOUBLE
    double acc = 0.0;
#define ACCUMULATE(x) (acc += (double)(x))
#define RESULT(scale) ((float)(acc * (double)(scale)))
#else
    float sum = 0.0f, comp = 0.0f;
#define ACCUMULATE(x) (sum = kahan_add(sum, (x), &comp))
#define RESULT(scale) (sum * (scale))
#endif
#if MATERIALS
    // One sum per material, as `acc` or `sum` above.
#if ACC_DOUBLE
    double acc0 = 0.0, acc1 = 0.0, acc2 = 0.0, acc3 = 0.0;
#define ACC_K(k, x) (acc##k += (double)(x))
#define RESULT_K(k, scale) ((float)(acc##k * (double)(scale)))
#else
    float sum0 = 0.0f, sum1 = 0.0f, sum2 = 0.0f, sum3 = 0.0f;
    float comp0 = 0.0f, comp1 = 0.0f, comp2 = 0.0f, comp3 = 0.0f;
#define ACC_K(k, x) (sum##k = kahan_add(sum##k, (x), &comp##k))
#define RESULT_K(k, scale) (sum##k * (scale))
#endif
#define ADD_TO(m, x) do { \
        if ((m) == 0) ACC_K(0, x); else if ((m) == 1) ACC_K(1, x); \
        else if ((m) == 2) ACC_K(2, x); else ACC_K(3, x); \
    } while (0)
    // What a stretch read as 0 (HU base_hu: empty blocks, and beyond the volume) adds.
    float base_hu = qscale[1];
    float rho_base = MAT_DENSITY(base_hu);
    int m_base = mat_index(base_hu, mat_upper);
#endif
#if MODEL == 2
    if (t0 < t1) {
        // Along each axis the next face is base + k * step after k crossings (no drift, no
        // division in the loop); the walk takes branch-free steps.
        float rx = 1.0f / dx, ry = 1.0f / dy, rz = 1.0f / dz;
        int sx = dx > 0.0f ? 1 : -1, sy = dy > 0.0f ? 1 : -1, sz = dz > 0.0f ? 1 : -1;
        float gx = dx == 0.0f ? 0.0f : fabs(rx), gy = dy == 0.0f ? 0.0f : fabs(ry), gz = dz == 0.0f ? 0.0f : fabs(rz);
        float t = t0;
        int ix = first_cell(ox + t * dx, centre.x, core_lo.x, core_hi.x);
        int iy = first_cell(oy + t * dy, centre.y, core_lo.y, core_hi.y);
        int iz = first_cell(oz + t * dz, centre.z, core_lo.z, core_hi.z);
        float fx = face(ox, dx, rx, ix, centre.x), fy = face(oy, dy, ry, iy, centre.y), fz = face(oz, dz, rz, iz, centre.z);
        float kx = 0.0f, ky = 0.0f, kz = 0.0f;
        int checked = -1;  // the block last found occupied
        // Each step enters a new cell; a ray crosses at most the sum of the core's extents.
        int steps = (core_hi.x - core_lo.x) + (core_hi.y - core_lo.y) + (core_hi.z - core_lo.z) + 3;
        for (int n = 0; n < steps; ++n) {
            int lx = ix - origin.x, ly = iy - origin.y, lz = iz - origin.z;
            int b = ((lz >> blocks.w) * blocks.y + (ly >> blocks.w)) * blocks.x + (lx >> blocks.w);
            if (b != checked) {
                float o = occ[b];
                if (o <= 0.0f) {
                    // An empty block: jump to where the ray leaves the empty blocks around it
                    // (their cell faces) and find the cell there; a jump that would not
                    // advance is not taken.
                    float4 blo, bhi;
                    skip_cube(origin, centre, blocks, (int4)(lx >> blocks.w, ly >> blocks.w, lz >> blocks.w, 0), o, 0.5f, &blo, &bhi);
                    float tb = fmin(fmin(leave(ox, dx, blo.x, bhi.x), leave(oy, dy, blo.y, bhi.y)), leave(oz, dz, blo.z, bhi.z));
#if MATERIALS
                    if (tb >= t1) {
                        ADD_TO(m_base, rho_base * fmax(t1 - t, 0.0f));
                        break;
                    }
                    if (tb > t) ADD_TO(m_base, rho_base * (tb - t));
#else
                    if (tb >= t1) break;
#endif
                    if (tb > t) {
                        t = tb;
                        ix = first_cell(ox + t * dx, centre.x, core_lo.x, core_hi.x);
                        iy = first_cell(oy + t * dy, centre.y, core_lo.y, core_hi.y);
                        iz = first_cell(oz + t * dz, centre.z, core_lo.z, core_hi.z);
                        fx = face(ox, dx, rx, ix, centre.x);
                        fy = face(oy, dy, ry, iy, centre.y);
                        fz = face(oz, dz, rz, iz, centre.z);
                        kx = 0.0f; ky = 0.0f; kz = 0.0f;
                        continue;
                    }
                } else {
                    checked = b;
                }
            }
            float nx = fx + kx * gx, ny = fy + ky * gy, nz = fz + kz * gz;
            float te = fmin(fmin(nx, ny), fmin(nz, t1));
            float v = cell(vol, dims, lx, ly, lz);
#if STORAGE == 1
            v = v * vscale;
#endif
#if MATERIALS
            {
                float hu = v + base_hu;
                ADD_TO(mat_index(hu, mat_upper), MAT_DENSITY(hu) * fmax(te - t, 0.0f));
            }
#else
            ACCUMULATE(v * fmax(te - t, 0.0f));
#endif
            t = fmax(t, te);
            if (te >= t1) break;
            // Advance every axis whose face is reached here (a corner crosses two or three).
            int mx = nx <= te, my = ny <= te, mz = nz <= te;
            ix += mx * sx; iy += my * sy; iz += mz * sz;
            kx += (float)mx; ky += (float)my; kz += (float)mz;
            if (ix < core_lo.x || ix >= core_hi.x || iy < core_lo.y || iy >= core_hi.y || iz < core_lo.z || iz >= core_hi.z) break;
        }
    }
#if MATERIALS
    {
        size_t plane = (size_t)nviews * (size_t)rect.z * (size_t)rect.w;
        out[r * rect.w + c] = RESULT_K(0, len_mm);
#if MATERIALS > 1
        out[plane + r * rect.w + c] = RESULT_K(1, len_mm);
#endif
#if MATERIALS > 2
        out[2 * plane + r * rect.w + c] = RESULT_K(2, len_mm);
#endif
#if MATERIALS > 3
        out[3 * plane + r * rect.w + c] = RESULT_K(3, len_mm);
#endif
    }
#else
    out[r * rect.w + c] = RESULT(len_mm);
#endif
#else
    float dt = step_mm / len_mm;
    if (t0 < t1 && dt > 0.0f) {
        int k0 = (int)ceil(t0 / dt - 0.5f);
        int k1 = (int)ceil(t1 / dt - 0.5f);
#if SEGMENTS > 1
        // A long ray is a long chain of dependent reads: its work items each take an equal
        // share of its samples, so the longest rays do not set the march's time alone.
        {
            long n = (long)k1 - (long)k0, s = (long)get_local_id(2);
            k1 = k0 + (int)(n * (s + 1) / SEGMENTS);
            k0 = k0 + (int)(n * s / SEGMENTS);
        }
#endif
        int checked = -1;  // the block last found occupied
        for (int k = k0; k < k1;) {
            float t = ((float)k + 0.5f) * dt;
            float px = (ox + t * dx) + centre.x, py = (oy + t * dy) + centre.y, pz = (oz + t * dz) + centre.z;
            int lx = (int)floor(px) - origin.x, ly = (int)floor(py) - origin.y, lz = (int)floor(pz) - origin.z;
            int cx = clamp(lx, 0, dims.x - 1) >> blocks.w, cy = clamp(ly, 0, dims.y - 1) >> blocks.w;
            int cz = clamp(lz, 0, dims.z - 1) >> blocks.w;
            int b = (cz * blocks.y + cy) * blocks.x + cx;
            float o = b == checked ? 1.0f : occ[b];
            if (o <= 0.0f) {
                // Samples whose lower corner lies in an empty block read zeros: skip to the
                // first sample past the empty blocks around it.
                float4 blo, bhi;
                skip_cube(origin, centre, blocks, (int4)(cx, cy, cz, 0), o, 0.0f, &blo, &bhi);
                float tb = fmin(fmin(leave(ox, dx, blo.x, bhi.x), leave(oy, dy, blo.y, bhi.y)), leave(oz, dz, blo.z, bhi.z));
                int kn = tb < t1 ? (int)ceil(tb / dt - 0.5f) : k1;  // (a far jump would overflow)
#if MATERIALS
                ADD_TO(m_base, (float)(min(max(kn, k + 1), k1) - k) * rho_base);
#endif
                k = max(kn, k + 1);
                continue;
            }
            checked = b;
#if SAMPLER == 1 && GROUP > 1
            // GPUs: one occupancy look-up per GROUP samples, whose texture reads are issued
            // together (a look-up per sample serialises the loop on it, leaving one read in
            // flight per ray). Samples of the group past an occupied block may lie in empty
            // ones: they read zeros, which cost only time. The group is summed before the
            // compensated add.
            if (k + GROUP <= k1) {
#if MATERIALS
                // Each sample classified on its own; the group's sums per material.
                float g0 = 0.0f, g1 = 0.0f, g2 = 0.0f, g3 = 0.0f;
#pragma unroll
                for (int j = 0; j < GROUP; ++j) {
                    float tj = ((float)(k + j) + 0.5f) * dt;
                    float v = sample(vol, origin, dims, (ox + tj * dx) + centre.x, (oy + tj * dy) + centre.y, (oz + tj * dz) + centre.z);
#if STORAGE == 1
                    v = v * vscale;
#endif
                    float hu = v + base_hu;
                    float rho = MAT_DENSITY(hu);
                    int m = mat_index(hu, mat_upper);
                    g0 += m == 0 ? rho : 0.0f;
                    g1 += m == 1 ? rho : 0.0f;
                    g2 += m == 2 ? rho : 0.0f;
                    g3 += m == 3 ? rho : 0.0f;
                }
                ACC_K(0, g0);
#if MATERIALS > 1
                ACC_K(1, g1);
#endif
#if MATERIALS > 2
                ACC_K(2, g2);
#endif
#if MATERIALS > 3
                ACC_K(3, g3);
#endif
#else
                float g = 0.0f;
#pragma unroll
                for (int j = 0; j < GROUP; ++j) {
                    float tj = ((float)(k + j) + 0.5f) * dt;
                    g += sample(vol, origin, dims, (ox + tj * dx) + centre.x, (oy + tj * dy) + centre.y, (oz + tj * dz) + centre.z);
                }
#if STORAGE == 1
                g = g * vscale;
#endif
                ACCUMULATE(g);
#endif
                k += GROUP;
                continue;
            }
#endif
            float v = sample(vol, origin, dims, px, py, pz);
#if STORAGE == 1
            v = v * vscale;
#endif
#if MATERIALS
            {
                float hu = v + base_hu;
                ADD_TO(mat_index(hu, mat_upper), MAT_DENSITY(hu));
            }
#else
            ACCUMULATE(v);
#endif
            ++k;
        }
    }
#if MATERIALS
    // Material m's sum goes to plane m (see MATERIALS at the top).
    float res[4] = {RESULT_K(0, step_mm), RESULT_K(1, step_mm), RESULT_K(2, step_mm), RESULT_K(3, step_mm)};
#define PLANES MATERIALS
#define PLANE_VALUE(m) res[m]
#else
#define PLANES 1
#define PLANE_VALUE(m) RESULT(step_mm)
#endif
    size_t tile_plane = (size_t)nviews * (size_t)rect.z * (size_t)rect.w;
#if SEGMENTS > 1
    __local float share[256 * PLANES];
    int plane = get_local_size(0) * get_local_size(1);
    int me = get_local_id(1) * get_local_size(0) + get_local_id(0);
    for (int m = 0; m < PLANES; ++m) share[(m * SEGMENTS + get_local_id(2)) * plane + me] = PLANE_VALUE(m);
    barrier(CLK_LOCAL_MEM_FENCE);
    if (get_local_id(2) == 0 && inside) {
        for (int m = 0; m < PLANES; ++m) {
            float total = share[m * SEGMENTS * plane + me];
            for (int s = 1; s < SEGMENTS; ++s) total += share[(m * SEGMENTS + s) * plane + me];
            out[m * tile_plane + r * rect.w + c] = total;
        }
    }
#else
    for (int m = 0; m < PLANES; ++m) out[m * tile_plane + r * rect.w + c] = PLANE_VALUE(m);
#endif
#endif
}

#if SAMPLER == 0 && ACC_DOUBLE
// Eight neighbouring pixels of one row in SIMD lanes, for CPU devices: a scalar ray is bound by
// its loop-carried chain and by branches that go either way; eight independent rays fill the
// vector units and hide the latency of the voxel loads. Every lane does what `march` does for
// its pixel, in the same order and with the same rounding: each iteration is one action per
// live lane (a jump over empty blocks, or one cell or sample), and lanes whose ray has ended
// are masked out.
typedef float8 fv;
typedef int8 iv;
#if IDX64
typedef long8 xv;
// Sign-extending scalar casts, not convert_long8 (see DOUBLE8 below for why). Masks (-1 or 0
// per lane) select indices with `&`, not `select`, for the same reason.
#define TO_X(v) ((xv)((long)(v).s0, (long)(v).s1, (long)(v).s2, (long)(v).s3, \
                      (long)(v).s4, (long)(v).s5, (long)(v).s6, (long)(v).s7))
#else
typedef int8 xv;
#define TO_X(v) (v)
#endif
// Indices are never negative (dead lanes read voxel 0): 32-bit ones are gathered unsigned, so
// each lane's index moves to a scalar register without a sign extension.
#if IDX64
#define GI(x) (x)
#else
#define GI(x) ((uint)(x))
#endif
#define GATHER8(p, i) ((fv)(LD(p, GI((i).s0)), LD(p, GI((i).s1)), LD(p, GI((i).s2)), LD(p, GI((i).s3)), \
                            LD(p, GI((i).s4)), LD(p, GI((i).s5)), LD(p, GI((i).s6)), LD(p, GI((i).s7))))
// Voxels i and i + 1 of each lane, one load a lane: the x neighbours of a trilinear footprint.
// Half the loads of two GATHER8s; on PoCL the trilinear march is bound by its gathers, not by
// memory (1.4x less CPU time for a real CT's sweep; a 64x smaller volume is hardly faster).
#if STORAGE == 1
#define LD2(p, i) convert_float2(vload2(0, (p) + (i)))
#elif STORAGE == 2
#define LD2(p, i) vload_half2(0, (p) + (i))
#else
#define LD2(p, i) vload2(0, (p) + (i))
#endif
#define GATHER8_PAIR(p, i, a, b) do { \
        float2 q0 = LD2(p, GI((i).s0)), q1 = LD2(p, GI((i).s1)), q2 = LD2(p, GI((i).s2)), q3 = LD2(p, GI((i).s3)); \
        float2 q4 = LD2(p, GI((i).s4)), q5 = LD2(p, GI((i).s5)), q6 = LD2(p, GI((i).s6)), q7 = LD2(p, GI((i).s7)); \
        (a) = (fv)(q0.x, q1.x, q2.x, q3.x, q4.x, q5.x, q6.x, q7.x); \
        (b) = (fv)(q0.y, q1.y, q2.y, q3.y, q4.y, q5.y, q6.y, q7.y); \
    } while (0)

// float8 <-> double8 lane by lane, with scalar casts. The convert_*8 builtins take or return a
// double8 by value, and such a call makes clang warn that the ABI changes on a CPU without
// AVX-512 (PoCL then prints "N warnings generated."); the casts round as they do (a float
// widens exactly; a double narrows to the nearest float, ties to even).
#define DOUBLE8(x) ((double8)((double)(x).s0, (double)(x).s1, (double)(x).s2, (double)(x).s3, \
                              (double)(x).s4, (double)(x).s5, (double)(x).s6, (double)(x).s7))
#define FLOAT8(x) ((fv)((float)(x).s0, (float)(x).s1, (float)(x).s2, (float)(x).s3, \
                        (float)(x).s4, (float)(x).s5, (float)(x).s6, (float)(x).s7))
inline fv face8(fv o, fv d, fv r, iv i, float centre) {
    fv b = (convert_float8(i) - centre) + select((fv)(-0.5f), (fv)(0.5f), d > 0.0f);
    return select((b - o) * r, (fv)INFINITY, d == 0.0f);
}

inline void slab8(fv o, fv d, float lo, float hi, fv* t0, fv* t1) {
    fv a = (lo - o) / d, b = (hi - o) / d;
    iv flat = d == 0.0f, inside = (o >= lo) & (o < hi);
    *t0 = select(fmax(*t0, fmin(a, b)), select((fv)INFINITY, *t0, inside), flat);
    *t1 = select(fmin(*t1, fmax(a, b)), select((fv)(-INFINITY), *t1, inside), flat);
}

inline fv leave8(fv o, fv d, fv lo, fv hi) {
    return select(select((fv)INFINITY, (lo - o) / d, d < 0.0f), (hi - o) / d, d > 0.0f);
}

// any() as an OR tree of the sign bits, which LLVM turns into one movmsk and a test; PoCL's
// any() branches lane by lane.
inline int any8(iv m) {
    iv s = m >> 31;
    int4 a = s.lo | s.hi;
    int2 b = a.lo | a.hi;
    return (b.x | b.y) != 0;
}

inline iv first_cell8(fv x, float centre, int lo, int hi) {
    return clamp(convert_int8(floor(x + centre + 0.5f)), lo, hi - 1);
}

#if MATERIALS
// mat_density and mat_index lane by lane (the same f32 steps).
inline fv mat_density8(fv hu, float4 h, float4 r, float4 s, int np) {
    iv up1 = (np > 2 ? (iv)(-1) : (iv)0) & (hu >= h.y);
    iv up2 = (np > 3 ? (iv)(-1) : (iv)0) & (hu >= h.z);
    fv h0 = select(select((fv)h.x, (fv)h.y, up1), (fv)h.z, up2);
    fv r0 = select(select((fv)r.x, (fv)r.y, up1), (fv)r.z, up2);
    fv s0 = select(select((fv)s.x, (fv)s.y, up1), (fv)s.z, up2);
    return fmax(r0 + (hu - h0) * s0, 0.0f);
}

inline iv mat_index8(fv hu, float4 u) {
    iv m = (iv)0;  // comparisons are -1 where true
#if MATERIALS > 1
    m -= hu > u.x;
#endif
#if MATERIALS > 2
    m -= hu > u.y;
#endif
#if MATERIALS > 3
    m -= hu > u.z;
#endif
    return m;
}
#endif

// Eight results into a row's columns c0.. (those before w).
inline void store_row8(__global float* row, int c0, int w, fv res) {
    if (c0 + 8 <= w) {
        vstore8(res, 0, row + c0);
    } else {
        float out[8];
        vstore8(res, 0, out);
        for (int k = 0; c0 + k < w; ++k) row[c0 + k] = out[k];
    }
}

// Launch: global size (nviews * round_up(ceil(rect.w / 8), LANE_GROUPS), rect.z), work groups
// (LANE_GROUPS, 8); the views of a block of columns follow each other, as in `march`.
#define LANE_GROUPS 4
__kernel void march_lanes(
    VOLUME_ARG, __global float* tile, int4 origin, int4 dims, float4 lo, float4 hi,
    __global const float4* views, int nviews, int4 rect, float step_mm, float4 centre,
    int4 core_lo, int4 core_hi, __global const float* occ, int4 blocks, __global const float* qscale
    MATERIAL_ARGS)
{
#if STORAGE == 1
    float vscale = qscale[0] / 32767.0f;
#endif
#if MATERIALS
    // One sum per material (`acc` below), as `march`.
    double8 acc0 = 0.0, acc1 = 0.0, acc2 = 0.0, acc3 = 0.0;
#define ADD8_TO(m, x) do { \
        if ((m) == 0) acc0 += DOUBLE8(x); else if ((m) == 1) acc1 += DOUBLE8(x); \
        else if ((m) == 2) acc2 += DOUBLE8(x); else acc3 += DOUBLE8(x); \
    } while (0)
    // Each lane's density into its material's sum, where `mask`.
#define ADD8_CLASSIFIED(hu, w, mask) do { \
        iv mi = mat_index8((hu), mat_upper); \
        fv wv = (w); \
        acc0 += DOUBLE8(as_float8(as_int8(wv) & ((mask) & (mi == 0)))); \
        if (MATERIALS > 1) acc1 += DOUBLE8(as_float8(as_int8(wv) & ((mask) & (mi == 1)))); \
        if (MATERIALS > 2) acc2 += DOUBLE8(as_float8(as_int8(wv) & ((mask) & (mi == 2)))); \
        if (MATERIALS > 3) acc3 += DOUBLE8(as_float8(as_int8(wv) & ((mask) & (mi == 3)))); \
    } while (0)
    float base_hu = qscale[1];
    float rho_base = MAT_DENSITY(base_hu);
    int m_base = mat_index(base_hu, mat_upper);
#endif
    int2 vc = view_and_col(get_global_id(0), LANE_GROUPS, nviews);
    int c0 = vc.y * 8, r = get_global_id(1);
    if (c0 >= rect.w || r >= rect.z) return;
    __global const float4* view = views + vc.x * VIEW_F4;
    float4 d00 = view[VIEW_D00], a00 = view[VIEW_A00], dcol = view[VIEW_DCOL], drow = view[VIEW_DROW];
    float4 mx = view[VIEW_MX], my = view[VIEW_MY], mz = view[VIEW_MZ], trange = view[VIEW_TRANGE];
    iv col = c0 + (iv)(0, 1, 2, 3, 4, 5, 6, 7);
    fv cc = convert_float8(rect.y + col), rr = (fv)((float)(rect.x + r));
    fv ox = a00.x + cc * dcol.x + rr * drow.x;
    fv oy = a00.y + cc * dcol.y + rr * drow.y;
    fv oz = a00.z + cc * dcol.z + rr * drow.z;
    fv dx = (fv)d00.x, dy = (fv)d00.y, dz = (fv)d00.z;
    if (d00.w != 0.0f) {
        dx = d00.x + cc * dcol.x + rr * drow.x;
        dy = d00.y + cc * dcol.y + rr * drow.y;
        dz = d00.z + cc * dcol.z + rr * drow.z;
    }
    fv wx = mx.x * dx + mx.y * dy + mx.z * dz;
    fv wy = my.x * dx + my.y * dy + my.z * dz;
    fv wz = mz.x * dx + mz.y * dy + mz.z * dz;
    fv len_mm = sqrt(wx * wx + wy * wy + wz * wz);

    // reanchor, lane by lane.
    fv dd = dx * dx + dy * dy + dz * dz;
    iv far = ox * ox + oy * oy + oz * oz > trange.z;
    fv ts = select((fv)0.0f, -(ox * dx + oy * dy + oz * dz) / dd, far & (dd > 0.0f) & (dd < INFINITY));
    ox = ox + ts * dx;
    oy = oy + ts * dy;
    oz = oz + ts * dz;
    fv t0 = trange.x - ts, t1 = trange.y - ts;
    slab8(ox, dx, lo.x, hi.x, &t0, &t1);
    slab8(oy, dy, lo.y, hi.y, &t0, &t1);
    slab8(oz, dz, lo.z, hi.z, &t0, &t1);

    double8 acc = 0.0;
    int bs = 1 << blocks.w;
#if MODEL == 2
    iv live = (col < rect.w) & (t0 < t1);
    fv rx = 1.0f / dx, ry = 1.0f / dy, rz = 1.0f / dz;
    iv sx = select((iv)(-1), (iv)1, dx > 0.0f), sy = select((iv)(-1), (iv)1, dy > 0.0f);
    iv sz = select((iv)(-1), (iv)1, dz > 0.0f);
    fv gx = select(fabs(rx), (fv)0.0f, dx == 0.0f), gy = select(fabs(ry), (fv)0.0f, dy == 0.0f);
    fv gz = select(fabs(rz), (fv)0.0f, dz == 0.0f);
    fv t = t0;
    iv ix = first_cell8(ox + t * dx, centre.x, core_lo.x, core_hi.x);
    iv iy = first_cell8(oy + t * dy, centre.y, core_lo.y, core_hi.y);
    iv iz = first_cell8(oz + t * dz, centre.z, core_lo.z, core_hi.z);
    // Cells left in the core along each axis's direction of travel: the walk stays in the
    // core while none is negative (`march` compares the cell with both core bounds; a walk
    // moves one way only, so the two agree).
    iv px = dx > 0.0f, py = dy > 0.0f, pz = dz > 0.0f;
    iv qx = select(ix - core_lo.x, core_hi.x - 1 - ix, px), qy = select(iy - core_lo.y, core_hi.y - 1 - iy, py);
    iv qz = select(iz - core_lo.z, core_hi.z - 1 - iz, pz);
    fv fx = face8(ox, dx, rx, ix, centre.x), fy = face8(oy, dy, ry, iy, centre.y), fz = face8(oz, dz, rz, iz, centre.z);
    fv kx = 0.0f, ky = 0.0f, kz = 0.0f;
    // Linear voxel index, stepped with the cells; strides carry each axis's direction.
    xv i = (TO_X(iz - origin.z) * dims.y + TO_X(iy - origin.y)) * dims.x + TO_X(ix - origin.x);
    iv one = as_int8((fv)1.0f);
    xv ex = TO_X(sx), ey = TO_X(sy) * dims.x, ez = TO_X(sz) * dims.x * dims.y;
    int steps = (core_hi.x - core_lo.x) + (core_hi.y - core_lo.y) + (core_hi.z - core_lo.z) + 3;
    for (int n = 0; n < steps && ((n & 3) || any8(live)); ++n) {
        fv v = GATHER8(vol, i & TO_X(live));
        iv cell_step = live;
        // Occupancy is looked up only where a cell reads zero: a cell of an empty block does,
        // and skipping it loses nothing, so this takes the jumps `march` takes.
        iv zero = live & (v == 0.0f);
        if (any8(zero)) {
            ix = select(core_lo.x + qx, core_hi.x - 1 - qx, px);
            iy = select(core_lo.y + qy, core_hi.y - 1 - qy, py);
            iz = select(core_lo.z + qz, core_hi.z - 1 - qz, pz);
            iv lx = ix - origin.x, ly = iy - origin.y, lz = iz - origin.z;
            iv bxi = lx >> blocks.w, byi = ly >> blocks.w, bzi = lz >> blocks.w;
            iv b = select((iv)0, (bzi * blocks.y + byi) * blocks.x + bxi, zero);
            fv o = (fv)(occ[b.s0], occ[b.s1], occ[b.s2], occ[b.s3], occ[b.s4], occ[b.s5], occ[b.s6], occ[b.s7]);
            iv empty = zero & (o <= 0.0f);
            if (any8(empty)) {
                iv h = max(convert_int8(-o) - 1, 0);
                fv bx0 = convert_float8(origin.x + (bxi - h) * bs) - centre.x - 0.5f;
                fv by0 = convert_float8(origin.y + (byi - h) * bs) - centre.y - 0.5f;
                fv bz0 = convert_float8(origin.z + (bzi - h) * bs) - centre.z - 0.5f;
                fv bx1 = convert_float8(origin.x + (bxi + h + 1) * bs) - centre.x - 0.5f;
                fv by1 = convert_float8(origin.y + (byi + h + 1) * bs) - centre.y - 0.5f;
                fv bz1 = convert_float8(origin.z + (bzi + h + 1) * bs) - centre.z - 0.5f;
                fv tb = fmin(fmin(leave8(ox, dx, bx0, bx1), leave8(oy, dy, by0, by1)), leave8(oz, dz, bz0, bz1));
                iv past = empty & (tb >= t1);
                iv jump = empty & ~past & (tb > t);
#if MATERIALS
                // The skipped stretch of base_hu, to the exit or to tb.
                fv skipped = select(select((fv)0.0f, tb - t, jump), max(t1 - t, 0.0f), past);
                ADD8_TO(m_base, rho_base * skipped);
#endif
                live &= ~past;
                t = select(t, tb, jump);
                ix = select(ix, first_cell8(ox + t * dx, centre.x, core_lo.x, core_hi.x), jump);
                iy = select(iy, first_cell8(oy + t * dy, centre.y, core_lo.y, core_hi.y), jump);
                iz = select(iz, first_cell8(oz + t * dz, centre.z, core_lo.z, core_hi.z), jump);
                fx = select(fx, face8(ox, dx, rx, ix, centre.x), jump);
                fy = select(fy, face8(oy, dy, ry, iy, centre.y), jump);
                fz = select(fz, face8(oz, dz, rz, iz, centre.z), jump);
                kx = select(kx, (fv)0.0f, jump);
                ky = select(ky, (fv)0.0f, jump);
                kz = select(kz, (fv)0.0f, jump);
                qx = select(qx, select(ix - core_lo.x, core_hi.x - 1 - ix, px), jump);
                qy = select(qy, select(iy - core_lo.y, core_hi.y - 1 - iy, py), jump);
                qz = select(qz, select(iz - core_lo.z, core_hi.z - 1 - iz, pz), jump);
                xv at = (TO_X(iz - origin.z) * dims.y + TO_X(iy - origin.y)) * dims.x + TO_X(ix - origin.x);
                xv m = TO_X(jump);
                i = (at & m) | (i & ~m);
                cell_step = live & ~jump;
            }
        }
        fv nx = fx + kx * gx, ny = fy + ky * gy, nz = fz + kz * gz;
        fv te = min(min(nx, ny), min(nz, t1));  // no NaN here: min, not fmin
#if STORAGE == 1
        v = v * vscale;
#endif
#if MATERIALS
        {
            fv hu = v + base_hu;
            ADD8_CLASSIFIED(hu, mat_density8(hu, mat_hu, mat_rho, mat_slope, mat_shape.x) * max(te - t, 0.0f), cell_step);
        }
#else
        fv add = as_float8(as_int8(v * max(te - t, 0.0f)) & cell_step);
        acc += DOUBLE8(add);
#endif
        t = select(t, max(t, te), cell_step);
        iv end = cell_step & (te >= t1);
        iv go = cell_step & ~end;
        iv ax = go & (nx <= te), ay = go & (ny <= te), az = go & (nz <= te);
        qx += ax; qy += ay; qz += az;  // masks are -1
        i += (ex & TO_X(ax)) + (ey & TO_X(ay)) + (ez & TO_X(az));
        kx += as_float8(ax & one); ky += as_float8(ay & one); kz += as_float8(az & one);
        iv out = (qx | qy | qz) < 0;
        live &= ~end & ~(go & out);
    }
#if MATERIALS
    fv res0 = FLOAT8(acc0 * DOUBLE8(len_mm)), res1 = FLOAT8(acc1 * DOUBLE8(len_mm));
    fv res2 = FLOAT8(acc2 * DOUBLE8(len_mm)), res3 = FLOAT8(acc3 * DOUBLE8(len_mm));
#else
    double8 scaled = acc * DOUBLE8(len_mm);
    fv res = FLOAT8(scaled);
#endif
#else
    // Samples k at t_k = (k + 0.5) dt for t_k in [t0, t1), as `march`.
    fv dt = step_mm / len_mm;
    iv k = convert_int8(ceil(t0 / dt - 0.5f)), k1 = convert_int8(ceil(t1 / dt - 0.5f));
    iv live = (col < rect.w) & (t0 < t1) & (dt > 0.0f);
    live &= k < k1;
    xv sy = (xv)dims.x, sz = (xv)dims.x * dims.y;
    while (any8(live)) {
        fv t = (convert_float8(k) + 0.5f) * dt;
        fv px = (ox + t * dx) + centre.x, py = (oy + t * dy) + centre.y, pz = (oz + t * dz) + centre.z;
        fv flx = floor(px), fly = floor(py), flz = floor(pz);
        iv lx = convert_int8(flx) - origin.x, ly = convert_int8(fly) - origin.y, lz = convert_int8(flz) - origin.z;
#if MODEL == 0
        iv nx = convert_int8(floor(px + 0.5f)) - origin.x, ny = convert_int8(floor(py + 0.5f)) - origin.y;
        iv nz = convert_int8(floor(pz + 0.5f)) - origin.z;
        iv in = live & (nx >= 0) & (ny >= 0) & (nz >= 0) & (nx < dims.x) & (ny < dims.y) & (nz < dims.z);
        xv at = ((TO_X(nz) * dims.y + TO_X(ny)) * dims.x + TO_X(nx)) & TO_X(in);
        fv v = as_float8(as_int8(GATHER8(vol, at)) & in);
#else
        // The 2x2x2 footprint, zero outside the stored brick (as `voxel`).
        fv wx = px - flx, wy = py - fly, wz = pz - flz;
        iv x0 = (lx >= 0) & (lx < dims.x), x1 = (lx + 1 >= 0) & (lx + 1 < dims.x);
        iv y0 = (ly >= 0) & (ly < dims.y), y1 = (ly + 1 >= 0) & (ly + 1 < dims.y);
        iv z0 = live & (lz >= 0) & (lz < dims.z), z1 = live & (lz + 1 >= 0) & (lz + 1 < dims.z);
        xv base = (TO_X(lz) * dims.y + TO_X(ly)) * dims.x + TO_X(lx);
        fv v0, v1, v2, v3, v4, v5, v6, v7;
        if (!any8(live & ~(x0 & x1 & y0 & y1 & z0 & z1))) {
            // Every live lane's footprint is stored: no masks (dead lanes read voxel 0).
            xv at = base & TO_X(live);
            GATHER8_PAIR(vol, at, v0, v1);
            GATHER8_PAIR(vol, at + sy, v2, v3);
            GATHER8_PAIR(vol, at + sz, v4, v5);
            GATHER8_PAIR(vol, at + sz + sy, v6, v7);
        } else {
#define CORNER(m, off) as_float8(as_int8(GATHER8(vol, (base + (off)) & TO_X(m))) & (m))
            v0 = CORNER(x0 & y0 & z0, 0); v1 = CORNER(x1 & y0 & z0, 1);
            v2 = CORNER(x0 & y1 & z0, sy); v3 = CORNER(x1 & y1 & z0, sy + 1);
            v4 = CORNER(x0 & y0 & z1, sz); v5 = CORNER(x1 & y0 & z1, sz + 1);
            v6 = CORNER(x0 & y1 & z1, sz + sy); v7 = CORNER(x1 & y1 & z1, sz + sy + 1);
#undef CORNER
        }
        fv c00 = v0 + wx * (v1 - v0), c10 = v2 + wx * (v3 - v2);
        fv c01 = v4 + wx * (v5 - v4), c11 = v6 + wx * (v7 - v6);
        fv c0 = c00 + wy * (c10 - c00), c1 = c01 + wy * (c11 - c01);
        fv v = c0 + wz * (c1 - c0);
#endif
        // Occupancy only where a sample reads zero: a sample in an empty block does, and
        // skipping it loses nothing, so this takes the jumps `march` takes.
        iv jump = (iv)0;
        iv zero = live & (v == 0.0f);
        if (any8(zero)) {
            iv cx = clamp(lx, 0, dims.x - 1) >> blocks.w, cy = clamp(ly, 0, dims.y - 1) >> blocks.w;
            iv cz = clamp(lz, 0, dims.z - 1) >> blocks.w;
            iv b = select((iv)0, (cz * blocks.y + cy) * blocks.x + cx, zero);
            fv o = (fv)(occ[b.s0], occ[b.s1], occ[b.s2], occ[b.s3], occ[b.s4], occ[b.s5], occ[b.s6], occ[b.s7]);
            jump = zero & (o <= 0.0f);
            if (any8(jump)) {
                iv h = max(convert_int8(-o) - 1, 0);
                fv bx0 = convert_float8(origin.x + (cx - h) * bs) - centre.x - 0.0f;
                fv by0 = convert_float8(origin.y + (cy - h) * bs) - centre.y - 0.0f;
                fv bz0 = convert_float8(origin.z + (cz - h) * bs) - centre.z - 0.0f;
                fv bx1 = convert_float8(origin.x + (cx + h + 1) * bs) - centre.x - 0.0f;
                fv by1 = convert_float8(origin.y + (cy + h + 1) * bs) - centre.y - 0.0f;
                fv bz1 = convert_float8(origin.z + (cz + h + 1) * bs) - centre.z - 0.0f;
                fv tb = fmin(fmin(leave8(ox, dx, bx0, bx1), leave8(oy, dy, by0, by1)), leave8(oz, dz, bz0, bz1));
                iv kn = select(k1, convert_int8(ceil(tb / dt - 0.5f)), tb < t1);
#if MATERIALS
                // The skipped samples, each base_hu.
                fv skipped = convert_float8(select((iv)0, min(max(kn, k + 1), k1) - k, jump));
                ADD8_TO(m_base, skipped * rho_base);
#endif
                k = select(k, max(kn, k + 1), jump);
            }
        }
#if STORAGE == 1
        v = v * vscale;
#endif
        iv take = live & ~jump;
#if MATERIALS
        {
            fv hu = v + base_hu;
            ADD8_CLASSIFIED(hu, mat_density8(hu, mat_hu, mat_rho, mat_slope, mat_shape.x), take);
        }
#else
        fv taken = as_float8(as_int8(v) & take);
        acc += DOUBLE8(taken);
#endif
        k -= take;  // masks are -1
        live &= k < k1;
    }
#if MATERIALS
    fv res0 = FLOAT8(acc0 * (double)step_mm), res1 = FLOAT8(acc1 * (double)step_mm);
    fv res2 = FLOAT8(acc2 * (double)step_mm), res3 = FLOAT8(acc3 * (double)step_mm);
#else
    double8 scaled = acc * (double)step_mm;
    fv res = FLOAT8(scaled);
#endif
#endif
    __global float* row = tile + ((size_t)vc.x * (size_t)rect.z + (size_t)r) * (size_t)rect.w;
#if MATERIALS
    size_t plane = (size_t)nviews * (size_t)rect.z * (size_t)rect.w;
    store_row8(row, c0, rect.w, res0);
#if MATERIALS > 1
    store_row8(row + plane, c0, rect.w, res1);
#endif
#if MATERIALS > 2
    store_row8(row + 2 * plane, c0, rect.w, res2);
#endif
#if MATERIALS > 3
    store_row8(row + 3 * plane, c0, rect.w, res3);
#endif
#else
    store_row8(row, c0, rect.w, res);
#endif
}
#endif

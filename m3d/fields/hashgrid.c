/* Multi-resolution hash encoding (instant-NGP), forward and backward, for CPU.
 *
 * Compiled at first use by m3d.fields.kernel (gcc/cc -O3 -fopenmp -shared) and called through
 * ctypes; without a compiler m3d falls back to the pure PyTorch version in m3d.fields.hashgrid.
 *
 * points:  (n, 3) float32 in [0, 1]
 * table:   (levels, size, features) float32
 * scales:  (levels) float32, the grid resolution of each level
 * out:     (n, levels * features) float32
 *
 * A level whose (resolution + 1)^3 grid vertices fit in `size` entries is indexed densely,
 * others by the spatial hash of Teschner et al. (as instant-NGP). The forward pass runs points
 * in parallel; the backward pass runs levels in parallel, so that each thread owns its level's
 * slice of the gradient table and no atomic additions are needed. Both go level by level (one
 * level's table at a time in cache; running all levels of a block of points before the next
 * block measured slower) over blocks of points: a block's corners are found for all its points
 * in SIMD lanes (the library is built with -march=native where the compiler takes it), the
 * hashed entries prefetched, then blended or scattered. The common feature counts (1, 2, 4, 8)
 * get their own compiled loops, so the per-corner work is fully unrolled.
 *
 * What bounds it (bench/hashgrid.py): the dense low levels cost about a quarter of a hashed
 * one; the hashed levels wait on memory (about five scattered cache lines per point and level).
 */
#include <math.h>
#include <stdint.h>
#include <string.h>

#define BLOCK 32 /* points whose corners are found (and prefetched) before any is blended */

typedef struct {
    float scale;
    uint32_t res1, mask;
    int dense;
} Level;

static inline Level level_of(float scale, int64_t size) {
    Level v;
    v.scale = scale;
    v.res1 = (uint32_t)ceilf(scale) + 1;
    v.dense = (double)v.res1 * v.res1 * v.res1 <= (double)size;
    v.mask = (uint32_t)(size - 1);
    return v;
}

/* The 8 corner entries of the cells of points [start, start + count) and their trilinear
 * weights, corner-major (idx[c][b]) so that the loops run over points in SIMD lanes; corner c
 * has offsets (c & 1, c >> 1 & 1, c >> 2 & 1) along (x, y, z). Coordinates are non-negative, so
 * truncation is the floor. */
static inline void block_corners(const float *restrict points, Level v, int64_t count,
                                 uint32_t idx[8][BLOCK], float w[8][BLOCK]) {
    const float s = v.scale;
    const uint32_t r1 = v.res1, r2 = v.res1 * v.res1, mask = v.mask;
    const int dense = v.dense;
#pragma omp simd
    for (int64_t b = 0; b < count; b++) {
        float fx = points[3 * b] * s, fy = points[3 * b + 1] * s, fz = points[3 * b + 2] * s;
        uint32_t x = (uint32_t)fx, y = (uint32_t)fy, z = (uint32_t)fz;
        float tx = fx - (float)x, ty = fy - (float)y, tz = fz - (float)z;
        uint32_t x0 = x, x1 = x + 1, y0, y1, z0, z1;
        if (dense) {
            y0 = y * r1, y1 = y0 + r1, z0 = z * r2, z1 = z0 + r2;
            idx[0][b] = x0 + y0 + z0, idx[1][b] = x1 + y0 + z0;
            idx[2][b] = x0 + y1 + z0, idx[3][b] = x1 + y1 + z0;
            idx[4][b] = x0 + y0 + z1, idx[5][b] = x1 + y0 + z1;
            idx[6][b] = x0 + y1 + z1, idx[7][b] = x1 + y1 + z1;
        } else {
            y0 = y * 2654435761u, y1 = (y + 1) * 2654435761u;
            z0 = z * 805459861u, z1 = (z + 1) * 805459861u;
            idx[0][b] = (x0 ^ y0 ^ z0) & mask, idx[1][b] = (x1 ^ y0 ^ z0) & mask;
            idx[2][b] = (x0 ^ y1 ^ z0) & mask, idx[3][b] = (x1 ^ y1 ^ z0) & mask;
            idx[4][b] = (x0 ^ y0 ^ z1) & mask, idx[5][b] = (x1 ^ y0 ^ z1) & mask;
            idx[6][b] = (x0 ^ y1 ^ z1) & mask, idx[7][b] = (x1 ^ y1 ^ z1) & mask;
        }
        float ux = 1 - tx, uy = 1 - ty, uz = 1 - tz;
        float a0 = ux * uy, a1 = tx * uy, a2 = ux * ty, a3 = tx * ty;
        w[0][b] = a0 * uz, w[1][b] = a1 * uz, w[2][b] = a2 * uz, w[3][b] = a3 * uz;
        w[4][b] = a0 * tz, w[5][b] = a1 * tz, w[6][b] = a2 * tz, w[7][b] = a3 * tz;
    }
}

/* Ask for the table entries of a whole block at once (for writing in the backward pass), so
 * that the hashed levels' scattered accesses overlap instead of waiting one by one. */
static inline void prefetch_block(const float *t, int64_t count, uint32_t idx[8][BLOCK],
                                  int64_t F, int write) {
    for (int c = 0; c < 8; c++)
        for (int64_t b = 0; b < count; b++) {
            if (write)
                __builtin_prefetch(t + (int64_t)idx[c][b] * F, 1);
            else
                __builtin_prefetch(t + (int64_t)idx[c][b] * F, 0);
        }
}

/* One level of the forward pass, F features per entry: blocks of points in parallel, the
 * corners of a whole block found first, then blended. */
#define FORWARD_LEVEL(F)                                                                       \
    static void forward_level_##F(const float *points, const float *t, Level v, float *out,    \
                                  int64_t n, int64_t stride) {                                  \
        _Pragma("omp parallel for schedule(static)")                                           \
        for (int64_t start = 0; start < n; start += BLOCK) {                                   \
            uint32_t idx[8][BLOCK];                                                            \
            float w[8][BLOCK];                                                                 \
            int64_t count = n - start < BLOCK ? n - start : BLOCK;                             \
            block_corners(points + 3 * start, v, count, idx, w);                               \
            if (!v.dense) prefetch_block(t, count, idx, F, 0);                                 \
            for (int64_t b = 0; b < count; b++) {                                              \
                float acc[F] = {0};                                                            \
                for (int c = 0; c < 8; c++) {                                                  \
                    const float *e = t + (int64_t)idx[c][b] * F;                               \
                    for (int f = 0; f < F; f++) acc[f] += w[c][b] * e[f];                      \
                }                                                                              \
                float *o = out + (start + b) * stride;                                         \
                for (int f = 0; f < F; f++) o[f] = acc[f];                                     \
            }                                                                                  \
        }                                                                                      \
    }

/* One level of the backward pass (one thread), F features per entry. */
#define BACKWARD_LEVEL(F)                                                                      \
    static void backward_level_##F(const float *points, const float *go, Level v, float *g,    \
                                   int64_t n, int64_t stride) {                                 \
        uint32_t idx[8][BLOCK];                                                                \
        float w[8][BLOCK];                                                                     \
        for (int64_t start = 0; start < n; start += BLOCK) {                                   \
            int64_t count = n - start < BLOCK ? n - start : BLOCK;                             \
            block_corners(points + 3 * start, v, count, idx, w);                               \
            if (!v.dense) prefetch_block(g, count, idx, F, 1);                                 \
            for (int64_t b = 0; b < count; b++) {                                              \
                const float *d = go + (start + b) * stride;                                    \
                float up[F];                                                                   \
                for (int f = 0; f < F; f++) up[f] = d[f];                                      \
                for (int c = 0; c < 8; c++) {                                                  \
                    float *e = g + (int64_t)idx[c][b] * F;                                     \
                    for (int f = 0; f < F; f++) e[f] += w[c][b] * up[f];                       \
                }                                                                              \
            }                                                                                  \
        }                                                                                      \
    }

FORWARD_LEVEL(1)
FORWARD_LEVEL(2)
FORWARD_LEVEL(4)
FORWARD_LEVEL(8)
BACKWARD_LEVEL(1)
BACKWARD_LEVEL(2)
BACKWARD_LEVEL(4)
BACKWARD_LEVEL(8)

/* Any other feature count: the same loops with F at run time. */
static void forward_level_any(const float *points, const float *t, Level v, float *out,
                              int64_t n, int64_t stride, int64_t F) {
#pragma omp parallel for schedule(static)
    for (int64_t start = 0; start < n; start += BLOCK) {
        uint32_t idx[8][BLOCK];
        float w[8][BLOCK];
        int64_t count = n - start < BLOCK ? n - start : BLOCK;
        block_corners(points + 3 * start, v, count, idx, w);
        for (int64_t b = 0; b < count; b++)
            for (int64_t f = 0; f < F; f++) {
                float acc = 0.f;
                for (int c = 0; c < 8; c++) acc += w[c][b] * t[(int64_t)idx[c][b] * F + f];
                out[(start + b) * stride + f] = acc;
            }
    }
}

static void backward_level_any(const float *points, const float *go, Level v, float *g,
                               int64_t n, int64_t stride, int64_t F) {
    uint32_t idx[8][BLOCK];
    float w[8][BLOCK];
    for (int64_t start = 0; start < n; start += BLOCK) {
        int64_t count = n - start < BLOCK ? n - start : BLOCK;
        block_corners(points + 3 * start, v, count, idx, w);
        for (int64_t b = 0; b < count; b++)
            for (int c = 0; c < 8; c++)
                for (int64_t f = 0; f < F; f++)
                    g[(int64_t)idx[c][b] * F + f] += w[c][b] * go[(start + b) * stride + f];
    }
}

void hashgrid_forward(const float *points, const float *table, const float *scales, float *out,
                      int64_t n, int64_t levels, int64_t size, int64_t features) {
    /* Level by level, blocks of points in parallel. */
    int64_t stride = levels * features;
    for (int64_t l = 0; l < levels; l++) {
        Level v = level_of(scales[l], size);
        const float *t = table + l * size * features;
        float *o = out + l * features;
        switch (features) {
            case 1: forward_level_1(points, t, v, o, n, stride); break;
            case 2: forward_level_2(points, t, v, o, n, stride); break;
            case 4: forward_level_4(points, t, v, o, n, stride); break;
            case 8: forward_level_8(points, t, v, o, n, stride); break;
            default: forward_level_any(points, t, v, o, n, stride, features);
        }
    }
}

void hashgrid_backward(const float *points, const float *grad_out, const float *scales,
                       float *grad_table, int64_t n, int64_t levels, int64_t size,
                       int64_t features) {
    /* Levels in parallel: each thread owns its levels' slices of the gradient table (which
     * it zeroes itself: `grad_table` arrives uninitialized, and a fresh allocation's pages are
     * then first touched by all threads at once instead of by one memset), so no atomic
     * additions; blocks of points prefetch their corners as in the forward pass. */
    int64_t stride = levels * features;
#pragma omp parallel for schedule(dynamic, 1)
    for (int64_t l = 0; l < levels; l++) {
        Level v = level_of(scales[l], size);
        float *g = grad_table + l * size * features;
        const float *go = grad_out + l * features;
        memset(g, 0, (size_t)(size * features) * sizeof(float));
        switch (features) {
            case 1: backward_level_1(points, go, v, g, n, stride); break;
            case 2: backward_level_2(points, go, v, g, n, stride); break;
            case 4: backward_level_4(points, go, v, g, n, stride); break;
            case 8: backward_level_8(points, go, v, g, n, stride); break;
            default: backward_level_any(points, go, v, g, n, stride, features);
        }
    }
}

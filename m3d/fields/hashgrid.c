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
 * slice of the gradient table and no atomic additions are needed. The common feature counts
 * (1, 2, 4, 8) get their own compiled loops, so the per-corner work is fully unrolled.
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

/* The 8 corner entries of a point's cell and their trilinear weights; corner c has offsets
 * (c & 1, c >> 1 & 1, c >> 2 & 1) along (x, y, z). */
static inline void corners(const float *p, Level v, uint32_t idx[8], float w[8]) {
    float fx = p[0] * v.scale, fy = p[1] * v.scale, fz = p[2] * v.scale;
    float gx = floorf(fx), gy = floorf(fy), gz = floorf(fz);
    float tx = fx - gx, ty = fy - gy, tz = fz - gz;
    uint32_t x = (uint32_t)gx, y = (uint32_t)gy, z = (uint32_t)gz;
    uint32_t ix[2], iy[2], iz[2];
    if (v.dense) {
        ix[0] = x, ix[1] = x + 1;
        iy[0] = y * v.res1, iy[1] = iy[0] + v.res1;
        iz[0] = z * v.res1 * v.res1, iz[1] = iz[0] + v.res1 * v.res1;
        for (int c = 0; c < 8; c++) idx[c] = ix[c & 1] + iy[(c >> 1) & 1] + iz[c >> 2];
    } else {
        ix[0] = x, ix[1] = x + 1;
        iy[0] = y * 2654435761u, iy[1] = (y + 1) * 2654435761u;
        iz[0] = z * 805459861u, iz[1] = (z + 1) * 805459861u;
        for (int c = 0; c < 8; c++) idx[c] = (ix[c & 1] ^ iy[(c >> 1) & 1] ^ iz[c >> 2]) & v.mask;
    }
    float wx[2] = {1 - tx, tx}, wy[2] = {1 - ty, ty}, wz[2] = {1 - tz, tz};
    float wxy[4] = {wx[0] * wy[0], wx[1] * wy[0], wx[0] * wy[1], wx[1] * wy[1]};
    for (int c = 0; c < 8; c++) w[c] = wxy[c & 3] * wz[c >> 2];
}

/* One level of the forward pass over points [start, stop), F features per entry. */
#define FORWARD_LEVEL(F)                                                                       \
    static void forward_level_##F(const float *points, const float *t, Level v, float *out,    \
                                  int64_t n, int64_t stride) {                                  \
        _Pragma("omp parallel for schedule(static)")                                           \
        for (int64_t start = 0; start < n; start += BLOCK) {                                   \
            uint32_t idx[BLOCK][8];                                                            \
            float w[BLOCK][8];                                                                 \
            int64_t count = n - start < BLOCK ? n - start : BLOCK;                             \
            for (int64_t b = 0; b < count; b++) {                                              \
                corners(points + 3 * (start + b), v, idx[b], w[b]);                            \
                for (int c = 0; c < 8; c++) __builtin_prefetch(t + (int64_t)idx[b][c] * F);    \
            }                                                                                  \
            for (int64_t b = 0; b < count; b++) {                                              \
                float acc[F] = {0};                                                            \
                for (int c = 0; c < 8; c++) {                                                  \
                    const float *e = t + (int64_t)idx[b][c] * F;                               \
                    for (int f = 0; f < F; f++) acc[f] += w[b][c] * e[f];                      \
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
        uint32_t idx[BLOCK][8];                                                                \
        float w[BLOCK][8];                                                                     \
        for (int64_t start = 0; start < n; start += BLOCK) {                                   \
            int64_t count = n - start < BLOCK ? n - start : BLOCK;                             \
            for (int64_t b = 0; b < count; b++) {                                              \
                corners(points + 3 * (start + b), v, idx[b], w[b]);                            \
                for (int c = 0; c < 8; c++) __builtin_prefetch(g + (int64_t)idx[b][c] * F, 1); \
            }                                                                                  \
            for (int64_t b = 0; b < count; b++) {                                              \
                const float *d = go + (start + b) * stride;                                    \
                float up[F];                                                                   \
                for (int f = 0; f < F; f++) up[f] = d[f];                                      \
                for (int c = 0; c < 8; c++) {                                                  \
                    float *e = g + (int64_t)idx[b][c] * F;                                     \
                    for (int f = 0; f < F; f++) e[f] += w[b][c] * up[f];                       \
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
    for (int64_t i = 0; i < n; i++) {
        uint32_t idx[8];
        float w[8];
        corners(points + 3 * i, v, idx, w);
        for (int64_t f = 0; f < F; f++) {
            float acc = 0.f;
            for (int c = 0; c < 8; c++) acc += w[c] * t[(int64_t)idx[c] * F + f];
            out[i * stride + f] = acc;
        }
    }
}

static void backward_level_any(const float *points, const float *go, Level v, float *g,
                               int64_t n, int64_t stride, int64_t F) {
    for (int64_t i = 0; i < n; i++) {
        uint32_t idx[8];
        float w[8];
        corners(points + 3 * i, v, idx, w);
        for (int c = 0; c < 8; c++)
            for (int64_t f = 0; f < F; f++) g[(int64_t)idx[c] * F + f] += w[c] * go[i * stride + f];
    }
}

void hashgrid_forward(const float *points, const float *table, const float *scales, float *out,
                      int64_t n, int64_t levels, int64_t size, int64_t features) {
    /* Level by level (one level's table at a time in cache), blocks of points in parallel:
     * the corners of a whole block are computed and prefetched first, then blended, so that
     * the hashed levels' scattered reads overlap instead of waiting one by one. */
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

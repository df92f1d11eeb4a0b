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
 * slice of the gradient table and no atomic additions are needed.
 */
#include <math.h>
#include <stdint.h>
#include <string.h>

static inline uint32_t corner_index(uint32_t x, uint32_t y, uint32_t z, uint32_t res1,
                                    uint32_t size, int dense) {
    if (dense) return x + res1 * (y + res1 * z);
    return (x ^ (y * 2654435761u) ^ (z * 805459861u)) & (size - 1);
}

static inline void corners(const float *p, float scale, uint32_t res1, uint32_t size, int dense,
                           uint32_t idx[8], float w[8]) {
    float fx = p[0] * scale, fy = p[1] * scale, fz = p[2] * scale;
    float gx = floorf(fx), gy = floorf(fy), gz = floorf(fz);
    float tx = fx - gx, ty = fy - gy, tz = fz - gz;
    uint32_t x = (uint32_t)gx, y = (uint32_t)gy, z = (uint32_t)gz;
    for (int c = 0; c < 8; c++) {
        uint32_t dx = c & 1, dy = (c >> 1) & 1, dz = (c >> 2) & 1;
        idx[c] = corner_index(x + dx, y + dy, z + dz, res1, size, dense);
        w[c] = (dx ? tx : 1 - tx) * (dy ? ty : 1 - ty) * (dz ? tz : 1 - tz);
    }
}

static inline int level_dense(float scale, int64_t size, uint32_t *res1) {
    *res1 = (uint32_t)ceilf(scale) + 1;
    double vertices = (double)(*res1) * (*res1) * (*res1);
    return vertices <= (double)size;
}

#define BLOCK 32 /* points whose corners are found (and prefetched) before any is blended */

void hashgrid_forward(const float *points, const float *table, const float *scales, float *out,
                      int64_t n, int64_t levels, int64_t size, int64_t features) {
    /* Level by level (one level's table at a time in cache), blocks of points in parallel:
     * the corners of a whole block are computed and prefetched first, then blended, so that
     * the hashed levels' scattered reads overlap instead of waiting one by one. */
    for (int64_t l = 0; l < levels; l++) {
        uint32_t res1;
        int dense = level_dense(scales[l], size, &res1);
        const float *t = table + l * size * features;
#pragma omp parallel for schedule(static)
        for (int64_t start = 0; start < n; start += BLOCK) {
            uint32_t idx[BLOCK][8];
            float w[BLOCK][8];
            int64_t count = n - start < BLOCK ? n - start : BLOCK;
            for (int64_t b = 0; b < count; b++) {
                corners(points + 3 * (start + b), scales[l], res1, (uint32_t)size, dense, idx[b],
                        w[b]);
                for (int c = 0; c < 8; c++) __builtin_prefetch(t + (int64_t)idx[b][c] * features);
            }
            for (int64_t b = 0; b < count; b++) {
                float *o = out + (start + b) * levels * features + l * features;
                for (int64_t f = 0; f < features; f++) {
                    float acc = 0.f;
                    for (int c = 0; c < 8; c++) acc += w[b][c] * t[(int64_t)idx[b][c] * features + f];
                    o[f] = acc;
                }
            }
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
#pragma omp parallel for schedule(dynamic, 1)
    for (int64_t l = 0; l < levels; l++) {
        uint32_t res1, idx[BLOCK][8];
        float w[BLOCK][8];
        int dense = level_dense(scales[l], size, &res1);
        float *g = grad_table + l * size * features;
        memset(g, 0, (size_t)(size * features) * sizeof(float));
        for (int64_t start = 0; start < n; start += BLOCK) {
            int64_t count = n - start < BLOCK ? n - start : BLOCK;
            for (int64_t b = 0; b < count; b++) {
                corners(points + 3 * (start + b), scales[l], res1, (uint32_t)size, dense, idx[b],
                        w[b]);
                for (int c = 0; c < 8; c++) __builtin_prefetch(g + (int64_t)idx[b][c] * features, 1);
            }
            for (int64_t b = 0; b < count; b++) {
                const float *go = grad_out + (start + b) * levels * features + l * features;
                for (int c = 0; c < 8; c++) {
                    float *gc = g + (int64_t)idx[b][c] * features;
                    for (int64_t f = 0; f < features; f++) gc[f] += w[b][c] * go[f];
                }
            }
        }
    }
}

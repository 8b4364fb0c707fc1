// Three-view stereo (kernels/stereo/reference.py): integer costs, SGM paths, winners.
// Compile-time: NDISP (labels), NS (the label stride: NDISP rounded up to a multiple of 16),
// LEVELS, COST_MAX. All arithmetic is on integers, so every result equals the NumPy
// reference's exactly. Labels are processed sixteen at a time in vectors; lanes at or past
// NDISP are padding, masked out of every minimum and sum. Path costs stay below
// COST_MAX + P2 and their sum below 65536 (StereoParams checks P2), so SGM runs on 16 bits.
//
// Layout: the side views (H, WP) ushort, padded; the centre image (H, W) int; cost (H, W, NS) short; total (H, W, NS)
// ushort, zeroed before the first path.

#define IDX(y, x) ((size_t)(y) * (size_t)W + (size_t)(x))
#define NBLK (NS / 16)
#define BIG ((short)16383)
#define LANES ((int16)(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15))
#define SLANES ((short16)(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15))

inline short hmin16s(const short16 v) {
    const short8 a = min(v.lo, v.hi);
    const short4 b = min(a.lo, a.hi);
    const short2 c = min(b.lo, b.hi);
    return min(c.x, c.y);
}

inline int hmin16(const int16 v) {
    const int8 a = min(v.lo, v.hi);
    const int4 b = min(a.lo, a.hi);
    const int2 c = min(b.lo, b.hi);
    return min(c.x, c.y);
}

// Per pixel: the nine window weights of Eq. 34 and the reciprocal R = 2^17 / ΣW.
__kernel void block_weights(__global const int *center, __global const int *table,
                            const int H, const int W, __global int *weights,
                            __global int *recip) {
    const int x = get_global_id(0), y = get_global_id(1);
    if (x >= W || y >= H) return;
    const int c0 = center[IDX(y, x)];
    int wsum = 0;
    for (int j = 0; j < 9; ++j) {
        const int oy = j / 3 - 1, ox = j % 3 - 1;
        const int t = center[IDX(clamp(y + oy, 0, H - 1), clamp(x + ox, 0, W - 1))];
        const int wt = table[((int)abs(oy) + (int)abs(ox)) * LEVELS + (int)abs(t - c0)];
        weights[IDX(y, x) * 9 + j] = wt;
        wsum += wt;
    }
    recip[IDX(y, x)] = (1 << 17) / wsum;
}

// One work-item per pixel, its labels sixteen at a time. The side views come padded by PAD
// replicated columns on each side (row stride WP), which is the reference's clamping, so a
// block of labels reads sixteen neighbouring side-view pixels with one vector load.
__kernel void cost_volume(__global const ushort *left, __global const int *center,
                          __global const ushort *right, __global const int *weights,
                          __global const int *recip, const int H, const int W,
                          const int WP, const int PAD, const int dmin,
                          __global short *cost) {
    const int x = get_global_id(0), y = get_global_id(1);
    if (x >= W || y >= H) return;
    ushort tv[9], wt[9];
    size_t side[9];
    for (int j = 0; j < 9; ++j) {
        const int row = clamp(y + j / 3 - 1, 0, H - 1);
        const int col = clamp(x + j % 3 - 1, 0, W - 1);
        tv[j] = (ushort)center[row * W + col];
        wt[j] = (ushort)weights[IDX(y, x) * 9 + j];
        side[j] = (size_t)row * WP + PAD + col;
    }
    const int r = recip[IDX(y, x)];
    for (int k = 0; k < NBLK; ++k) {
        const int d0 = dmin + 16 * k;
        int16 num_l = 0, num_r = 0;
        for (int j = 0; j < 9; ++j) {
            // labels 16k … 16k + 15; |ΔI|·W <= 1023·64 fits 16 bits, the sums do not
            const ushort16 lv = vload16(0, left + side[j] + d0);
            const ushort16 rv = vload16(0, right + side[j] - d0 - 15).sFEDCBA9876543210;
            num_l += convert_int16(abs_diff((ushort16)tv[j], lv) * wt[j]);
            num_r += convert_int16(abs_diff((ushort16)tv[j], rv) * wt[j]);
        }
        const int16 d = d0 + LANES;
        const int16 cl = select((int16)COST_MAX, (num_l * r) >> 15, (x + d >= 0) & (x + d < W));
        const int16 cr = select((int16)COST_MAX, (num_r * r) >> 15, (x - d >= 0) & (x - d < W));
        vstore16(convert_short16(min(cl, cr)), 0, cost + IDX(y, x) * NS + 16 * k);
    }
}

// A path's label row lives in a private array with one BIG guard on each side:
// row[1 + i] = L_r(q, i), so the labels' neighbours are unaligned vector loads.
#define ROW (NS + 2)

// The first pixel of a path: L_r = C.
inline short path_start(__global const short *c, __global ushort *t, short *cur) {
    short16 mv = (short16)BIG;
    cur[0] = BIG;
    cur[NS + 1] = BIG;
    for (int k = 0; k < NBLK; ++k) {
        const short16 valid = (short)(16 * k) + SLANES < (short)NDISP;
        const short16 v = select((short16)BIG, vload16(0, c + 16 * k), valid);
        vstore16(v, 0, cur + 1 + 16 * k);
        mv = min(mv, v);
        vstore16(vload16(0, t + 16 * k) + as_ushort16(select((short16)0, v, valid)), 0,
                 t + 16 * k);
    }
    return hmin16s(mv);
}

// One step of a path: L_r(p) from L_r(q) = prev (least value m), added to total at t.
inline short path_step(__global const short *c, __global ushort *t, const short *prev,
                       short *cur, const short m, const int jump, const short p1) {
    const short16 mj = (short16)(short)(m + jump);
    const short16 mm = (short16)m;
    short16 nmv = (short16)BIG;
    cur[0] = BIG;
    cur[NS + 1] = BIG;
    for (int k = 0; k < NBLK; ++k) {
        const short16 here = vload16(0, prev + 1 + 16 * k);
        const short16 near = min(vload16(0, prev + 16 * k), vload16(0, prev + 2 + 16 * k));
        const short16 best = min(min(here, mj), near + (short16)p1);
        const short16 valid = (short)(16 * k) + SLANES < (short)NDISP;
        const short16 v = select((short16)BIG, vload16(0, c + 16 * k) + best - mm, valid);
        vstore16(v, 0, cur + 1 + 16 * k);
        nmv = min(nmv, v);
        vstore16(vload16(0, t + 16 * k) + as_ushort16(select((short16)0, v, valid)), 0,
                 t + 16 * k);
    }
    return hmin16s(nmv);
}

inline int jump_penalty(const int ic, const int ip, const int p1, const int p2,
                        const int p2_edge) {
    return max(p1, (p2 * p2_edge) / (p2_edge + (int)abs(ic - ip)));
}

// One work-item per path line in direction (dy, dx): it starts on a pixel without predecessor
// and walks until it leaves the image, adding L_r to total.
__kernel void sgm_path(__global const short *cost, __global const int *center,
                       __global ushort *total, const int H, const int W, const int dy,
                       const int dx, const int nlines, const int p1, const int p2,
                       const int p2_edge) {
    const int l = get_global_id(0);
    if (l >= nlines) return;
    int y, x;
    if (dx == 0) {
        x = l;
        y = dy > 0 ? 0 : H - 1;
    } else if (l < H) {
        y = l;
        x = dx > 0 ? 0 : W - 1;
    } else {
        x = dx > 0 ? l - H + 1 : W - 2 - (l - H);
        y = dy > 0 ? 0 : H - 1;
    }
    short a[ROW], b[ROW];
    short *prev = a, *cur = b;
    size_t p = IDX(y, x);
    short m = path_start(cost + p * NS, total + p * NS, prev);
    int ip = center[p];
    for (y += dy, x += dx; y >= 0 && y < H && x >= 0 && x < W; y += dy, x += dx) {
        p = IDX(y, x);
        const int ic = center[p];
        m = path_step(cost + p * NS, total + p * NS, prev, cur, m,
                      jump_penalty(ic, ip, p1, p2, p2_edge), p1);
        short *swap = prev;
        prev = cur;
        cur = swap;
        ip = ic;
    }
}

// Vertical paths (dx = 0), COLS neighbouring columns per work-item walked row by row: each
// row step reads one contiguous run of the volumes.
__kernel void sgm_vertical(__global const short *cost, __global const int *center,
                           __global ushort *total, const int H, const int W, const int dy,
                           const int p1, const int p2, const int p2_edge) {
    const int x0 = get_global_id(0) * COLS;
    if (x0 >= W) return;
    const int n = min(COLS, W - x0);
    short a[COLS][ROW], b[COLS][ROW];
    short m[COLS];
    int y = dy > 0 ? 0 : H - 1;
    for (int c = 0; c < n; ++c) {
        const size_t p = IDX(y, x0 + c);
        m[c] = path_start(cost + p * NS, total + p * NS, a[c]);
    }
    for (int s = 1; s < H; ++s) {
        const int yp = y;
        y += dy;
        for (int c = 0; c < n; ++c) {
            const size_t p = IDX(y, x0 + c);
            const int jump = jump_penalty(center[p], center[IDX(yp, x0 + c)], p1, p2, p2_edge);
            const short *prev = (s & 1) ? a[c] : b[c];
            short *cur = (s & 1) ? b[c] : a[c];
            m[c] = path_step(cost + p * NS, total + p * NS, prev, cur, m[c], jump, p1);
        }
    }
}

// Step 4 of the reference, one work-item per row: the centre winners of each pixel, and the
// side views' winners by a running minimum of the key S·NS + label over the centre pixels that
// map onto each side-view pixel (the key's least value is the least S, ties to the smaller
// label). The keys are kept in rows of KP = W + 2·KPAD ints, KPAD beyond the largest |d| on
// each side, so that sixteen labels update sixteen neighbouring keys with vector operations.
__kernel void winners(__global const ushort *total, const int H, const int W, const int dmin,
                      const int KPAD, __global int *keys_l, __global int *keys_r,
                      __global int *best_out, __global int *s_best_out,
                      __global int *s_prev_out, __global int *s_next_out,
                      __global int *s_second_out, __global int *view_left,
                      __global int *view_right) {
    const int y = get_global_id(0);
    if (y >= H) return;
    const int kp = W + 2 * KPAD;
    __global int *kl = keys_l + (size_t)y * kp + KPAD;
    __global int *kr = keys_r + (size_t)y * kp + KPAD;
    for (int u = -KPAD; u < W + KPAD; ++u) {
        kl[u] = INT_MAX;
        kr[u] = INT_MAX;
    }
    for (int x = 0; x < W; ++x) {
        const size_t q = IDX(y, x);
        __global const ushort *s = total + q * NS;
        // per lane the first least value; then the least over lanes, ties to the smaller label
        int16 bv = (int16)INT_MAX, bi = (int16)0;
        for (int k = 0; k < NBLK; ++k) {
            const int16 label = 16 * k + LANES;
            const int16 v = select((int16)INT_MAX, convert_int16(vload16(0, s + 16 * k)),
                                   label < NDISP);
            const int16 better = v < bv;
            bv = select(bv, v, better);
            bi = select(bi, label, better);
            // centre pixel x at label i is seen at x + d_i in the left view, x - d_i in the right
            const int16 key = select((int16)INT_MAX, v * NS + label, label < NDISP);
            const int u = x + dmin + 16 * k;
            vstore16(min(vload16(0, kl + u), key), 0, kl + u);
            const int16 rev = key.sFEDCBA9876543210;
            vstore16(min(vload16(0, kr + x - dmin - 16 * k - 15), rev), 0,
                     kr + x - dmin - 16 * k - 15);
        }
        const int sb = hmin16(bv);
        const int best = hmin16(select((int16)INT_MAX, bi, bv == sb));
        int16 sv = (int16)INT_MAX;
        for (int k = 0; k < NBLK; ++k) {
            const int16 label = 16 * k + LANES;
            const int16 far = (label < NDISP) & ((label - best >= 2) | (best - label >= 2));
            sv = min(sv, select((int16)INT_MAX, convert_int16(vload16(0, s + 16 * k)), far));
        }
        const int second = hmin16(sv);
        best_out[q] = best;
        s_best_out[q] = sb;
        s_prev_out[q] = s[max(best - 1, 0)];
        s_next_out[q] = s[min(best + 1, NDISP - 1)];
        s_second_out[q] = second == INT_MAX ? sb : second;
    }
    for (int x = 0; x < W; ++x) {
        view_left[IDX(y, x)] = kl[x] == INT_MAX ? -1 : kl[x] % NS;
        view_right[IDX(y, x)] = kr[x] == INT_MAX ? -1 : kr[x] % NS;
    }
}

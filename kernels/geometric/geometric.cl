// The geometric-constraint Δσ search (Ban et al. 2022, §2.2) and the K-pair fusion (§3) on one
// strip of a stack.
//
// Launched by kernels/geometric/opencl.py. kernels/geometric/reference.py is the specification
// of the search and its window selection, kernels/fusion.py of the fusion, kernels/optics.py of
// Eq. 29; kernels/geometric/plan.py explains the strip layout and the moment form of Φ.
//
// Compile-time constants (-D):
//   WR     window radius R of the data term (Eq. 25)
//   NPTS   n, grid intervals per level of the multi-scale search (Eq. 38)
//   SLEV   levels of the multi-scale search (the same for every pixel of a pair)
//   VW     floats per work-item in the vector kernels (16 on AVX-512 CPUs, 1 on GPUs)
//   LS     output columns per work-group of pair_search (LS / VW work-items)
//   WIN    bank intervals the later levels read as vectors (a window shared by the lanes)
//   BW     columns per block of the stored bank levels: VW on CPUs (a work-item's levels are
//          one contiguous stream), LS on GPUs (a work-group's loads coalesce)
//   QSCALE vertical window sums are exact 64-bit integer sums of squares quantised to
//          1/QSCALE (plan.quantum_scale): the same value whatever row a sliding sum started
//          at, so a tile computes exactly what the whole image computes
//   RAW_T  the element type of the input frames (pad_strip)
//   NP     pairs fused per pixel (fuse_pairs)
//   SHIFT  1: shiftable windows (the selection of reference.select_windows); 0: centred only
//   FUSE   1: fuse_pairs fuses the pairs into depth and confidence; 0: selection only
//   KEEP   1: fuse_pairs also writes every pair's Δσ, residual, confidence (and depth)
//
// Written for PoCL on CPUs as much as for GPUs: the hot kernels are explicitly vectorised along
// x (VW columns per work-item; PoCL does not vectorise work-item loops that contain loops),
// and hot code uses plain operators on vector types (PoCL's builtins such as vload16 or fma
// are out-of-line calls here). Where lanes read different bank levels, GATHER spells out one
// load per lane.
//
// Coordinates of a strip with OUT output rows starting at image row y0:
//   src   padded input, per frame: row q is image row y0 - PAD + q, column s is image
//         column s - PAD (half-sample symmetric extension), PAD = rmax + WR; made on the
//         device from the raw frames by pad_strip;
//   lev   bank levels: level row r is image row y0 - WR + r, level column c is image column
//         c - WR. Stored per frame in column blocks of BW, row by row, every level of a row
//         together: frame slot s, level k, row r, column c at
//             slot_base[s] + ((c / BW * lev_rows + r) * slot_levels[s] + k) * BW + c % BW
//         so that pair_search, which slides down the rows reading every level of two frames,
//         reads a few contiguous streams instead of one stream per level.
//   ring   the centred search results of each pair, by image row modulo RING rows, so that
//         fuse_pairs can read the rows R above and below its own (shiftable windows).

#define CAT_(a, b) a##b
#define CAT(a, b) CAT_(a, b)

#if VW == 1
typedef float floatv;
typedef float floatv_aligned;
typedef int intv;
typedef long longv;
#define IOTA 0
#define GATHER(p, i) ((p)[i])
#define IGATHER(p, i) ((p)[i])
#elif VW == 4
typedef float4 __attribute__((aligned(4))) floatv;
typedef float4 floatv_aligned;
typedef int4 intv;
typedef long4 longv;
#define IOTA ((intv)(0, 1, 2, 3))
#define GATHER(p, i) ((floatv)((p)[(i).s0], (p)[(i).s1], (p)[(i).s2], (p)[(i).s3]))
#define IGATHER(p, i) ((intv)((p)[(i).s0], (p)[(i).s1], (p)[(i).s2], (p)[(i).s3]))
#elif VW == 8
typedef float8 __attribute__((aligned(4))) floatv;
typedef float8 floatv_aligned;
typedef int8 intv;
typedef long8 longv;
#define IOTA ((intv)(0, 1, 2, 3, 4, 5, 6, 7))
#define GATHER(p, i) ((floatv)((p)[(i).s0], (p)[(i).s1], (p)[(i).s2], (p)[(i).s3], \
                          (p)[(i).s4], (p)[(i).s5], (p)[(i).s6], (p)[(i).s7]))
#define IGATHER(p, i) ((intv)((p)[(i).s0], (p)[(i).s1], (p)[(i).s2], (p)[(i).s3], \
                          (p)[(i).s4], (p)[(i).s5], (p)[(i).s6], (p)[(i).s7]))
#elif VW == 16
typedef float16 __attribute__((aligned(4))) floatv;
typedef float16 floatv_aligned;
typedef int16 intv;
typedef long16 longv;
#define IOTA ((intv)(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15))
#define GATHER(p, i) ((floatv)((p)[(i).s0], (p)[(i).s1], (p)[(i).s2], (p)[(i).s3], \
                          (p)[(i).s4], (p)[(i).s5], (p)[(i).s6], (p)[(i).s7], \
                          (p)[(i).s8], (p)[(i).s9], (p)[(i).sa], (p)[(i).sb], \
                          (p)[(i).sc], (p)[(i).sd], (p)[(i).se], (p)[(i).sf]))
#define IGATHER(p, i) ((intv)((p)[(i).s0], (p)[(i).s1], (p)[(i).s2], (p)[(i).s3], \
                          (p)[(i).s4], (p)[(i).s5], (p)[(i).s6], (p)[(i).s7], \
                          (p)[(i).s8], (p)[(i).s9], (p)[(i).sa], (p)[(i).sb], \
                          (p)[(i).sc], (p)[(i).sd], (p)[(i).se], (p)[(i).sf]))
#else
#error "VW must be 1, 4, 8 or 16"
#endif
#if VW == 1
#define TO_INT(x) ((int)(x))
#define TO_LONG(x) ((long)(x))
#define TO_FLOAT(x) ((float)(x))
#else
#define TO_INT(x) __builtin_convertvector((x), intv)
#define TO_LONG(x) __builtin_convertvector((x), longv)
#define TO_FLOAT(x) __builtin_convertvector((x), floatv)
#endif
// Lane masks: comparisons give -1/0 per lane (1/0 when VW == 1); SEL picks per lane.
#define SEL(m, a, b) ((m) ? (a) : (b))
// OR / AND of all lanes of an intv (a plain int when VW == 1).
#if VW == 1
#define OR_LANES(v_) (v_)
#define AND_LANES(v_) (v_)
#elif VW == 4
#define OR_LANES(v_) (((v_).lo | (v_).hi).x | ((v_).lo | (v_).hi).y)
#define AND_LANES(v_) (((v_).lo & (v_).hi).x & ((v_).lo & (v_).hi).y)
#elif VW == 8
#define OR4_(v_) (((v_).lo | (v_).hi).x | ((v_).lo | (v_).hi).y)
#define AND4_(v_) (((v_).lo & (v_).hi).x & ((v_).lo & (v_).hi).y)
#define OR_LANES(v_) OR4_((v_).lo | (v_).hi)
#define AND_LANES(v_) AND4_((v_).lo & (v_).hi)
#else
#define OR4_(v_) (((v_).lo | (v_).hi).x | ((v_).lo | (v_).hi).y)
#define AND4_(v_) (((v_).lo & (v_).hi).x & ((v_).lo & (v_).hi).y)
#define OR_LANES(v_) OR4_(((v_).lo | (v_).hi).lo | ((v_).lo | (v_).hi).hi)
#define AND_LANES(v_) AND4_(((v_).lo & (v_).hi).lo & ((v_).lo & (v_).hi).hi)
#endif
// the least and the greatest lane of an intv
inline int min_lanes(const intv v)
{
    int l[VW];
    *(intv *)l = v;
    int m = l[0];
    for (int i = 1; i < VW; ++i)
        m = l[i] < m ? l[i] : m;
    return m;
}
inline int max_lanes(const intv v)
{
    int l[VW];
    *(intv *)l = v;
    int m = l[0];
    for (int i = 1; i < VW; ++i)
        m = l[i] > m ? l[i] : m;
    return m;
}
#define MIN_LANES(v_) min_lanes(v_)
#define MAX_LANES(v_) max_lanes(v_)
#define GLOAD(p) (*(__global const floatv *)(p))
#define GSTORE(p, v) (*(__global floatv *)(p) = (v))
#define LLOAD(p) (*(__local const floatv *)(p))
#define LSTORE(p, v) (*(__local floatv *)(p) = (v))
#define LLOAD_G(p) (*(__global const floatv *)(p))
#define LSTORE_G(p, v) (*(__global floatv *)(p) = (v))
#define ILLOAD(p) (*(__local const longv *)(p))
#define ILSTORE(p, v) (*(__local longv *)(p) = (v))
// a float32 square in integer quanta of 1/QSCALE (2^-40: exact down to that; squares >= 0)
#define QSQ(x) TO_LONG((x) * (x) * QSCALE)

// ---------------------------------------------------------------------------------------
// Blur bank: L_k = G_k * I (separable, sampled Gaussians of kernels/scale_space.py) for
// every (frame, level) z of the strip. A work-group computes ls·VW level columns (a multiple
// of BW) of BR level rows of one z: the vertical pass over its columns plus the horizontal
// halo goes to local memory (the BR rows share the loads of their column, and give BR
// independent FMA chains), then the horizontal pass; stored in the blocked layout above.
// BR = 8 level rows per work-item: eight independent FMA chains, and each loaded input row
// serves eight outputs. (Written out: PoCL keeps private arrays in memory, not registers.)
#define BR 8
#define ROWS8(X) X(0) X(1) X(2) X(3) X(4) X(5) X(6) X(7)
__kernel void bank_levels(
    __global const float *src, const int src_rows, const int src_stride,
    const int pad,
    __global const int *z_frame, __global const int *z_level,
    __constant float *taps, __constant int *tap_offset, __constant int *tap_radius,
    __global const int *slot_base, __global const int *slot_levels,
    __global float *lev, const int lev_rows,
    __local float *vloc)
{
    const int lid = get_local_id(0), ls = get_local_size(0);
    const int width = ls * VW;
    const int x0 = get_group_id(0) * width;
    const int r = BR * get_global_id(1), z = get_global_id(2);
    const int k = z_level[z], rk = tap_radius[k];
    __constant const float *g = taps + tap_offset[k] + rk;
    __global const float *s = src + (size_t)z_frame[z] * src_rows * src_stride
                              + (size_t)(r + pad - WR) * src_stride + (x0 + pad - WR - rk);
    const int vrow = width + 2 * rk + VW;    // floats per row of vloc
    const int nvec = (width + 2 * rk + VW - 1) / VW;

    for (int m = lid; m < nvec; m += ls) {
        __global const float *col = s + m * VW - rk * src_stride;
#define ZERO(i) floatv a##i = 0.0f;
        ROWS8(ZERO)
        floatv x0v = GLOAD(col), x1v = GLOAD(col + src_stride);
        floatv x2v = GLOAD(col + 2 * src_stride), x3v = GLOAD(col + 3 * src_stride);
        floatv x4v = GLOAD(col + 4 * src_stride), x5v = GLOAD(col + 5 * src_stride);
        floatv x6v = GLOAD(col + 6 * src_stride);
        for (int t = 0; t <= 2 * rk; ++t) {
            const floatv x7v = GLOAD(col + (t + 7) * src_stride);
            const float w = g[t - rk];
#define FMA_V(i) a##i += w * x##i##v;
            ROWS8(FMA_V)
            x0v = x1v; x1v = x2v; x2v = x3v; x3v = x4v; x4v = x5v; x5v = x6v; x6v = x7v;
        }
#define STORE_V(i) LSTORE(vloc + i * vrow + m * VW, a##i);
        ROWS8(STORE_V)
    }
    barrier(CLK_LOCAL_MEM_FENCE);
    ROWS8(ZERO)
    __local const float *v = vloc + lid * VW;
    for (int t = 0; t <= 2 * rk; ++t) {
        const float w = g[t - rk];
#define FMA_H(i) a##i += w * LLOAD(v + i * vrow + t);
        ROWS8(FMA_H)
    }
    const int c = x0 + lid * VW, slot = z_frame[z], nl = slot_levels[slot];
    const size_t row_step = (size_t)nl * BW;
    __global float *out = lev + slot_base[slot] + ((size_t)(c / BW) * lev_rows + r) * row_step
                          + (size_t)k * BW + c % BW;
#if NT_STORES
    // levels are read by later launches, long after this cache line would be evicted:
    // stream them to memory without reading the line first
    // (a whole vector at a multiple of BW = VW floats: aligned, so one streaming store each)
#define STORE_H(i) __builtin_nontemporal_store((floatv_aligned)a##i,                        \
                                               (__global floatv_aligned *)(out + i * row_step));
#else
#define STORE_H(i) GSTORE(out + i * row_step, a##i);
#endif
    ROWS8(STORE_H)
}

// ---------------------------------------------------------------------------------------
// The search (§2.2.2) for VW columns at once.
//
// Φ at a candidate: its bank interval k (table, then one step; search_plan.level_table), the
// blend weight a, and Φ = (1 - a)·P_k + a·P_{k+1} - a(1 - a)·R_k of its side (z indexes the
// side-levels). On the first level every column tries the same candidates, so k and a are
// scalars and P, R are read as vectors; later levels gather per lane.
//
// From the second level on, the ends of a level's grid are the previous level's neighbours
// of its minimum, whose Φ is known; only the inner points are evaluated. TRACK keeps the
// best point so far and the Φ, z and k of its left and right neighbours. Ties go to the
// smallest index, like numpy.argmin.
// Bank interval k, blend weight a and side-level z of a candidate that every lane tries.
inline float uniform_candidate(const float c, const int n_neg, const int n_pos,
                               __constant float *var, __constant float *inv_dt,
                               __constant int *ktable, const int ncell, const float inv_cell,
                               int *k_out, int *z_out)
{
    const float t = c * c;
    const int pos = c >= 0.0f;
    int ci = (int)((pos ? c : -c) * inv_cell);
    ci = ci < ncell - 1 ? ci : ncell - 1;
    int k = ktable[ci];
    k = var[k + 1] <= t ? k + 1 : k;
    const int top = pos ? n_pos - 2 : n_neg - 2;
    k = k < top ? k : top;
    const float a = (t - var[k]) * inv_dt[k];
    *k_out = k;
    *z_out = (pos ? n_neg : 0) + k;
    return a > 0.0f ? (a < 1.0f ? a : 1.0f) : 0.0f;
}

#define PHI_UNIFORM(z, a)                                                                \
    ((1.0f - (a)) * LLOAD(mp + (z) * LS + col) + (a) * LLOAD(mp + ((z) + 1) * LS + col)   \
     - (a) * (1.0f - (a)) * LLOAD(mr + (z) * LS + col))

#define TRACK(v, zi, ki, i)                                                              \
    {                                                                                    \
        nrv = SEL(want_right, (v), nrv);                                                 \
        nrz = SEL(want_right, (zi), nrz);                                                \
        nrk = SEL(want_right, (ki), nrk);                                                \
        const intv is_best = (v) < best_v;                                               \
        nlv = SEL(is_best, pv, nlv);                                                     \
        nlz = SEL(is_best, pz, nlz);                                                     \
        nlk = SEL(is_best, pk, nlk);                                                     \
        best_v = SEL(is_best, (v), best_v);                                              \
        best = SEL(is_best, (intv)(i), best);                                            \
        zb = SEL(is_best, (zi), zb);                                                     \
        kb = SEL(is_best, (ki), kb);                                                     \
        want_right = is_best;                                                            \
        pv = (v);                                                                        \
        pz = (zi);                                                                       \
        pk = (ki);                                                                       \
    }

// After a level: the minimum, the neighbours' Φ for the next grid's ends, the shrunk interval.
#define FINISH_LEVEL(step)                                                               \
    {                                                                                    \
        phi_min = best_v;                                                                \
        z_best = zb;                                                                     \
        k_best = kb;                                                                     \
        const intv inner_lo = best > 0, inner_hi = best < NPTS;                          \
        lv = SEL(inner_lo, nlv, best_v); lz = SEL(inner_lo, nlz, zb); lk = SEL(inner_lo, nlk, kb); \
        rv = SEL(inner_hi, nrv, best_v); rz = SEL(inner_hi, nrz, zb); rk = SEL(inner_hi, nrk, kb); \
        const intv below = SEL(inner_lo, best - 1, (intv)0);                             \
        const intv above = SEL(inner_hi, best + 1, (intv)NPTS);                          \
        lo = lo + (step) * TO_FLOAT(below);                                              \
        delta = lo + (step) * TO_FLOAT(best - below);                                    \
        hi = lo + (step) * TO_FLOAT(above - below);                                      \
    }

#define RESET_TRACK()                                                                    \
    best_v = INFINITY; nlv = 0.0f; nrv = 0.0f; pv = 0.0f;                                \
    best = 0; zb = 0; kb = 0; nlz = 0; nlk = 0; nrz = 0; nrk = 0; pz = 0; pk = 0;         \
    want_right = 0;

// ---------------------------------------------------------------------------------------
// One pair on one strip: windowed moments, the multi-scale search, confidence.
//
// A work-group (LS / VW work-items) owns LS output columns and a run of output rows, which it
// slides down twice. Vertical window sums are exact integers (in local memory, kept as floats
// beside them); horizontal sums are floats, always added in the same order, so no sum depends
// on the tile.
//
// Phase A: the first level of the search tries the same NPTS + 1 candidates at every pixel,
// so its Φ is summed directly, Φ = Σ_W (L_k + a·(L_{k+1} − L_k) − T)² (the reference's
// quadratic in a, one window sum per candidate). Its minimum, mean and the Φ of the minimum's
// neighbours go to `scratch`, and the work-group notes which bank intervals the later levels
// can reach: they all lie between the neighbours of the first level's minimum (`reach`, a
// table per minimum, one interval of margin either side).
//
// Phase B: P_z and R_z (z: side-levels, z < n_neg levels of frame i against frame j,
// Eq. 23; then n_pos levels of frame j against frame i, Eq. 22) only for those intervals, and
// the later levels of the search. Results go to the ring rows of their image rows.
__kernel void pair_search(
    __global const float *lev, const int lev_rows,
    const int neg_src, const int neg_src_nl, const int neg_tgt, const int neg_tgt_nl,
    const int n_neg,
    const int pos_src, const int pos_src_nl, const int pos_tgt, const int pos_tgt_nl,
    const int n_pos,
    __constant float *var, __constant float *inv_dt,
    __constant int *ktable, const int ncell, const float inv_cell,
    const float alpha, const float beta,
    const float noise_floor, const float noise_var, const float inv_span2,
    const int out_rows, const int rows_per_group,
    __global float *out_delta, __global float *out_resid, __global float *out_conf,
    const int y0, const int ring, const int out_offset, const int out_stride,
    __constant int *reach, __global float *scratch,
    __local long *vsp, __local long *vsr, __local float *vfp, __local float *vfr,
    __local float *mp, __local float *mr, __local int *bounds)
{
    const int lid = get_local_id(0);
    const int x0 = get_group_id(0) * LS;
    const int r0 = get_group_id(1) * rows_per_group;
    const int r1 = r0 + rows_per_group < out_rows ? r0 + rows_per_group : out_rows;
    const int nvec = (LS + 2 * WR + VW - 1) / VW;    // vectors of window columns
    const int vs = nvec * VW;                         // numbers per z in vsp, vsr, vfp, vfr
    const float area = (2 * WR + 1) * (2 * WR + 1);
    const float step0 = (beta - alpha) / NPTS;
    __global float *keep = scratch + (size_t)(get_group_id(1) * get_num_groups(0)
                                              + get_group_id(0)) * 5 * rows_per_group * LS;

    // the first level's candidates: the same for every pixel
    int cz[NPTS + 1], ck[NPTS + 1];
    float ca[NPTS + 1];
    {
        float c = alpha;
        for (int i = 0; i <= NPTS; ++i, c += step0)
            ca[i] = uniform_candidate(c, n_neg, n_pos, var, inv_dt, ktable, ncell, inv_cell,
                                      &ck[i], &cz[i]);
    }

    // ---- phase A
    int reached = 0;  // bit b: grid point b is the first level's minimum at some pixel
    const size_t lstep_s[2] = {(size_t)neg_src_nl * BW, (size_t)pos_src_nl * BW};
    const size_t tstep_s[2] = {(size_t)neg_tgt_nl * BW, (size_t)pos_tgt_nl * BW};
    for (int r = r0; r < r1; ++r) {
        for (int m = lid; m < nvec; m += LS / VW) {
            const int col = x0 + m * VW;
            const size_t blk = (size_t)(col / BW) * lev_rows, cin = col % BW;
            // each side's source frame levels and target frame at this column
            __global const float *L_s[2] = {lev + neg_src + blk * lstep_s[0] + cin,
                                            lev + pos_src + blk * lstep_s[1] + cin};
            floatv tn_s[2], to_s[2];
#if PREFETCH
            // the levels come from memory (streamed out by bank_levels): ask for the row that
            // the slide reaches PREFETCH rows from now, every level of both frames
            if (r + 2 * WR + PREFETCH < lev_rows) {
                const int q = r + 2 * WR + PREFETCH;
                for (int j = 0; j < neg_src_nl; ++j)
                    __builtin_prefetch(L_s[0] + q * lstep_s[0] + j * BW);
                for (int j = 0; j < pos_src_nl; ++j)
                    __builtin_prefetch(L_s[1] + q * lstep_s[1] + j * BW);
            }
#endif
            for (int side = 0; side < 2; ++side) {
                __global const float *T = lev + (side ? pos_tgt : neg_tgt)
                                          + blk * tstep_s[side] + cin;
                tn_s[side] = GLOAD(T + (r + 2 * WR) * tstep_s[side]);
                to_s[side] = r > r0 ? GLOAD(T + (r - 1) * tstep_s[side]) : (floatv)0.0f;
            }
            for (int i = 0; i <= NPTS; ++i) {
                const int side = cz[i] >= n_neg;
                const float a = ca[i];
                const size_t lstep = lstep_s[side];
                __global const float *L = L_s[side] + ck[i] * BW;
                const int at = i * vs + m * VW;
                longv sp;
                if (r == r0) {
                    const size_t tstep = tstep_s[side];
                    __global const float *T = lev + (side ? pos_tgt : neg_tgt) + blk * tstep
                                              + cin;
                    sp = 0;
                    for (int q = r; q <= r + 2 * WR; ++q) {
                        const floatv l0 = GLOAD(L + q * lstep), l1 = GLOAD(L + q * lstep + BW);
                        const floatv e = (l0 + a * (l1 - l0)) - GLOAD(T + q * tstep);
                        sp += QSQ(e);
                    }
                } else {
                    __global const float *ln = L + (r + 2 * WR) * lstep;
                    __global const float *lo = L + (r - 1) * lstep;
                    const floatv n0 = GLOAD(ln), n1 = GLOAD(ln + BW);
                    const floatv o0 = GLOAD(lo), o1 = GLOAD(lo + BW);
                    const floatv en = (n0 + a * (n1 - n0)) - tn_s[side];
                    const floatv eo = (o0 + a * (o1 - o0)) - to_s[side];
                    sp = ILLOAD(vsp + at) + (QSQ(en) - QSQ(eo));
                }
                ILSTORE(vsp + at, sp);
                LSTORE(vfp + at, TO_FLOAT(sp) * (1.0f / QSCALE));
            }
        }
        barrier(CLK_LOCAL_MEM_FENCE);
        {
            const int m = lid, col = m * VW;
            floatv best_v, nlv, nrv, pv, sum = 0.0f;
            intv best, zb, kb, nlz, nlk, nrz, nrk, pz, pk, want_right;
            RESET_TRACK()
            for (int i = 0; i <= NPTS; ++i) {
                __local const float *p = vfp + i * vs + col;
                floatv v = LLOAD(p);
                for (int t = 1; t <= 2 * WR; ++t)
                    v += LLOAD(p + t);
                sum += v;
                TRACK(v, (intv)cz[i], (intv)ck[i], i)
            }
            const size_t at = (size_t)(r - r0) * LS + col;
            const size_t f = (size_t)rows_per_group * LS;
            LSTORE_G(keep + at, TO_FLOAT(best));
            LSTORE_G(keep + f + at, sum / (NPTS + 1));
            LSTORE_G(keep + 2 * f + at, SEL(best > 0, nlv, best_v));
            LSTORE_G(keep + 3 * f + at, SEL(best < NPTS, nrv, best_v));
            LSTORE_G(keep + 4 * f + at, best_v);
            reached |= OR_LANES((intv)1 << best);
        }
        barrier(CLK_LOCAL_MEM_FENCE);
    }
    // the intervals the later levels can reach from the minima, on each side
    int lo_neg = n_neg, hi_neg = -1, lo_pos = n_pos, hi_pos = -1;
    for (int b = 0; b <= NPTS; ++b) {
        if (!((reached >> b) & 1))
            continue;
        lo_neg = reach[4 * b] < lo_neg ? reach[4 * b] : lo_neg;
        hi_neg = reach[4 * b + 1] > hi_neg ? reach[4 * b + 1] : hi_neg;
        lo_pos = reach[4 * b + 2] < lo_pos ? reach[4 * b + 2] : lo_pos;
        hi_pos = reach[4 * b + 3] > hi_pos ? reach[4 * b + 3] : hi_pos;
    }
    bounds[4 * lid] = lo_neg;
    bounds[4 * lid + 1] = hi_neg;
    bounds[4 * lid + 2] = lo_pos;
    bounds[4 * lid + 3] = hi_pos;
    barrier(CLK_LOCAL_MEM_FENCE);
    int klo_neg = n_neg, khi_neg = -1, klo_pos = n_pos, khi_pos = -1;
    for (int w = 0; w < LS / VW; ++w) {
        klo_neg = bounds[4 * w] < klo_neg ? bounds[4 * w] : klo_neg;
        khi_neg = bounds[4 * w + 1] > khi_neg ? bounds[4 * w + 1] : khi_neg;
        klo_pos = bounds[4 * w + 2] < klo_pos ? bounds[4 * w + 2] : klo_pos;
        khi_pos = bounds[4 * w + 3] > khi_pos ? bounds[4 * w + 3] : khi_pos;
    }

    // ---- phase B: P_k for intervals klo … khi + 1, R_k for klo … khi, on each side
    for (int r = r0; r < r1; ++r) {
        for (int m = lid; m < nvec; m += LS / VW) {
            const int col = x0 + m * VW;
            const size_t blk = (size_t)(col / BW) * lev_rows, cin = col % BW;
            for (int side = 0; side < 2; ++side) {
                const int n = side ? n_pos : n_neg;
                const int z0 = side ? n_neg : 0;
                const int ka = side ? klo_pos : klo_neg, kr = side ? khi_pos : khi_neg;
                const int kb = kr + 1 < n ? kr + 1 : n - 1;
                if (ka > kr)
                    continue;
                const size_t lstep = (size_t)(side ? pos_src_nl : neg_src_nl) * BW;
                const size_t tstep = (size_t)(side ? pos_tgt_nl : neg_tgt_nl) * BW;
                __global const float *L = lev + (side ? pos_src : neg_src) + blk * lstep + cin;
                __global const float *T = lev + (side ? pos_tgt : neg_tgt) + blk * tstep + cin;
                if (r == r0) {
                    for (int k = ka; k <= kb; ++k) {
                        longv sp = 0, sr = 0;
                        for (int q = r; q <= r + 2 * WR; ++q) {
                            __global const float *l = L + q * lstep + k * BW;
                            const floatv e = GLOAD(l) - GLOAD(T + q * tstep);
                            sp += QSQ(e);
                            if (k <= kr) {
                                const floatv d = GLOAD(l + BW) - GLOAD(l);
                                sr += QSQ(d);
                            }
                        }
                        const int at = (z0 + k) * vs + m * VW;
                        ILSTORE(vsp + at, sp);
                        ILSTORE(vsr + at, sr);
                        LSTORE(vfp + at, TO_FLOAT(sp) * (1.0f / QSCALE));
                        LSTORE(vfr + at, TO_FLOAT(sr) * (1.0f / QSCALE));
                    }
                } else {
                    __global const float *ln_ = L + (r + 2 * WR) * lstep;
                    __global const float *lo_ = L + (r - 1) * lstep;
                    const floatv tn = GLOAD(T + (r + 2 * WR) * tstep);
                    const floatv to = GLOAD(T + (r - 1) * tstep);
                    floatv ln = GLOAD(ln_ + ka * BW), lo = GLOAD(lo_ + ka * BW);
                    for (int k = ka; k <= kb; ++k) {
                        const int at = (z0 + k) * vs + m * VW;
                        const floatv en = ln - tn, eo = lo - to;
                        const longv sp = ILLOAD(vsp + at) + (QSQ(en) - QSQ(eo));
                        ILSTORE(vsp + at, sp);
                        LSTORE(vfp + at, TO_FLOAT(sp) * (1.0f / QSCALE));
                        if (k < kb || (k == kr && k + 1 < n)) {
                            const floatv ln1 = GLOAD(ln_ + (k + 1) * BW);
                            const floatv lo1 = GLOAD(lo_ + (k + 1) * BW);
                            if (k <= kr) {
                                const floatv dn = ln1 - ln, d_o = lo1 - lo;
                                const longv sr = ILLOAD(vsr + at) + (QSQ(dn) - QSQ(d_o));
                                ILSTORE(vsr + at, sr);
                                LSTORE(vfr + at, TO_FLOAT(sr) * (1.0f / QSCALE));
                            }
                            ln = ln1;
                            lo = lo1;
                        }
                    }
                }
            }
        }
        barrier(CLK_LOCAL_MEM_FENCE);

        {
            const int m = lid;
            for (int side = 0; side < 2; ++side) {
                const int n = side ? n_pos : n_neg;
                const int ka = side ? klo_pos : klo_neg, kr = side ? khi_pos : khi_neg;
                const int kb = kr + 1 < n ? kr + 1 : n - 1;
                if (ka > kr)
                    continue;
                for (int z = (side ? n_neg : 0) + ka; z <= (side ? n_neg : 0) + kb; ++z) {
                    __local const float *p = vfp + z * vs + m * VW;
                    __local const float *q = vfr + z * vs + m * VW;
                    floatv sp = LLOAD(p), sr = LLOAD(q);
                    for (int i = 1; i <= 2 * WR; ++i) {
                        sp += LLOAD(p + i);
                        sr += LLOAD(q + i);
                    }
                    LSTORE(mp + z * LS + m * VW, sp);
                    LSTORE(mr + z * LS + m * VW, sr);
                }
            }

            // the search (§2.2.2) and the confidence of the same columns
            const int col = m * VW;
            const intv lane = col + IOTA;
            floatv best_v, nlv, nrv, pv, lv, rv, phi_min, mean0, delta;
            intv best, zb, kb, nlz, nlk, nrz, nrk, pz, pk, want_right, lz, lk, rz, rk;
            intv z_best, k_best;

            // the first level, from phase A
            const size_t at = (size_t)(r - r0) * LS + col;
            const size_t f = (size_t)rows_per_group * LS;
            best = TO_INT(LLOAD_G(keep + at));
            mean0 = LLOAD_G(keep + f + at);
            lv = LLOAD_G(keep + 2 * f + at);
            rv = LLOAD_G(keep + 3 * f + at);
            phi_min = LLOAD_G(keep + 4 * f + at);
            const intv inner_lo = best > 0, inner_hi = best < NPTS;
            const intv below = SEL(inner_lo, best - 1, (intv)0);
            const intv above = SEL(inner_hi, best + 1, (intv)NPTS);
            // every lane tried the same first-level candidates: each lane's minimum and its
            // neighbours are picked among the (few) minima present, not gathered per lane
            const int present = OR_LANES((intv)1 << best);
            z_best = 0; k_best = 0; lz = 0; lk = 0; rz = 0; rk = 0;
            for (int b = 0; b <= NPTS; ++b) {
                if (!((present >> b) & 1))
                    continue;
                const intv on = best == b;
                const int bl = b > 0 ? b - 1 : 0, ba = b < NPTS ? b + 1 : NPTS;
                z_best = SEL(on, (intv)cz[b], z_best);
                k_best = SEL(on, (intv)ck[b], k_best);
                lz = SEL(on, (intv)cz[bl], lz);
                lk = SEL(on, (intv)ck[bl], lk);
                rz = SEL(on, (intv)cz[ba], rz);
                rk = SEL(on, (intv)ck[ba], rk);
            }
            floatv lo = alpha, hi;
            lo = lo + step0 * TO_FLOAT(below);
            delta = lo + step0 * TO_FLOAT(best - below);
            hi = lo + step0 * TO_FLOAT(above - below);
            // level 1: its grid depends only on the level-0 minimum, so each of the (few)
            // minima present among the lanes gives uniform candidates
            if (SLEV > 1) {
                const intv best0 = best;
                RESET_TRACK()
                const floatv step = (hi - lo) / NPTS;
                TRACK(lv, lz, lk, 0)
                for (int i = 1; i < NPTS; ++i) {
                    floatv v = 0.0f;
                    intv zi = 0, ki = 0;
                    for (int b = 0; b <= NPTS; ++b) {
                        if (!((present >> b) & 1)) continue;
                        const int below = b > 0 ? b - 1 : 0, above = b < NPTS ? b + 1 : NPTS;
                        const float lo_b = alpha + step0 * below;
                        const float step_b = (lo_b + step0 * (above - below) - lo_b) / NPTS;
                        int k, z;
                        const float a = uniform_candidate(lo_b + step_b * i, n_neg, n_pos, var,
                                                          inv_dt, ktable, ncell, inv_cell, &k, &z);
                        const intv on = best0 == b;
                        v = SEL(on, PHI_UNIFORM(z, a), v);
                        zi = SEL(on, (intv)z, zi);
                        ki = SEL(on, (intv)k, ki);
                    }
                    TRACK(v, zi, ki, i)
                }
                TRACK(rv, rz, rk, NPTS)
                FINISH_LEVEL(step)
            }
            // later levels: a grid per column. The candidates of a lane lie between the bank
            // intervals of its grid's ends (lk, rk, known from the previous level). Where the
            // lanes' ends share one side and at most WIN intervals, with one of margin either
            // side (float rounding of the ends), P and R of those side-levels are read once as
            // vectors and a candidate's interval is the count of the window's variances at or
            // below its t: the same interval as the table's, without gathers. Otherwise, where
            // every lane's interval lies within two bank intervals, P, R and the variances are
            // gathered once for the level; otherwise per candidate.
            for (int level = 2; level < SLEV; ++level) {
                RESET_TRACK()
                const floatv step = (hi - lo) / NPTS;
                TRACK(lv, lz, lk, 0)
                const intv kd = rk - lk;
                const intv l_neg = lz < n_neg, r_neg = rz < n_neg;
                const int all_neg = AND_LANES(l_neg & r_neg) != 0;
                const int all_pos = OR_LANES(l_neg | r_neg) == 0;
                const int w_top = (all_neg ? n_neg : n_pos) - 2;
                int w_lo = MIN_LANES(SEL(kd < 0, rk, lk)) - 1;
                int w_hi = MAX_LANES(SEL(kd < 0, lk, rk)) + 1;
                w_lo = w_lo > 0 ? w_lo : 0;
                w_hi = w_hi < w_top ? w_hi : w_top;
                const intv near = (l_neg == r_neg) & (kd <= 1) & (kd >= -1);
                if ((all_neg || all_pos) && w_hi - w_lo < WIN) {
                    const int zo = all_neg ? 0 : n_neg;
                    const int nw = w_hi - w_lo + 1;
                    floatv pw[WIN + 1], rw[WIN];
                    for (int j = 0; j <= nw; ++j) {
                        pw[j] = LLOAD(mp + (zo + w_lo + j) * LS + col);
                        if (j < nw)
                            rw[j] = LLOAD(mr + (zo + w_lo + j) * LS + col);
                    }
                    floatv c = lo + step;
                    for (int i = 1; i < NPTS; ++i, c += step) {
                        const floatv t = c * c;
                        floatv p0 = pw[0], p1 = pw[1], r_ = rw[0];
                        floatv v0 = var[w_lo], idt = inv_dt[w_lo];
                        intv k = w_lo;
                        for (int j = 1; j < nw; ++j) {
                            const intv up = t >= var[w_lo + j];
                            p0 = SEL(up, pw[j], p0);
                            p1 = SEL(up, pw[j + 1], p1);
                            r_ = SEL(up, rw[j], r_);
                            v0 = SEL(up, (floatv)var[w_lo + j], v0);
                            idt = SEL(up, (floatv)inv_dt[w_lo + j], idt);
                            k = SEL(up, (intv)(w_lo + j), k);
                        }
                        floatv a = (t - v0) * idt;
                        a = SEL(a > 0.0f, SEL(a < 1.0f, a, (floatv)1.0f), (floatv)0.0f);
                        const floatv v = (1.0f - a) * p0 + a * p1 - a * (1.0f - a) * r_;
                        TRACK(v, k + zo, k, i)
                    }
                } else if (AND_LANES(near)) {
                    const intv down = kd < 0;
                    const intv k0 = SEL(down, rk, lk), z0 = SEL(down, rz, lz);
                    const intv two = kd != 0;
                    const floatv var0 = GATHER(var, k0), var1 = GATHER(var, k0 + 1);
                    const floatv idt0 = GATHER(inv_dt, k0), idt1 = GATHER(inv_dt, k0 + 1);
                    const intv at = z0 * LS + lane;
                    const floatv p0 = GATHER(mp, at), p1 = GATHER(mp, at + LS);
                    const floatv p2 = GATHER(mp, SEL(two, at + 2 * LS, at + LS));
                    const floatv r0 = GATHER(mr, at), r1 = GATHER(mr, at + LS);
                    floatv c = lo + step;
                    for (int i = 1; i < NPTS; ++i, c += step) {
                        const floatv t = c * c;
                        const intv up = two & (t >= var1);
                        floatv a = (t - SEL(up, var1, var0)) * SEL(up, idt1, idt0);
                        a = SEL(a > 0.0f, SEL(a < 1.0f, a, (floatv)1.0f), (floatv)0.0f);
                        const floatv v = (1.0f - a) * SEL(up, p1, p0) + a * SEL(up, p2, p1)
                                         - a * (1.0f - a) * SEL(up, r1, r0);
                        TRACK(v, SEL(up, z0 + 1, z0), SEL(up, k0 + 1, k0), i)
                    }
                } else {
                    floatv c = lo + step;
                    for (int i = 1; i < NPTS; ++i, c += step) {
                        const floatv t = c * c;
                        const intv pos = c >= 0.0f;
                        intv ci = TO_INT(SEL(pos, c, -c) * inv_cell);
                        ci = SEL(ci < ncell - 1, ci, (intv)(ncell - 1));
                        intv k = IGATHER(ktable, ci);
                        k = SEL(GATHER(var, k + 1) <= t, k + 1, k);
                        const intv top = SEL(pos, (intv)(n_pos - 2), (intv)(n_neg - 2));
                        k = SEL(k < top, k, top);
                        floatv a = (t - GATHER(var, k)) * GATHER(inv_dt, k);
                        a = SEL(a > 0.0f, SEL(a < 1.0f, a, (floatv)1.0f), (floatv)0.0f);
                        const intv z = SEL(pos, k + n_neg, k);
                        const intv at = z * LS + lane;
                        const floatv v = (1.0f - a) * GATHER(mp, at) + a * GATHER(mp, at + LS)
                                         - a * (1.0f - a) * GATHER(mr, at);
                        TRACK(v, z, k, i)
                    }
                }
                TRACK(rv, rz, rk, NPTS)
                FINISH_LEVEL(step)
            }

            const floatv idt = GATHER(inv_dt, k_best);
            const floatv slope = GATHER(mr, z_best * LS + lane) * idt * idt;
            floatv contrast = (mean0 - phi_min) / (mean0 + noise_floor + 1e-30f);
            contrast = SEL(contrast > 0.0f, SEL(contrast < 1.0f, contrast, (floatv)1.0f),
                           (floatv)0.0f);
            const floatv resid = phi_min / area;
            const floatv var_u = SEL(resid > noise_var, resid, (floatv)noise_var)
                                 / SEL(slope > 1e-30f, slope, (floatv)1e-30f);
            const size_t o = (size_t)out_offset
                             + (size_t)((y0 + r) % ring) * out_stride + x0 + col;
            GSTORE(out_delta + o, delta);
            GSTORE(out_resid + o, resid);
            GSTORE(out_conf + o, contrast / (1.0f + var_u * inv_span2));
        }
        barrier(CLK_LOCAL_MEM_FENCE);
    }
}

// ---------------------------------------------------------------------------------------
// A strip's padded input from the raw frames: half-sample symmetric rows and columns (tables
// of plan.reflect_index), times the intensity scale. rows[row0 + q] is the image row of
// padded row q; slot s holds frame slot_frame[s].
__kernel void pad_strip(
    __global const RAW_T *raw, const int raw_h, const int raw_w,
    __global const int *slot_frame, __global const int *rows, const int row0,
    __global const int *cols, const float scale,
    __global float *src, const int src_rows, const int src_cols)
{
    const int s = get_global_id(0), q = get_global_id(1), slot = get_global_id(2);
    __global const RAW_T *frame = raw + (size_t)slot_frame[slot] * raw_h * raw_w;
    src[((size_t)slot * src_rows + q) * src_cols + s] =
        scale * (float)frame[(size_t)rows[row0 + q] * raw_w + cols[s]];
}

// ---------------------------------------------------------------------------------------
// Window selection, Eq. 29 and K-pair fusion of VW pixels of one image row.
//
// Shiftable windows (reference.select_windows): where the centred window's mean squared
// residual exceeds γσ_n² (switch_noise), a window centred R px up, down, left or right is
// taken when its residual times 1 + margin (switch_factor) beats the best so far and its
// confidence is at least half the centred one's; the chosen window's Δσ, residual and
// confidence are those of the centred search at the shifted pixel, clamped to the image.
//
// Eq. 29 per pair (optics.PairDepthMap; u = Δσ|Δσ|): kind 0, depth = c0 + c1·u; kind 1,
// x = c1·u / (1 + √(1 + c1·u)), depth = 1 / (c0 − c2·x), NaN where 1 + c1·u < 0 or the depth
// is not positive and finite.
//
// Fusion (fusion.fuse_pair_depths): the vote histogram smoothed over three bins peaks at a
// bin next to some vote, so only the bins of the votes and their neighbours are candidates;
// their smoothed counts are summed vote by vote, and ties go to the lowest bin.
inline floatv load_shifted(__global const float *row, const int x0, const int dx,
                           const int width)
{
    const int xa = x0 + dx;
    if (xa >= 0 && xa + VW <= width)
        return GLOAD(row + xa);
    intv xi = (intv)xa + IOTA;
    xi = SEL(xi < 0, (intv)0, xi);
    xi = SEL(xi > width - 1, (intv)(width - 1), xi);
    return GATHER(row, xi);
}

inline void store_row(__global float *row, const int x0, const int width, const floatv v)
{
    if (x0 + VW <= width) {
        GSTORE(row + x0, v);
    } else {
        float lanes[VW];
        *(floatv *)lanes = v;
        for (int l = 0; x0 + l < width; ++l)
            row[x0 + l] = lanes[l];
    }
}

__kernel void fuse_pairs(
    __global const float *c_delta, __global const float *c_resid, __global const float *c_conf,
    const int ring, const int ring_stride,
    const int height, const int width, const int y_first,
    const float switch_noise, const float switch_factor,
    __constant float *depth_map,
    const float lo_hi, const float lo_lo, const float inv_width, const int bins,
    const float min_conf,
    __global float *depth, __global float *conf,
    __global float *p_delta, __global float *p_resid, __global float *p_conf,
    __global float *p_depth)
{
    const int x0 = get_global_id(0) * VW, y = y_first + get_global_id(1);
    if (x0 >= width)
        return;
    const size_t plane = (size_t)ring * ring_stride, image = (size_t)height * width;
#if FUSE
    floatv dv[NP], wv[NP], vv[NP];
    intv iv[NP];
#endif
    for (int p = 0; p < NP; ++p) {
        const size_t centre = p * plane + (size_t)(y % ring) * ring_stride;
        floatv d = GLOAD(c_delta + centre + x0);
        floatv res = GLOAD(c_resid + centre + x0);
        floatv cf = GLOAD(c_conf + centre + x0);
#if SHIFT
        const intv failed = res > switch_noise;
        const floatv half_conf = 0.5f * cf;
        for (int o = 0; o < 4; ++o) {
            const int dy = o < 2 ? 0 : (o == 2 ? -WR : WR);
            const int dx = o < 2 ? (o == 0 ? -WR : WR) : 0;
            int yy = y + dy;
            yy = yy < 0 ? 0 : (yy > height - 1 ? height - 1 : yy);
            const size_t row = p * plane + (size_t)(yy % ring) * ring_stride;
            const floatv ro = load_shifted(c_resid + row, x0, dx, width);
            const floatv co = load_shifted(c_conf + row, x0, dx, width);
            const intv better = failed & (ro * switch_factor < res) & (co >= half_conf);
            if (OR_LANES(better)) {
                const floatv dd = load_shifted(c_delta + row, x0, dx, width);
                d = SEL(better, dd, d);
                res = SEL(better, ro, res);
                cf = SEL(better, co, cf);
            }
        }
#endif
#if FUSE
        const float kind = depth_map[4 * p], c0 = depth_map[4 * p + 1];
        const float c1 = depth_map[4 * p + 2], c2 = depth_map[4 * p + 3];
        const floatv u = d * SEL(d < 0.0f, -d, d);
        floatv dep;
        if (kind == 0.0f) {
            dep = c0 + c1 * u;
        } else {
            const floatv t = 1.0f + c1 * u;
            const floatv x = c1 * u / (1.0f + sqrt(t));
            dep = 1.0f / (c0 - c2 * x);
            const intv ok = (t >= 0.0f) & (dep > 0.0f) & (dep < INFINITY);
            dep = SEL(ok, dep, (floatv)NAN);
        }
        const intv finite = dep == dep;
        const floatv vote = SEL(finite, SEL(cf > 0.0f, SEL(cf < 0.999f, cf, (floatv)0.999f),
                                            (floatv)0.0f), (floatv)0.0f);
        const floatv rel = SEL(finite, (dep - lo_hi) - lo_lo, (floatv)0.0f);
        floatv bin = rel * inv_width;
        bin = SEL(bin > 0.0f, SEL(bin < (float)(bins - 1), bin, (floatv)(bins - 1)),
                  (floatv)0.0f);
        dv[p] = rel;
        vv[p] = vote;
        wv[p] = vote / (1.0f - vote);
        iv[p] = TO_INT(bin);
#endif
#if KEEP
        const size_t at = p * image + (size_t)y * width;
        store_row(p_delta + at, x0, width, d);
        store_row(p_resid + at, x0, width, res);
#if FUSE
        store_row(p_conf + at, x0, width, SEL(finite, cf, (floatv)0.0f));
        store_row(p_depth + at, x0, width, dep);
#else
        store_row(p_conf + at, x0, width, cf);
#endif
#endif
    }
#if FUSE
    floatv best_s = -1.0f;
    intv peak = 0;
    for (int p = 0; p < NP; ++p) {
        for (int step = -1; step <= 1; ++step) {
            const intv b = iv[p] + step;
            floatv s = 0.0f;
            for (int q = 0; q < NP; ++q) {
                const intv gap = iv[q] - b;
                s += SEL((gap <= 1) & (gap >= -1), vv[q], (floatv)0.0f);
            }
            const intv take = (b >= 0) & (b < bins)
                              & ((s > best_s) | ((s == best_s) & (b < peak)));
            best_s = SEL(take, s, best_s);
            peak = SEL(take, b, peak);
        }
    }
    floatv sw = 0.0f, swd = 0.0f, sv_in = 0.0f, sv = 0.0f;
    for (int q = 0; q < NP; ++q) {
        const intv gap = iv[q] - peak;
        const intv in_peak = (gap <= 1) & (gap >= -1);
        sw += SEL(in_peak, wv[q], (floatv)0.0f);
        swd += SEL(in_peak, wv[q] * dv[q], (floatv)0.0f);
        sv_in += SEL(in_peak, vv[q], (floatv)0.0f);
        sv += vv[q];
    }
    floatv c = (sv_in / sv) * (sw / (1.0f + sw));
    c = SEL(c == c, c, (floatv)0.0f);
    const intv valid = c >= min_conf;
    const floatv fused = (swd / sw + lo_lo) + lo_hi;
    store_row(depth + (size_t)y * width, x0, width, SEL(valid, fused, (floatv)NAN));
    store_row(conf + (size_t)y * width, x0, width,
              SEL(valid, SEL(c < 1.0f, c, (floatv)1.0f), (floatv)0.0f));
#endif
}

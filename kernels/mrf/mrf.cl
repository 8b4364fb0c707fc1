// The MRF optimisers of kernels/mrf/reference.py: one red-black half-sweep per launch.
//
// Every energy is an int (see kernels/mrf/reference.py: data in quanta, pairwise table times an
// edge weight in 1/256), so ICM's argmin (ties to the smallest label) and the integer heat-bath
// draw of simulated annealing make exactly the reference's decisions. Each updated pixel also
// counts itself in `changed` if its label moved, and writes its local energy change to `delta`
// (0 for the other colour); `row_sums` adds `delta` to a 64-bit sum per row.

#define CACHE_LEVELS 128

inline uint mix32(uint v) {
    // lowbias32 (C. Wellons)
    v ^= v >> 16;
    v *= 0x7FEB352Du;
    v ^= v >> 15;
    v *= 0x846CA68Bu;
    v ^= v >> 16;
    return v;
}

inline int local_energy(__global const int* data, __global const int* pairwise, int levels,
                        size_t base, int lab, const int n[4], const int wt[4]) {
    return data[base + lab] + pairwise[n[0] * levels + lab] * wt[0]
         + pairwise[n[1] * levels + lab] * wt[1] + pairwise[n[2] * levels + lab] * wt[2]
         + pairwise[n[3] * levels + lab] * wt[3];
}

__kernel void half_sweep(__global const int* data,      // (h, w, levels)
                         __global const int* pairwise,  // (levels, levels)
                         __global const int* wx,        // (h, w - 1)
                         __global const int* wy,        // (h - 1, w)
                         __global int* labels,          // (h, w)
                         __global const int* table,     // Gibbs weights by energy bucket
                         const int table_len, const int h, const int w, const int levels,
                         const int colour, const int oy, const int ox, const int bucket,
                         const uint seed, const uint counter, const int gibbs,
                         __global int* changed, __global int* delta) {
    const int x = get_global_id(0);
    const int y = get_global_id(1);
    if (x >= w || y >= h) return;
    if (((y + oy + x + ox) & 1) != colour) { delta[y * w + x] = 0; return; }
    const int old = labels[y * w + x];
    int n[4] = {old, old, old, old};  // left, right, up, down; missing: itself, weight 0
    int wt[4] = {0, 0, 0, 0};
    if (x > 0) { n[0] = labels[y * w + x - 1]; wt[0] = wx[y * (w - 1) + x - 1]; }
    if (x < w - 1) { n[1] = labels[y * w + x + 1]; wt[1] = wx[y * (w - 1) + x]; }
    if (y > 0) { n[2] = labels[(y - 1) * w + x]; wt[2] = wy[(y - 1) * w + x]; }
    if (y < h - 1) { n[3] = labels[(y + 1) * w + x]; wt[3] = wy[y * w + x]; }
    const size_t base = ((size_t)y * w + x) * levels;
    // The heat bath reads every label's energy three times (minimum, total, draw): up to
    // CACHE_LEVELS labels they are computed once and kept, as energies, then as weights.
    int cache[CACHE_LEVELS];
    const int cached = gibbs && levels <= CACHE_LEVELS;
    int best = 0, best_e = INT_MAX;
    for (int lab = 0; lab < levels; ++lab) {
        const int e = local_energy(data, pairwise, levels, base, lab, n, wt);
        if (cached) cache[lab] = e;
        if (e < best_e) { best = lab; best_e = e; }
    }
    const int old_e = cached ? cache[old] : local_energy(data, pairwise, levels, base, old, n, wt);
    int chosen = best;
    int chosen_e = best_e;
    if (gibbs) {
        int total = 0;
        for (int lab = 0; lab < levels; ++lab) {
            const int e = cached ? cache[lab] : local_energy(data, pairwise, levels, base, lab, n, wt);
            const int weight = table[min((e - best_e) / bucket, table_len - 1)];
            if (cached) cache[lab] = weight;
            total += weight;
        }
        uint r = mix32(seed ^ 0x9E3779B9u);
        r = mix32(r ^ counter);
        r = mix32(r ^ (uint)(y + oy));
        r = mix32(r ^ (uint)(x + ox));
        const int target = (int)(((r >> 16) * (uint)total) >> 16);
        int acc = 0;
        for (int lab = 0; lab < levels; ++lab) {
            acc += cached ? cache[lab]
                          : table[min((local_energy(data, pairwise, levels, base, lab, n, wt)
                                       - best_e) / bucket, table_len - 1)];
            if (acc > target) { chosen = lab; break; }
        }
        chosen_e = local_energy(data, pairwise, levels, base, chosen, n, wt);
    }
    if (chosen != old) atomic_inc(changed);
    delta[y * w + x] = chosen_e - old_e;
    labels[y * w + x] = chosen;
}

__kernel void row_sums(__global const int* delta, const int w, __global long* out) {
    const int y = get_global_id(0);
    long s = 0;
    for (int x = 0; x < w; ++x) s += delta[y * w + x];
    out[y] += s;
}

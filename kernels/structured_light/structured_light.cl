// Per-profile Gaussian PSF fit of projected stripes (seed 002 §4.3-4.4): the algorithm of
// kernels/structured_light/reference.py:fit_profiles, one work-item per (row, stripe), in float.
//
// Compile-time constants: NK (neighbour stripes on each side), TAIL (|t| beyond which an edge
// is a step). Unknowns theta = (base, amplitude, shift, sigma_left, sigma_right).

#define NP 5
#define INV_SQRT_2PI 0.3989422804014327f
#define LAMBDA_START 1e-3f
#define LAMBDA_MAX 1e6f

// Phi(-|t|) from exp(-t^2/2) (Abramowitz & Stegun 7.1.26 for erfc(|t|/sqrt 2), |error| < 7e-8)
inline float lower_tail(float a, float g) {
    float z = a * 0.7071067811865476f;
    float tau = 1.0f / (1.0f + 0.3275911f * z);
    float poly = tau * (0.254829592f + tau * (-0.284496736f + tau * (1.421413741f
                 + tau * (-1.453152027f + tau * 1.061405429f))));
    return 0.5f * poly * g;
}

// Per pixel boundary u (relative to the nominal centre): sums over the edges of stripes k_lo..k_hi
// of sign * H(t) per side, sign * Phi(t), sign * phi(t) per side, t = (u - edge) / sigma_side.
// Stripes outside that range lie more than TAIL spreads from every boundary of the profile: their
// edges are steps, constant over the profile, and drop out of every difference below.
inline void boundary_sums(float u, float shift, float sl, float sr, float period, float half_width,
                          int k_lo, int k_hi,
                          float *hl, float *hr, float *cdf, float *pl, float *pr) {
    float a_hl = 0.0f, a_hr = 0.0f, a_cdf = 0.0f, a_pl = 0.0f, a_pr = 0.0f;
    for (int e = 0; e < 2 * (k_hi - k_lo + 1); ++e) {
        int k = k_lo + e / 2;
        float sign = e % 2 == 0 ? 1.0f : -1.0f;
        float nominal = k * period - sign * half_width;
        int right = nominal > 0.0f;
        float s = right ? sr : sl;
        float t = (u - (nominal + shift)) / s;
        float a = fabs(t);
        float h = 0.0f, cdf = t > 0.0f ? 1.0f : (t < 0.0f ? 0.0f : 0.5f), pdf = 0.0f;
        if (a < TAIL) {
            float g = exp(-0.5f * t * t);
            float q = lower_tail(a, g);
            pdf = INV_SQRT_2PI * g;
            h = pdf - a * q;
            cdf = t > 0.0f ? 1.0f - q : q;
        }
        if (right) { a_hr += sign * h; a_pr += sign * pdf; }
        else { a_hl += sign * h; a_pl += sign * pdf; }
        a_cdf += sign * cdf;
    }
    *hl = a_hl; *hr = a_hr; *cdf = a_cdf; *pl = a_pl; *pr = a_pr;
}

// Sum over edges of sign * clamp(u_hi - edge, 0, 1): the sharp pattern's share of a pixel (a
// stripe wholly left of the pixel adds +1 - 1, one wholly right of it 0).
inline float overlap(float u_hi, float shift, float period, float half_width, int k_lo, int k_hi) {
    float acc = 0.0f;
    for (int e = 0; e < 2 * (k_hi - k_lo + 1); ++e) {
        int k = k_lo + e / 2;
        float sign = e % 2 == 0 ? 1.0f : -1.0f;
        float edge = k * period - sign * half_width + shift;
        acc += sign * clamp(u_hi - edge, 0.0f, 1.0f);
    }
    return acc;
}

// Misfit, normal matrix (packed upper triangle, 15) and gradient of theta over a profile.
inline float normal_equations(__global const float *row, int start, int count, float frac,
                              const float *th, const int *free_, float period, float half_width,
                              float *ata, float *atr) {
    for (int i = 0; i < 15; ++i) ata[i] = 0.0f;
    for (int i = 0; i < NP; ++i) atr[i] = 0.0f;
    float cost = 0.0f;
    // the stripes with an edge within TAIL spreads of the profile's boundaries
    float reach = TAIL * fmax(th[3], th[4]);
    int k_lo = max((int)ceil((-frac - 0.5f - reach - th[2] - half_width) / period), -NK);
    int k_hi = min((int)floor((count - frac - 0.5f + reach - th[2] + half_width) / period), NK);
    float hl0, hr0, cdf0, pl0, pr0;
    boundary_sums(-frac - 0.5f, th[2], th[3], th[4], period, half_width, k_lo, k_hi,
                  &hl0, &hr0, &cdf0, &pl0, &pr0);
    for (int i = 0; i < count; ++i) {
        float u_hi = (float)i - frac + 0.5f;
        float hl1, hr1, cdf1, pl1, pr1;
        boundary_sums(u_hi, th[2], th[3], th[4], period, half_width, k_lo, k_hi,
                      &hl1, &hr1, &cdf1, &pl1, &pr1);
        float v = row[start + i];
        if (!isnan(v)) {
            float s = overlap(u_hi, th[2], period, half_width, k_lo, k_hi) + th[3] * (hl1 - hl0)
                      + th[4] * (hr1 - hr0);
            float r = th[0] + th[1] * s - v;
            float j[NP] = {1.0f, s, -th[1] * (cdf1 - cdf0), th[1] * (pl1 - pl0),
                           th[1] * (pr1 - pr0)};
            for (int p = 0; p < NP; ++p) if (!free_[p]) j[p] = 0.0f;
            int idx = 0;
            #pragma unroll
            for (int p = 0; p < NP; ++p) {
                atr[p] += j[p] * r;
                #pragma unroll
                for (int q = p; q < NP; ++q) ata[idx++] += j[p] * j[q];
            }
            cost += r * r;
        }
        hl0 = hl1; hr0 = hr1; cdf0 = cdf1; pl0 = pl1; pr0 = pr1;
    }
    return cost;
}

inline int packed(int p, int q) {  // index of (p, q), p <= q, in the packed upper triangle
    return p * NP - p * (p - 1) / 2 + (q - p);
}

// Cholesky solve of the symmetric m (packed) against b; returns 0 where a pivot is not positive.
inline int cholesky_solve(const float *m, const float *b, float *x) {
    float low[NP][NP];
    int ok = 1;
    for (int c = 0; c < NP; ++c) {
        float d = m[packed(c, c)];
        for (int k = 0; k < c; ++k) d -= low[c][k] * low[c][k];
        if (!(d > 0.0f)) { ok = 0; d = 1.0f; }
        low[c][c] = sqrt(d);
        for (int r = c + 1; r < NP; ++r) {
            float s = m[packed(c, r)];
            for (int k = 0; k < c; ++k) s -= low[r][k] * low[c][k];
            low[r][c] = s / low[c][c];
        }
    }
    float y[NP];
    for (int r = 0; r < NP; ++r) {
        float s = b[r];
        for (int k = 0; k < r; ++k) s -= low[r][k] * y[k];
        y[r] = s / low[r][r];
    }
    for (int r = NP - 1; r >= 0; --r) {
        float s = y[r];
        for (int k = r + 1; k < NP; ++k) s -= low[k][r] * x[k];
        x[r] = s / low[r][r];
    }
    return ok;
}

// out: planes of rows * n floats: sigma_l, sigma_r, se_l, se_r, conf_l, conf_r, shift,
// amplitude, base, residual; iterations: rows * n ints.
__kernel void fit_stripes(__global const float *image, const int rows, const int width,
                          __global const int *starts, __global const int *counts,
                          __global const float *fracs, const int n,
                          const float period, const float half_width, const float sigma_lo,
                          const float sigma_hi, const float min_contrast, const int max_iter,
                          const float tolerance, const float sigma_scale,
                          const int fixed_levels, const float level_b, const float level_c,
                          __global float *out, __global int *iterations) {
    const int j = get_global_id(0);
    const int y = get_global_id(1);
    if (j >= n || y >= rows) return;
    const int start = starts[j], count = counts[j];
    const float frac = fracs[j];
    __global const float *row = image + (size_t)y * width;
    const size_t plane = (size_t)rows * n, at = (size_t)y * n + j;
    const float quarter = 0.25f * period;

    // location (§4.3): absolute peak, half_width-level edges and their slopes
    int imax = -1, valid = 0;
    float vmax = -INFINITY, vmin = INFINITY;
    for (int i = 0; i < count; ++i) {
        float v = row[start + i];
        if (isnan(v)) continue;
        ++valid;
        if (v > vmax) { vmax = v; imax = i; }
        vmin = fmin(vmin, v);
    }
    float level = 0.5f * (vmax + vmin);
    float edge[2] = {NAN, NAN}, slope[2] = {NAN, NAN};
    for (int side = 0; side < 2 && imax >= 0; ++side) {
        int step = side == 0 ? -1 : 1, prev = imax;
        for (int i = imax + step; i >= 0 && i < count; i += step) {
            float v = row[start + i];
            if (isnan(v)) continue;
            if (v < level) {
                float vp = row[start + prev], op = prev - frac, oi = i - frac;
                edge[side] = oi + (level - v) / (vp - v) * (op - oi);
                slope[side] = (vp - v) / fabs(op - oi);
                break;
            }
            prev = i;
        }
    }
    float centre;
    if (!isnan(edge[0]) && !isnan(edge[1])) centre = 0.5f * (edge[0] + edge[1]);
    else if (!isnan(edge[0])) centre = edge[0] + half_width;
    else if (!isnan(edge[1])) centre = edge[1] - half_width;
    else {
        float delta = 0.0f;
        if (imax > 0 && imax < count - 1) {
            float a = row[start + imax - 1], c = row[start + imax + 1];
            float den = a - 2.0f * vmax + c;
            if (!isnan(a) && !isnan(c) && den < 0.0f)
                delta = clamp(0.5f * (a - c) / den, -0.5f, 0.5f);
        }
        centre = imax - frac + delta;
    }
    float amplitude = vmax - vmin;
    float contrast = amplitude / (fabs(vmax) + fabs(vmin));
    float spread[2];
    for (int side = 0; side < 2; ++side)
        spread[side] = slope[side] > 0.0f ? amplitude / (2.5066282746310002f * slope[side]) : NAN;
    float sl0 = !isnan(spread[0]) ? spread[0] : (!isnan(spread[1]) ? spread[1] : period / 8.0f);
    float sr0 = !isnan(spread[1]) ? spread[1] : (!isnan(spread[0]) ? spread[0] : period / 8.0f);
    float th[NP] = {vmin, amplitude, clamp(centre, -quarter, quarter),
                    clamp(sl0, sigma_lo, sigma_hi), clamp(sr0, sigma_lo, sigma_hi)};
    int fitted = valid >= 6 && amplitude > 0.0f && contrast >= min_contrast;
    for (int p = 0; p < NP; ++p) fitted = fitted && isfinite(th[p]);
    if (!fitted) {
        for (int f = 0; f < 10; ++f) out[f * plane + at] = f == 4 || f == 5 ? 0.0f : NAN;
        iterations[at] = 0;
        return;
    }
    int free_[NP] = {1, 1, 1, 1, 1};
    if (fixed_levels) { th[0] = level_b; th[1] = level_c; free_[0] = free_[1] = 0; }
    const float lower[NP] = {-INFINITY, 1e-6f, -quarter, sigma_lo, sigma_lo};
    const float upper[NP] = {INFINITY, INFINITY, quarter, sigma_hi, sigma_hi};

    // Levenberg-Marquardt (§4.4)
    float ata[15], atr[NP], ata_t[15], atr_t[NP];
    float cost = normal_equations(row, start, count, frac, th, free_, period, half_width, ata, atr);
    float lambda = LAMBDA_START;
    int it = 0;
    for (; it < max_iter; ++it) {
        float damped[15], neg_g[NP], step[NP], trial[NP];
        for (int i = 0; i < 15; ++i) damped[i] = ata[i];
        for (int p = 0; p < NP; ++p) {
            if (!free_[p]) damped[packed(p, p)] += 1.0f;
            float diag = damped[packed(p, p)];
            damped[packed(p, p)] += lambda * fmax(diag, 1e-12f);
            neg_g[p] = -atr[p];
        }
        int solved = cholesky_solve(damped, neg_g, step);
        float moved = 0.0f;
        for (int p = 0; p < NP; ++p) {
            trial[p] = clamp(th[p] + (solved ? step[p] : 0.0f), lower[p], upper[p]);
            if (p >= 2) moved = fmax(moved, fabs(trial[p] - th[p]));
        }
        float cost_t = normal_equations(row, start, count, frac, trial, free_, period, half_width,
                                        ata_t, atr_t);
        if (solved && cost_t < cost) {
            for (int p = 0; p < NP; ++p) { th[p] = trial[p]; atr[p] = atr_t[p]; }
            for (int i = 0; i < 15; ++i) ata[i] = ata_t[i];
            cost = cost_t;
            lambda = fmax(lambda * 0.1f, 1e-9f);
            if (moved < tolerance) { ++it; break; }
        } else {
            lambda *= 10.0f;
            if (lambda > LAMBDA_MAX) { ++it; break; }
        }
    }

    // standard errors of the two spreads from (J^T J)^-1, and the confidences
    float m[15];
    for (int i = 0; i < 15; ++i) m[i] = ata[i];
    for (int p = 0; p < NP; ++p) if (!free_[p]) m[packed(p, p)] += 1.0f;
    int dof = valid - (fixed_levels ? 3 : 5);
    if (dof < 1) dof = 1;
    float se[2], conf[2];
    int usable = isfinite(th[0]) && isfinite(th[1]) && isfinite(th[2]) && isfinite(th[3])
                 && isfinite(th[4]) && th[1] > 2e-6f;
    for (int side = 0; side < 2; ++side) {
        float unit[NP] = {0.0f, 0.0f, 0.0f, 0.0f, 0.0f}, col[NP];
        unit[3 + side] = 1.0f;
        int ok = cholesky_solve(m, unit, col);
        float var = col[3 + side];
        se[side] = ok && var > 0.0f ? sqrt(cost / dof * var) : INFINITY;
        float ratio = se[side] / sigma_scale;
        conf[side] = usable && th[3 + side] < sigma_hi * (1.0f - 1e-3f) && isfinite(se[side])
                     ? 1.0f / (1.0f + ratio * ratio) : 0.0f;
    }
    out[0 * plane + at] = th[3];
    out[1 * plane + at] = th[4];
    out[2 * plane + at] = se[0];
    out[3 * plane + at] = se[1];
    out[4 * plane + at] = conf[0];
    out[5 * plane + at] = conf[1];
    out[6 * plane + at] = th[2];
    out[7 * plane + at] = th[1];
    out[8 * plane + at] = th[0];
    out[9 * plane + at] = sqrt(cost / (float)valid);
    iterations[at] = it;
}

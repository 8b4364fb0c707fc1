// Per-pixel stages of the single-image defocus map (kernels/defocus_map/reference.py).
//
// Images are row-major float planes of H x W. Edges are half-sample symmetric: index i maps
// into [0, n) as scipy.ndimage's mode="reflect" does (period 2n, mirrored), so these kernels
// read the same pixels as the NumPy reference for any filter radius and image size.

inline int reflect(int i, int n) {
    int period = 2 * n;
    i = i % period;
    if (i < 0) i += period;
    return i < n ? i : period - 1 - i;
}

// Row pass of the separable derivative of Gaussian: out_g = I (*)_x g, out_d = I (*)_x d,
// with (t (*) f)(x) = sum_k t[k] f(x - (k - r)).
__kernel void gradient_rows(__global const float *img, __constant float *g,
                            __constant float *d, const int r, const int h, const int w,
                            __global float *out_g, __global float *out_d) {
    const int x = get_global_id(0), y = get_global_id(1);
    if (x >= w || y >= h) return;
    const __global float *row = img + (size_t)y * w;
    float sg = 0.0f, sd = 0.0f;
    for (int k = 0; k <= 2 * r; ++k) {
        const float v = row[reflect(x - (k - r), w)];
        sg += g[k] * v;
        sd += d[k] * v;
    }
    out_g[(size_t)y * w + x] = sg;
    out_d[(size_t)y * w + x] = sd;
}

// Column pass: gx = (I (*)_x d) (*)_y g, gy = (I (*)_x g) (*)_y d, and the noise-corrected
// magnitude sqrt(max(gx^2 + gy^2 - nu, 0)) into plane `level` of mag.
__kernel void gradient_cols(__global const float *rg, __global const float *rd,
                            __constant float *g, __constant float *d, const int r,
                            const int h, const int w, const float nu,
                            __global float *gx, __global float *gy, __global float *mag,
                            const int level) {
    const int x = get_global_id(0), y = get_global_id(1);
    if (x >= w || y >= h) return;
    float sx = 0.0f, sy = 0.0f;
    for (int k = 0; k <= 2 * r; ++k) {
        const size_t i = (size_t)reflect(y - (k - r), h) * w + x;
        sx += g[k] * rd[i];
        sy += d[k] * rg[i];
    }
    const size_t o = (size_t)y * w + x;
    gx[o] = sx;
    gy[o] = sy;
    mag[(size_t)level * h * w + o] = sqrt(fmax(sx * sx + sy * sy - nu, 0.0f));
}

// Peak of a Gaussian profile through three samples (reference.log_parabola_peak).
inline float log_parabola_peak(float before, float centre, float after) {
    const float tiny = 1e-12f;
    const float lo = log(fmax(before, tiny)), l0 = log(fmax(centre, tiny)),
                hi = log(fmax(after, tiny));
    const float a = 0.5f * (hi + lo - 2.0f * l0), b = 0.5f * (hi - lo);
    if (a < 0.0f && fabs(b) <= -2.0f * a) return exp(l0 - b * b / (4.0f * a));
    return fmax(fmax(before, centre), after);
}

inline float bilinear(__global const float *a, float y, float x, int h, int w) {
    const float y0 = floor(y), x0 = floor(x);
    const float fy = y - y0, fx = x - x0;
    const int iy0 = reflect((int)y0, h), iy1 = reflect((int)y0 + 1, h);
    const int ix0 = reflect((int)x0, w), ix1 = reflect((int)x0 + 1, w);
    const float top = (1.0f - fx) * a[(size_t)iy0 * w + ix0] + fx * a[(size_t)iy0 * w + ix1];
    const float bottom = (1.0f - fx) * a[(size_t)iy1 * w + ix0] + fx * a[(size_t)iy1 * w + ix1];
    return (1.0f - fy) * top + fy * bottom;
}

// sigma^2 = s0^2 / u - sd^2 clipped to [0, max_blur^2]; u <= 0: max_blur (Eq. 10 and the
// thin-line form, u = R^2 - 1 or R - 1).
inline float blur_from_u(float u, float s0, float sd, float max_blur) {
    if (!(u > 0.0f)) return max_blur;
    const float s2 = s0 * s0 / u - sd * sd;
    return sqrt(clamp(s2, 0.0f, max_blur * max_blur));
}

// Stage 1 per pixel (reference.edge_fields): peaks of each scale's magnitude along the
// axis nearer the gradient, the ratio R_k, the thin-line test, sigma_k and its error.
// mag holds K + 1 planes (scale 0 is sigma_d); s0, noise hold the re-blur spreads and the
// peak noise per scale (noise[0] for sigma_d).
__kernel void edge_blur(__global const float *gx, __global const float *gy,
                        __global const float *mag, __constant float *s0,
                        __constant float *noise, const int nk, const int h, const int w,
                        const float sd, const float max_blur, const int auto_model,
                        const float line_threshold, const float line_min_blur,
                        const float reach,
                        __global float *sigma, __global float *error,
                        __global uchar *line_out) {
    const int x = get_global_id(0), y = get_global_id(1);
    if (x >= w || y >= h) return;
    const size_t plane = (size_t)h * w, o = (size_t)y * w + x;
    const float ax = gx[o], ay = gy[o];
    const int along_x = fabs(ax) >= fabs(ay);
    const size_t ib = along_x ? (size_t)y * w + reflect(x - 1, w)
                              : (size_t)reflect(y - 1, h) * w + x;
    const size_t ia = along_x ? (size_t)y * w + reflect(x + 1, w)
                              : (size_t)reflect(y + 1, h) * w + x;
    const float tiny_peak = 1e-6f;  // sqrt(TINY)
    const float p0 = log_parabola_peak(mag[ib], mag[o], mag[ia]);
    int is_line = 0;
    if (auto_model) {
        const float pk = log_parabola_peak(mag[plane + ib], mag[plane + o], mag[plane + ia]);
        const float ratio = (p0 > tiny_peak && pk > tiny_peak) ? p0 / pk : 0.0f;
        const float line_t = hypot(blur_from_u(ratio - 1.0f, s0[0], sd, max_blur), sd);
        const float dist = fmin(2.0f * line_t, reach);
        const float m = hypot(ax, ay);
        float polarity = 0.0f;
        if (m > 0.0f) {
            const float nx = ax / m, ny = ay / m;
            float lowest = INFINITY;
            for (int side = -1; side <= 1; side += 2) {
                const float py = (float)y + side * dist * ny, px = (float)x + side * dist * nx;
                const float dn = bilinear(gx, py, px, h, w) * nx + bilinear(gy, py, px, h, w) * ny;
                lowest = fmin(lowest, dn);
            }
            polarity = lowest / m;
        }
        // a line also needs a step reading of line_min_blur (reference.edge_fields)
        const float step = blur_from_u(ratio * ratio - 1.0f, s0[0], sd, max_blur);
        is_line = polarity < -line_threshold && step >= line_min_blur;
    }
    line_out[o] = (uchar)is_line;
    for (int k = 0; k < nk; ++k) {
        const __global float *mk = mag + (size_t)(k + 1) * plane;
        const float pk = log_parabola_peak(mk[ib], mk[o], mk[ia]);
        const int valid = p0 > tiny_peak && pk > tiny_peak;
        const float ratio = valid ? p0 / pk : 0.0f;
        const float u = is_line ? ratio - 1.0f : ratio * ratio - 1.0f;
        const float s = valid ? blur_from_u(u, s0[k], sd, max_blur) : max_blur;
        const float st2 = s * s + sd * sd;
        const float r0 = noise[0] / fmax(p0, 1e-12f), rk = noise[k + 1] / fmax(pk, 1e-12f);
        const float gain = (is_line ? 0.5f : 1.0f) * (1.0f + st2 / (s0[k] * s0[k]));
        sigma[k * plane + o] = s;
        error[k * plane + o] = valid ? fmin(sqrt(st2) * gain * sqrt(r0 * r0 + rk * rk), 3e38f)
                                     : 3e38f;
    }
}

// Box sums over 2r+1 along x of nc planes.
__kernel void box_rows(__global const float *src, const int nc, const int r, const int h,
                       const int w, __global float *dst) {
    const int x = get_global_id(0), y = get_global_id(1), c = get_global_id(2);
    if (x >= w || y >= h || c >= nc) return;
    const __global float *row = src + (size_t)c * h * w + (size_t)y * w;
    float s = 0.0f;
    for (int k = -r; k <= r; ++k) s += row[reflect(x + k, w)];
    dst[(size_t)c * h * w + (size_t)y * w + x] = s;
}

// Box sums over 2r+1 along y of nc planes.
__kernel void box_cols(__global const float *src, const int nc, const int r, const int h,
                       const int w, __global float *dst) {
    const int x = get_global_id(0), y = get_global_id(1), c = get_global_id(2);
    if (x >= w || y >= h || c >= nc) return;
    const __global float *plane = src + (size_t)c * h * w;
    float s = 0.0f;
    for (int k = -r; k <= r; ++k) s += plane[(size_t)reflect(y + k, h) * w + x];
    dst[(size_t)c * h * w + (size_t)y * w + x] = s;
}

// The five weighted planes of the guided filter: w, w I, w p, w I^2, w I p.
__kernel void guided_inputs(__global const float *guide, __global const float *values,
                            __global const float *weights, const int h, const int w,
                            __global float *out) {
    const int x = get_global_id(0), y = get_global_id(1);
    if (x >= w || y >= h) return;
    const size_t plane = (size_t)h * w, o = (size_t)y * w + x;
    const float wt = weights[o] > 0.0f ? weights[o] : 0.0f;
    const float i = guide[o], p = wt > 0.0f ? values[o] : 0.0f;
    out[o] = wt;
    out[plane + o] = wt * i;
    out[2 * plane + o] = wt * p;
    out[3 * plane + o] = wt * i * i;
    out[4 * plane + o] = wt * i * p;
}

// Window models (reference.guided_filter): n, n a, n b from the five box sums.
__kernel void guided_models(__global const float *sums, const int h, const int w,
                            const float epsilon, __global float *out) {
    const int x = get_global_id(0), y = get_global_id(1);
    if (x >= w || y >= h) return;
    const size_t plane = (size_t)h * w, o = (size_t)y * w + x;
    const float n = sums[o];
    float a = 0.0f, b = 0.0f, nn = 0.0f;
    if (n > 1e-12f) {
        const float inv = 1.0f / n;
        const float mu = sums[plane + o] * inv, mp = sums[2 * plane + o] * inv;
        const float var = fmax(sums[3 * plane + o] * inv - mu * mu, 0.0f);
        a = (sums[4 * plane + o] * inv - mu * mp) / (var + epsilon);
        b = mp - a * mu;
        nn = n;
    }
    out[o] = nn;
    out[plane + o] = nn * a;
    out[2 * plane + o] = nn * b;
}

// q = (S(n a) I + S(n b)) / S(n); NaN where no window holds a weighted value.
__kernel void guided_output(__global const float *sums, __global const float *guide,
                            const int h, const int w, __global float *q) {
    const int x = get_global_id(0), y = get_global_id(1);
    if (x >= w || y >= h) return;
    const size_t plane = (size_t)h * w, o = (size_t)y * w + x;
    const float total = sums[o];
    q[o] = total > 1e-12f ? (sums[plane + o] * guide[o] + sums[2 * plane + o]) / total : NAN;
}

/*
 * Plain C reference of the whole-vehicle kernel's RK4 chamber step, for the benchmark
 * benchmarks/bench_vehicle_kernel.py (built there with `cc -O2 -shared`, called via ctypes).
 *
 * The same computation as airbrake_diag/model/vehicle_kernel.py for the topology "one treadle
 * valve, n chambers on its primary delivery": per RK4 stage the treadle valve's force balances
 * (4.15)/(4.17) at the mean delivery pressure, the lift bound, the isentropic nozzle flow (4.66)
 * into and out of each chamber plus its leak (with several chambers: the bare seat into a
 * massless delivery junction solved by Illinois regula falsi, one hose to each chamber), the
 * conservative (mass) form of (4.65) with the
 * pressure recovered from the scaled mass by (4.52)/(4.55)/(4.58) (closed form or safeguarded
 * Newton), stage clamps, thermal references fixed over a step, and the x_pe update of (4.17)
 * after the step. Plain loops, no SIMD intrinsics: what a C programmer would write first.
 *
 * Parameters arrive as the Python kernel's vectors; the slot numbers of the values used are
 * passed in `ix` (order: see IX_* below) and the chamber-table columns in `vc`, so this file
 * hard-codes no layout.
 */
#include <math.h>
#include <stdlib.h>

enum { IX_APV, IX_APV1, IX_APP, IX_KSS, IX_F1, IX_K2, IX_L1, IX_L2, IX_XPT, IX_RPV, IX_RPP,
       IX_LIN, IX_LEX, IX_CD, IX_GAMMA, IX_R, IX_TO, IX_TATM, IX_PATM, IX_LINE, IX_CRIT,
       IX_CHOKED, N_IX };
enum { VC_AB, VC_KB, VC_FKBI, VC_VO1, VC_XBMAX, VC_LEAK, VC_SCALE, VC_PT, VC_PC, VC_MUT,
       VC_MUC, N_VC };

typedef struct { double v[N_IX]; } prm_t;

static double nozzle(double p_b, double p_o, double t_o, double area, const prm_t *q) {
    if (area <= 0.0 || p_b == p_o) return 0.0;
    double g = q->v[IX_GAMMA], r = q->v[IX_R];
    double ratio = p_b / p_o;
    double sign = p_o > p_b ? 1.0 : -1.0;
    double psi;
    if (ratio <= q->v[IX_CRIT]) {
        psi = q->v[IX_CHOKED] / (r * t_o);
    } else {
        double r1 = pow(ratio, 1.0 / g);
        psi = 2.0 * g / (g - 1.0) / (r * t_o) * fabs(r1 * r1 - ratio * r1);
    }
    return sign * area * q->v[IX_CD] * p_o * sqrt(psi);
}

static double bounded(double x, double xmax) {
    if (x <= 0.0) return 0.0;
    return x > xmax ? xmax : x;
}

static double clampd(double x, double lo, double hi) {
    if (x < lo) return lo;
    return x > hi ? hi : x;
}

static double stroke(double p, const double *c, double p_atm) {
    double x = ((p - p_atm) * c[VC_AB] - c[VC_FKBI]) / c[VC_KB];
    if (x < 0.0) return 0.0;
    return x > c[VC_XBMAX] ? c[VC_XBMAX] : x;
}

static double scaled_mass(double p, const double *c, double p_atm, double g) {
    return pow(p, 1.0 / g) * (c[VC_VO1] + c[VC_AB] * stroke(p, c, p_atm));
}

static double p_from_mu(double m, const double *c, double g) {
    if (m <= 0.0) return 0.0;
    double v_o1 = c[VC_VO1];
    if (m <= c[VC_MUT]) return pow(m / v_o1, g);
    if (m >= c[VC_MUC]) return pow(m / (v_o1 + c[VC_AB] * c[VC_XBMAX]), g);
    double inv_g = 1.0 / g, p_t = c[VC_PT], p_c = c[VC_PC];
    double slope = c[VC_AB] * c[VC_AB] / c[VC_KB];
    double lo = p_t, hi = p_c;
    double p = p_t + (p_c - p_t) * (m - c[VC_MUT]) / (c[VC_MUC] - c[VC_MUT]);
    for (int it = 0; it < 50; it++) {
        double pw = pow(p, inv_g);
        double v = v_o1 + slope * (p - p_t);
        double h = pw * v - m;
        if (h == 0.0) return p;
        if (h > 0.0) hi = p; else lo = p;
        double p_new = p - h / (pw * v * inv_g / p + pw * slope);
        if (fabs(p_new - p) <= 1e-12 * p) return p_new;
        if (p_new <= lo || p_new >= hi) p_new = 0.5 * (lo + hi);
        p = p_new;
    }
    return p;
}

/* (4.15) and (4.17) with the secondary circuit off: unbounded openings x_pv, x_ppe [m]. */
static void treadle(double p_pd, double p_s, double f_p, double x_p, double x_pe_ref,
                    const prm_t *q, double *x_pv, double *x_ppe) {
    const double *v = q->v;
    double p_atm = v[IX_PATM];
    double h = v[IX_KSS] * x_p + f_p + v[IX_F1] - p_pd * (v[IX_APP] - v[IX_APV])
               - p_s * v[IX_APV1] + p_atm * v[IX_APP];
    *x_pv = h / v[IX_K2] - v[IX_XPT];
    double x_pe = x_pe_ref - x_p;
    *x_ppe = (v[IX_KSS] * x_pe - f_p + v[IX_L1] + (p_pd - p_atm) * v[IX_APP]) / v[IX_L2];
}

#define JUNCTION_ATOL_PA 0.5
#define JUNCTION_STEP_PA 20.0

/* net inflow [kg/s] into the treadle's massless delivery junction at pressure pj */
static double junction_net(double pj, int n, const double *p, const double *tab, double hose,
                           double p_s, double a_in, double a_ex, const prm_t *q) {
    double net = nozzle(pj, p_s, q->v[IX_TO], a_in, q)
               + nozzle(pj, q->v[IX_PATM], q->v[IX_TATM], a_ex, q);
    for (int o = 0; o < n; o++)
        net -= nozzle(p[o], pj, q->v[IX_TO], hose * tab[(size_t)o * N_VC + VC_SCALE], q);
    return net;
}

/* root of junction_net: warm start, growing bracket, Illinois regula falsi */
static double junction(int n, const double *p, const double *tab, double hose, double p_s,
                       double a_in, double a_ex, const prm_t *q, double x0) {
    double lo = p[0], hi = p[0];
    for (int o = 0; o < n; o++) { lo = fmin(lo, p[o]); hi = fmax(hi, p[o]); }
    if (a_in > 0.0) { lo = fmin(lo, p_s); hi = fmax(hi, p_s); }
    if (a_ex > 0.0) { lo = fmin(lo, q->v[IX_PATM]); hi = fmax(hi, q->v[IX_PATM]); }
    if (hi - lo <= JUNCTION_ATOL_PA) return 0.5 * (lo + hi);
    double x = fmin(fmax(x0, lo), hi);
    double gx = junction_net(x, n, p, tab, hose, p_s, a_in, a_ex, q);
    if (gx == 0.0) return x;
    double step = JUNCTION_STEP_PA, y, gy;
    for (;;) {
        y = gx > 0.0 ? fmin(x + step, hi) : fmax(x - step, lo);
        gy = junction_net(y, n, p, tab, hose, p_s, a_in, a_ex, q);
        if (gy == 0.0) return y;
        if ((gy > 0.0) != (gx > 0.0)) break;
        if (y == hi || y == lo) return y;
        x = y; gx = gy; step *= 4.0;
    }
    double g_lo, g_hi;
    if (x < y) { lo = x; g_lo = gx; hi = y; g_hi = gy; }
    else { lo = y; g_lo = gy; hi = x; g_hi = gx; }
    int side = 0;
    double z = 0.5 * (lo + hi);
    for (int it = 0; it < 100; it++) {
        if (hi - lo <= JUNCTION_ATOL_PA) break;
        z = (lo * g_hi - hi * g_lo) / (g_hi - g_lo);
        if (!(lo < z && z < hi)) z = 0.5 * (lo + hi);
        double gz = junction_net(z, n, p, tab, hose, p_s, a_in, a_ex, q);
        if (gz == 0.0) return z;
        if (gz > 0.0) { lo = z; g_lo = gz; if (side == 1) g_hi *= 0.5; side = 1; }
        else { hi = z; g_hi = gz; if (side == -1) g_lo *= 0.5; side = -1; }
    }
    return z;
}

/* net flows into the n chambers; *pj: the junction pressure (warm start in, root out) */
static void flows(int n, const double *p, const double *tab, double p_s, double f_p,
                  double x_p, double x_pe, const prm_t *q, double *k, double *pj) {
    double pd = 0.0;
    for (int o = 0; o < n; o++) pd += p[o];
    pd /= n;
    double x_pv, x_ppe;
    treadle(pd, p_s, f_p, x_p, x_pe, q, &x_pv, &x_ppe);
    double lift_in = bounded(x_pv, q->v[IX_LIN]);
    double lift_ex = lift_in > 0.0 ? 0.0 : bounded(x_ppe, q->v[IX_LEX]);
    if (n == 1) {
        /* one output: the bench's lumped seat + line orifice */
        double a = 2.0 * M_PI * q->v[IX_LINE] * tab[VC_SCALE];
        k[0] = nozzle(p[0], p_s, q->v[IX_TO], a * q->v[IX_RPV] * lift_in, q)
             + nozzle(p[0], q->v[IX_PATM], q->v[IX_TATM], a * q->v[IX_RPP] * lift_ex, q);
        *pj = p[0];
    } else {
        /* several: the bare seat into a massless junction, a hose to each chamber */
        double a_in = 2.0 * M_PI * q->v[IX_RPV] * lift_in;
        double a_ex = 2.0 * M_PI * q->v[IX_RPP] * lift_ex;
        double hose = 2.0 * M_PI * q->v[IX_LINE] * q->v[IX_RPV] * q->v[IX_LIN];
        double x = junction(n, p, tab, hose, p_s, a_in, a_ex, q, *pj);
        *pj = x;
        double total = 0.0, a_sum = 0.0;
        for (int o = 0; o < n; o++) {
            double s = tab[(size_t)o * N_VC + VC_SCALE];
            k[o] = nozzle(p[o], x, q->v[IX_TO], hose * s, q);
            total += k[o];
            a_sum += s;
        }
        if (!(lift_in > 0.0) && !(lift_ex > 0.0))
            for (int o = 0; o < n; o++) k[o] -= total * tab[(size_t)o * N_VC + VC_SCALE] / a_sum;
    }
    for (int o = 0; o < n; o++)
        k[o] += nozzle(p[o], q->v[IX_PATM], q->v[IX_TATM], tab[(size_t)o * N_VC + VC_LEAK], q);
}

/*
 * Advance n chambers by n_steps RK4 steps of dt with the inputs held. p[n] pressures [Pa abs]
 * in/out, state[0] the x_pe reference [m], state[1] the junction pressure [Pa abs] (warm start)
 * in/out. kprm: the Python kernel's parameter vector,
 * ix[N_IX]: its slots; vp: the vehicle volume table (n rows of vstride), vc[N_VC]: its columns.
 * Returns 0, or -1 when out of memory.
 */
int rk4_run(int n, double *p, double *state, const double *kprm, const long *ix,
            const double *vp, long vstride, const long *vc, double f_p, double x_p,
            double p_s, double dt, long n_steps) {
    prm_t q;
    for (int i = 0; i < N_IX; i++) q.v[i] = kprm[ix[i]];
    double *tab = malloc(sizeof(double) * (size_t)n * N_VC);
    double *w = malloc(sizeof(double) * (size_t)n * 8);
    if (!tab || !w) { free(tab); free(w); return -1; }
    for (int o = 0; o < n; o++)
        for (int j = 0; j < N_VC; j++) tab[(size_t)o * N_VC + j] = vp[o * vstride + vc[j]];
    double *p0 = w, *mu0 = w + n, *sc = w + 2 * n, *lo = w + 3 * n, *hi = w + 4 * n,
           *k = w + 5 * n, *acc = w + 6 * n, *ps = w + 7 * n;
    double g = q.v[IX_GAMMA], p_atm = q.v[IX_PATM], kexp = (g - 1.0) / g;
    for (long s = 0; s < n_steps; s++) {
        double x_pe = state[0];
        double pd = 0.0;
        for (int o = 0; o < n; o++) pd += p[o];
        pd /= n;
        double x_pv, x_ppe;
        treadle(pd, p_s, f_p, x_p, x_pe, &q, &x_pv, &x_ppe);
        int exh = x_pv <= 0.0 && x_ppe > 0.0;
        double po = exh ? p_atm : p_s, to = exh ? q.v[IX_TATM] : q.v[IX_TO];
        double scale = q.v[IX_R] * to / pow(po, kexp);
        for (int o = 0; o < n; o++) {
            const double *c = tab + (size_t)o * N_VC;
            p0[o] = p[o];
            mu0[o] = scaled_mass(p[o], c, p_atm, g);
            sc[o] = scale;
            lo[o] = fmin(p_atm, p[o]);
            hi[o] = fmax(p_s, p[o]);
            acc[o] = 0.0;
        }
        for (int stage = 0; stage < 4; stage++) {
            double h = stage == 0 ? 0.0 : (stage < 3 ? 0.5 * dt : dt);
            double wt = (stage == 0 || stage == 3) ? 1.0 : 2.0;
            for (int o = 0; o < n; o++)
                ps[o] = stage == 0 ? p0[o]
                        : clampd(p_from_mu(mu0[o] + h * sc[o] * k[o], tab + (size_t)o * N_VC,
                                           g), lo[o], hi[o]);
            flows(n, ps, tab, p_s, f_p, x_p, x_pe, &q, k, &state[1]);
            for (int o = 0; o < n; o++) acc[o] += wt * k[o];
        }
        for (int o = 0; o < n; o++)
            p[o] = clampd(p_from_mu(mu0[o] + dt / 6.0 * sc[o] * acc[o], tab + (size_t)o * N_VC,
                                    g), lo[o], hi[o]);
        pd = 0.0;
        for (int o = 0; o < n; o++) pd += p[o];
        pd /= n;
        treadle(pd, p_s, f_p, x_p, x_pe, &q, &x_pv, &x_ppe);
        /* phase of (4.5)-(4.7) with the kernel's 1 um seat tolerance */
        if (!(x_pv <= 1e-6 && x_ppe > 1e-6)) state[0] = x_p;
    }
    free(tab);
    free(w);
    return 0;
}

/* Physics of the NmpcArm plant: 4-DOF arm (DH chain of SPEC 1) driven by four
 * armature-controlled DC motors through gears. Equations: README.md.
 *
 * Links 2-4 are line masses (slender rods, plus the tip payload lumped into
 * link 4), so the whole inertia is described by one 3x3 coefficient matrix A
 * that depends on the parameters only. The accelerations then need three
 * sincos, four tanh and a 3x3 Cholesky solve per evaluation; nothing is
 * allocated. */
#define _GNU_SOURCE
#include <math.h>
#include <stddef.h>
#include "model.h"

/* model_do_step's four stages must be inlined for the compiler to interleave them;
 * its heuristics otherwise give up on the size of the sub-step loop. */
#if defined(__GNUC__) || defined(__clang__)
#define ALWAYS_INLINE static inline __attribute__((always_inline))
#else
#define ALWAYS_INLINE static inline
#endif

void model_derive(const double *r, Derived *p)
{
    const double l[3] = {r[VR_l2], r[VR_l3], r[VR_l4]};
    const double mp = r[VR_payload_mass];
    /* zeroth, first and second mass moments of each body about its joint */
    const double M0[3] = {r[VR_m2], r[VR_m3], r[VR_m4] + mp};
    const double M1[3] = {r[VR_m2] * l[0] / 2, r[VR_m3] * l[1] / 2,
                          r[VR_m4] * l[2] / 2 + mp * l[2]};
    const double M2[3] = {r[VR_m2] * l[0] * l[0] / 3, r[VR_m3] * l[1] * l[1] / 3,
                          r[VR_m4] * l[2] * l[2] / 3 + mp * l[2] * l[2]};
    double F[3], S = 0.0; /* S: mass outboard of body a */
    for (int a = 2; a >= 0; a--) {
        F[a] = M1[a] + l[a] * S;
        p->A[a][a] = M2[a] + l[a] * l[a] * S;
        S += M0[a];
    }
    for (int a = 0; a < 3; a++) {
        for (int b = a + 1; b < 3; b++) {
            p->A[a][b] = p->A[b][a] = l[a] * F[b];
        }
        p->gF[a] = r[VR_g] * F[a];
        p->l[a] = l[a];
    }
    const double rr = r[VR_r];
    p->Ja = r[VR_Jm] / (rr * rr);
    p->I1a = r[VR_I1] + p->Ja;
    p->b = (r[VR_Bm] + r[VR_KE] * r[VR_KT] / r[VR_Ra]) / (rr * rr) + r[VR_Dv];
    p->ku = r[VR_KT] / (r[VR_Ra] * rr);
    p->Dd = r[VR_Dd];
    p->inv_eps = 1.0 / r[VR_friction_eps];
    p->dq_sat = 20.0 * r[VR_friction_eps];
    p->V_max = r[VR_V_max];
    p->m22 = p->A[2][2] + p->Ja;
    p->m11 = p->A[1][1] + p->m22;
    p->m01 = p->A[1][1] + p->A[2][2];
    p->m00 = p->A[0][0] + p->m11;
}

/* sin and cos of three angles at once: Cody-Waite reduction by pi/2 in two parts
 * (exact for |x| < 1e5 rad), then Taylor series on [-pi/4, pi/4] up to x^17 / x^18,
 * whose truncation error is below 1e-19. Agrees with libm to about 1 ulp at a
 * fraction of three sincos calls. Adding and subtracting 1.5 * 2^52 rounds to the
 * nearest integer (|x| < 2^51) without the libm call nearbyint would be here
 * (-O3 without -msse4.1 cannot inline it, and the call spills every register). */
ALWAYS_INLINE void sincos3(const double x[3], double s[3], double c[3])
{
    const double two_over_pi = 0.63661977236758134308;
    const double pio2_hi = 1.57079632673412561417e+00; /* first 33 bits of pi/2 */
    const double pio2_lo = 6.07710050650619224932e-11; /* pi/2 - pio2_hi */
    const double round_shift = 6755399441055744.0;     /* 1.5 * 2^52 */
    double r[3], z[3], ps[3], pc[3];
    long k[3];
    for (int i = 0; i < 3; i++) {
        const double kf = (x[i] * two_over_pi + round_shift) - round_shift;
        k[i] = (long)kf;
        r[i] = (x[i] - kf * pio2_hi) - kf * pio2_lo;
        z[i] = r[i] * r[i];
        /* sin r = r (1 - z/3! + z^2/5! - ...), cos r = 1 - z/2! + z^2/4! - ... */
        ps[i] = r[i] * (1.0 + z[i] * (-1.0 / 6 + z[i] * (1.0 / 120 + z[i] * (-1.0 / 5040
                + z[i] * (1.0 / 362880 + z[i] * (-1.0 / 39916800 + z[i] * (1.0 / 6227020800.0
                + z[i] * (-1.0 / 1307674368000.0 + z[i] * (1.0 / 355687428096000.0)))))))));
        pc[i] = 1.0 + z[i] * (-0.5 + z[i] * (1.0 / 24 + z[i] * (-1.0 / 720 + z[i] * (1.0 / 40320
                + z[i] * (-1.0 / 3628800 + z[i] * (1.0 / 479001600.0 + z[i] * (-1.0 / 87178291200.0
                + z[i] * (1.0 / 20922789888000.0 + z[i] * (-1.0 / 6402373705728000.0)))))))));
    }
    for (int i = 0; i < 3; i++) {
        switch (k[i] & 3) {
        case 0: s[i] = ps[i]; c[i] = pc[i]; break;
        case 1: s[i] = pc[i]; c[i] = -ps[i]; break;
        case 2: s[i] = -ps[i]; c[i] = -pc[i]; break;
        default: s[i] = -pc[i]; c[i] = ps[i]; break;
        }
    }
}

/* Largest angle increment that rotate3 takes; beyond it the full evaluation. */
#define ROT_MAX 0.05

/* sin s and cos c of the stage's link angles ph + d, d = t (w0, w0 + w1, w0 + w1 + w2)
 * with w = dq[1..3], from those at the sub-step's start (s0, c0): an RK4 stage is at
 * most dt times the link speeds away. sin d and cos d - 1 by their series: for
 * |d| <= ROT_MAX the first omitted terms, d^9/9! and d^10/10!, are below 6e-18, so
 * this is as accurate as sincos3. Beyond ROT_MAX (long solver_step, fast motion)
 * it falls back to sincos3. */
ALWAYS_INLINE void rotate3(const double ph[3], const double s0[3], const double c0[3],
                           const double dq[4], double t, double s[3], double c[3])
{
    const double d[3] = {t * dq[1], t * (dq[1] + dq[2]), t * (dq[1] + dq[2] + dq[3])};
    if (!(fabs(d[0]) <= ROT_MAX && fabs(d[1]) <= ROT_MAX && fabs(d[2]) <= ROT_MAX)) {
        const double x[3] = {ph[0] + d[0], ph[1] + d[1], ph[2] + d[2]};
        sincos3(x, s, c);
        return;
    }
    for (int i = 0; i < 3; i++) {
        const double z = d[i] * d[i];
        const double sd = d[i] * (1.0 + z * (-1.0 / 6 + z * (1.0 / 120 + z * (-1.0 / 5040))));
        const double cm = z * (-0.5 + z * (1.0 / 24 + z * (-1.0 / 720 + z * (1.0 / 40320))));
        s[i] = s0[i] + (c0[i] * sd + s0[i] * cm);
        c[i] = c0[i] + (c0[i] * cm - s0[i] * sd);
    }
}

/* tanh(x) = sgn(x) (1 - e) / (1 + e), e = exp(-2|x|): one exp instead of libm's tanh,
 * within 2.3e-16 of it (absolute). libm's table-driven exp has a shorter latency than
 * a table-free series (tanh is on the critical path from one RK4 stage to the next),
 * and the call costs no spills on the common paths, which do not call it. */
static inline double tanh_fast(double x)
{
    const double ax = fabs(x), x2 = x * x;
    if (ax < 0.01) /* Taylor series: next term 62/2835 x^9, below 3e-18 relative */
        return x * (1.0 + x2 * (-1.0 / 3 + x2 * (2.0 / 15 + x2 * (-17.0 / 315))));
    const double e = exp(-2.0 * ax);
    return copysign((1.0 - e) / (1.0 + e), x);
}

/* Coulomb friction Dd tanh(dq / friction_eps). tanh rounds to +-1 beyond |x| = 20
 * (1 - tanh 20 = 8.5e-18), so that common case is one comparison with the
 * precomputed speed 20 friction_eps. */
ALWAYS_INLINE double coulomb(const Derived *p, double dq)
{
    if (fabs(dq) > p->dq_sat) return copysign(p->Dd, dq);
    return p->Dd * tanh_fast(dq * p->inv_eps);
}

/* ddq at speeds dq and motor torques tau_u = ku * u, given sin s and cos c of the
 * absolute link angles (q2, q2 + q3, q2 + q3 + q4). */
ALWAYS_INLINE void accel_trig(const Derived *p, const double s[3], const double c[3],
                              const double dq[4], const double tau_u[4], double ddq[4])
{
    const double (*A)[3] = p->A;
    const double wz = dq[0], w0 = dq[1], w1 = w0 + dq[2], w2 = w1 + dq[3];
    const double wz2 = wz * wz, w02 = w0 * w0, w12 = w1 * w1, w22 = w2 * w2;

    /* cos and sin of the angles between the links, ph_a - ph_b */
    const double c01 = c[0] * c[1] + s[0] * s[1], s01 = s[0] * c[1] - c[0] * s[1];
    const double c02 = c[0] * c[2] + s[0] * s[2], s02 = s[0] * c[2] - c[0] * s[2];
    const double c12 = c[1] * c[2] + s[1] * s[2], s12 = s[1] * c[2] - c[1] * s[2];

    /* J = c^T A c, the links' inertia about z0; sA_a = s_a (A c)_a = -dJ/dph_a / 2 */
    const double Ac0 = A[0][0] * c[0] + A[0][1] * c[1] + A[0][2] * c[2];
    const double Ac1 = A[0][1] * c[0] + A[1][1] * c[1] + A[1][2] * c[2];
    const double Ac2 = A[0][2] * c[0] + A[1][2] * c[1] + A[2][2] * c[2];
    const double J = c[0] * Ac0 + c[1] * Ac1 + c[2] * Ac2;
    const double sA0 = s[0] * Ac0, sA1 = s[1] * Ac1, sA2 = s[2] * Ac2;

    /* generalized forces on the absolute link angles (Coriolis, centrifugal, gravity),
     * summed from the outermost link in: joint j+2 carries links j..2 */
    const double a01 = A[0][1] * s01, a02 = A[0][2] * s02, a12 = A[1][2] * s12;
    const double h2 = -a02 * w02 - a12 * w12 + wz2 * sA2 + p->gF[2] * c[2];
    const double h12 = h2 + (-a01 * w02 + a12 * w22 + wz2 * sA1 + p->gF[1] * c[1]);
    const double h012 = h12 + (a01 * w12 + a02 * w22 + wz2 * sA0 + p->gF[0] * c[0]);

    /* joint-space inertia of joints 2-4: L^T K L + Ja I with K_ab = A_ab cos(ph_a - ph_b);
     * the angle-independent parts are the constants p->m22, p->m11, p->m01, p->m00 */
    const double K01 = A[0][1] * c01, K02 = A[0][2] * c02, K12 = A[1][2] * c12;
    const double m22 = p->m22;
    const double m12 = K12 + A[2][2];
    const double m02 = K02 + m12;
    const double m11 = p->m11 + 2.0 * K12;
    const double m01 = p->m01 + (K01 + K02 + 2.0 * K12);
    const double m00 = p->m00 + 2.0 * (K01 + K02 + K12);

    double tau[4];
    for (int i = 0; i < 4; i++) {
        tau[i] = tau_u[i] - p->b * dq[i] - coulomb(p, dq[i]);
    }
    /* joint 1: d/dt((I1a + J) wz) = tau, with dJ/dt = -2 (sA . w) */
    ddq[0] = (tau[0] + 2.0 * wz * (sA0 * w0 + sA1 * w1 + sA2 * w2)) / (p->I1a + J);

    const double b0 = tau[1] - h012, b1 = tau[2] - h12, b2 = tau[3] - h2;
    /* 3x3 SPD solve by the adjugate: one division and no square roots keep the
     * dependency chain short (the Cholesky factorisation needed three of each) */
    const double adj00 = m11 * m22 - m12 * m12;
    const double adj01 = m02 * m12 - m01 * m22;
    const double adj02 = m01 * m12 - m02 * m11;
    const double adj11 = m00 * m22 - m02 * m02;
    const double adj12 = m01 * m02 - m00 * m12;
    const double adj22 = m00 * m11 - m01 * m01;
    const double inv_det = 1.0 / (m00 * adj00 + m01 * adj01 + m02 * adj02);
    ddq[1] = (adj00 * b0 + adj01 * b1 + adj02 * b2) * inv_det;
    ddq[2] = (adj01 * b0 + adj11 * b1 + adj12 * b2) * inv_det;
    ddq[3] = (adj02 * b0 + adj12 * b1 + adj22 * b2) * inv_det;
}

/* ddq at state x = (q1..q4, dq1..dq4) and saturated voltages u. */
void model_accel(const Derived *p, const double *x, const double *u, double *ddq)
{
    const double ph[3] = {x[1], x[1] + x[2], x[1] + x[2] + x[3]};
    double s[3], c[3], tau_u[4];
    for (int i = 0; i < 4; i++) tau_u[i] = p->ku * u[i];
    sincos3(ph, s, c);
    accel_trig(p, s, c, &x[4], tau_u, ddq);
}

static void saturate(const Derived *p, const double *V, double *u)
{
    for (int i = 0; i < 4; i++) {
        u[i] = V[i] > p->V_max ? p->V_max : (V[i] < -p->V_max ? -p->V_max : V[i]);
    }
}

void model_outputs(const Derived *p, ModelData *d)
{
    double *r = d->r;
    double u[4], x[8];
    for (int i = 0; i < 4; i++) {
        x[i] = r[VR_q1 + i];
        x[4 + i] = r[VR_dq1 + i];
    }
    saturate(p, &r[VR_V1], u);
    model_accel(p, x, u, &r[VR_ddq1]);
    const double ph0 = x[1], ph1 = ph0 + x[2], ph2 = ph1 + x[3];
    const double rho = p->l[0] * cos(ph0) + p->l[1] * cos(ph1) + p->l[2] * cos(ph2);
    r[VR_ee_x] = cos(x[0]) * rho;
    r[VR_ee_y] = sin(x[0]) * rho;
    r[VR_ee_z] = p->l[0] * sin(ph0) + p->l[1] * sin(ph1) + p->l[2] * sin(ph2);
}

/* Advance the state by h seconds with n equal RK4 sub-steps of at most solver_step.
 * Only the first stage of a sub-step evaluates sin/cos in full; the other three
 * rotate them by the stage's angle increments (rotate3). The stages need the
 * stage speeds only: the stage angles enter through their sin/cos. */
void model_do_step(const Derived *p, ModelData *d, double h, double solver_step)
{
    double *r = d->r;
    double u[4], tau_u[4], x[8], k1[4], k2[4], k3[4], k4[4], v2[4], v3[4], v4[4];
    if (h > 0.0) {
        long n = (long)ceil(h / solver_step - 1e-9);
        if (n < 1) n = 1;
        const double dt = h / (double)n, hdt = 0.5 * dt, sdt = dt / 6.0;
        saturate(p, &r[VR_V1], u);
        for (int i = 0; i < 4; i++) {
            x[i] = r[VR_q1 + i];
            x[4 + i] = r[VR_dq1 + i];
            tau_u[i] = p->ku * u[i]; /* the inputs are held over the step */
        }
        for (long k = 0; k < n; k++) {
            /* k for q is the velocity, for dq the acceleration */
            const double ph[3] = {x[1], x[1] + x[2], x[1] + x[2] + x[3]};
            double s1[3], c1[3], st[3], ct[3];
            sincos3(ph, s1, c1);
            accel_trig(p, s1, c1, &x[4], tau_u, k1);

            for (int i = 0; i < 4; i++) v2[i] = x[4 + i] + hdt * k1[i];
            rotate3(ph, s1, c1, &x[4], hdt, st, ct);
            accel_trig(p, st, ct, v2, tau_u, k2);

            for (int i = 0; i < 4; i++) v3[i] = x[4 + i] + hdt * k2[i];
            rotate3(ph, s1, c1, v2, hdt, st, ct);
            accel_trig(p, st, ct, v3, tau_u, k3);

            for (int i = 0; i < 4; i++) v4[i] = x[4 + i] + dt * k3[i];
            rotate3(ph, s1, c1, v3, dt, st, ct);
            accel_trig(p, st, ct, v4, tau_u, k4);

            for (int i = 0; i < 4; i++) {
                x[i] += sdt * (x[4 + i] + 2.0 * v2[i] + 2.0 * v3[i] + v4[i]);
                x[4 + i] += sdt * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
                /* a joint at rest decays towards 0 rad/s through subnormal numbers, which
                 * are very slow on most CPUs; below 1e-200 rad/s the speed is 0 */
                if (fabs(x[4 + i]) < 1e-200) x[4 + i] = 0.0;
            }
        }
        for (int i = 0; i < 4; i++) {
            r[VR_q1 + i] = x[i];
            r[VR_dq1 + i] = x[4 + i];
        }
        d->time += h;
    }
    model_outputs(p, d);
}

/* 0 if value is acceptable for parameter vr, else 1 with a reason. */
int model_check_parameter(int vr, double value, const char **why)
{
    if (!isfinite(value)) {
        *why = "is not finite";
        return 1;
    }
    switch (vr) {
    case VR_Ra: case VR_r: case VR_friction_eps: case VR_solver_step:
    case VR_l2: case VR_l3: case VR_l4:
        if (!(value > 0.0)) { *why = "must be > 0"; return 1; }
        break;
    case VR_payload_mass: case VR_m2: case VR_m3: case VR_m4: case VR_I1:
    case VR_Jm: case VR_Bm: case VR_Dv: case VR_Dd: case VR_V_max:
        if (value < 0.0) { *why = "must be >= 0"; return 1; }
        break;
    default:
        break;
    }
    return 0;
}

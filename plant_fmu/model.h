/* Variables of the NmpcArm plant FMU: the one table of names, value references,
 * causalities, variabilities, start values, units and descriptions.
 *
 * build.py reads NMPC_VARIABLES to write modelDescription.xml; model.c and
 * fmi2.c expand it for the value-reference enum, the start values and the
 * set/get rules. One entry per line, exactly
 *     X(name, vr, causality, variability, start, "unit", "description")
 * Value references are the index into ModelData.r, so they must be 0..N-1.
 */
#ifndef NMPC_ARM_MODEL_H
#define NMPC_ARM_MODEL_H

#define NMPC_VARIABLES(X) \
    X(V1, 0, input, continuous, 0.0, "V", "motor voltage of joint 1 (saturated to +-V_max)") \
    X(V2, 1, input, continuous, 0.0, "V", "motor voltage of joint 2 (saturated to +-V_max)") \
    X(V3, 2, input, continuous, 0.0, "V", "motor voltage of joint 3 (saturated to +-V_max)") \
    X(V4, 3, input, continuous, 0.0, "V", "motor voltage of joint 4 (saturated to +-V_max)") \
    X(q1, 4, output, continuous, 0.0, "rad", "joint angle 1") \
    X(q2, 5, output, continuous, 0.0, "rad", "joint angle 2") \
    X(q3, 6, output, continuous, 0.0, "rad", "joint angle 3") \
    X(q4, 7, output, continuous, 0.0, "rad", "joint angle 4") \
    X(dq1, 8, output, continuous, 0.0, "rad/s", "joint velocity 1") \
    X(dq2, 9, output, continuous, 0.0, "rad/s", "joint velocity 2") \
    X(dq3, 10, output, continuous, 0.0, "rad/s", "joint velocity 3") \
    X(dq4, 11, output, continuous, 0.0, "rad/s", "joint velocity 4") \
    X(ddq1, 12, output, continuous, 0.0, "rad/s2", "joint acceleration 1 at the current state and input") \
    X(ddq2, 13, output, continuous, 0.0, "rad/s2", "joint acceleration 2 at the current state and input") \
    X(ddq3, 14, output, continuous, 0.0, "rad/s2", "joint acceleration 3 at the current state and input") \
    X(ddq4, 15, output, continuous, 0.0, "rad/s2", "joint acceleration 4 at the current state and input") \
    X(ee_x, 16, output, continuous, 0.0, "m", "end-effector x in the base frame") \
    X(ee_y, 17, output, continuous, 0.0, "m", "end-effector y in the base frame") \
    X(ee_z, 18, output, continuous, 0.0, "m", "end-effector z in the base frame") \
    X(q1_0, 19, parameter, fixed, 0.0, "rad", "initial joint angle 1") \
    X(q2_0, 20, parameter, fixed, 0.0, "rad", "initial joint angle 2") \
    X(q3_0, 21, parameter, fixed, 0.0, "rad", "initial joint angle 3") \
    X(q4_0, 22, parameter, fixed, 0.0, "rad", "initial joint angle 4") \
    X(dq1_0, 23, parameter, fixed, 0.0, "rad/s", "initial joint velocity 1") \
    X(dq2_0, 24, parameter, fixed, 0.0, "rad/s", "initial joint velocity 2") \
    X(dq3_0, 25, parameter, fixed, 0.0, "rad/s", "initial joint velocity 3") \
    X(dq4_0, 26, parameter, fixed, 0.0, "rad/s", "initial joint velocity 4") \
    X(payload_mass, 27, parameter, tunable, 0.0, "kg", "point mass at the tip of link 4") \
    X(m2, 28, parameter, tunable, 0.5, "kg", "mass of link 2 (slender rod)") \
    X(m3, 29, parameter, tunable, 0.4, "kg", "mass of link 3 (slender rod)") \
    X(m4, 30, parameter, tunable, 0.3, "kg", "mass of link 4 (slender rod)") \
    X(l2, 31, parameter, tunable, 0.5, "m", "length of link 2") \
    X(l3, 32, parameter, tunable, 0.4, "m", "length of link 3") \
    X(l4, 33, parameter, tunable, 0.3, "m", "length of link 4") \
    X(I1, 34, parameter, tunable, 0.005, "kg.m2", "inertia of link 1 about z0") \
    X(Ra, 35, parameter, tunable, 0.25, "Ohm", "armature resistance") \
    X(KT, 36, parameter, tunable, 0.0688, "N.m/A", "motor torque constant") \
    X(KE, 37, parameter, tunable, 0.0688, "V.s/rad", "motor back-EMF constant") \
    X(Jm, 38, parameter, tunable, 5e-5, "kg.m2", "rotor inertia (motor side)") \
    X(Bm, 39, parameter, tunable, 1e-4, "N.m.s/rad", "rotor viscous damping (motor side)") \
    X(r, 40, parameter, tunable, 0.02, "1", "gear ratio theta/theta_m") \
    X(Dv, 41, parameter, tunable, 0.2, "N.m.s/rad", "joint viscous friction (joint side)") \
    X(Dd, 42, parameter, tunable, 0.5, "N.m", "joint Coulomb friction (joint side)") \
    X(friction_eps, 43, parameter, tunable, 0.01, "rad/s", "tanh smoothing speed of sgn") \
    X(V_max, 44, parameter, tunable, 24.0, "V", "voltage saturation") \
    X(g, 45, parameter, tunable, 9.81, "m/s2", "gravity along -z") \
    X(solver_step, 46, parameter, fixed, 1e-3, "s", "internal RK4 step (upper bound)")

enum {
#define NMPC_VR_ENUM(name, vr, caus, var, start, unit, desc) VR_##name = vr,
    NMPC_VARIABLES(NMPC_VR_ENUM)
#undef NMPC_VR_ENUM
    N_VARS
};

/* Everything that changes while the model runs: saved by fmi2GetFMUstate. */
typedef struct {
    double time;      /* [s] */
    double r[N_VARS]; /* all variables, indexed by value reference */
} ModelData;

/* Constants derived from the parameters (recomputed when a parameter changes). */
typedef struct {
    double A[3][3];   /* line-mass inertia coefficients of links 2-4 [kg m^2] */
    double gF[3];     /* g times the first mass moments [N m] */
    double l[3];      /* lengths of links 2-4 [m] */
    double I1a;       /* I1 + Jm/r^2 [kg m^2] */
    double Ja;        /* Jm/r^2, armature inertia on the joint side [kg m^2] */
    double b;         /* (Bm + KE KT/Ra)/r^2 + Dv [N m s/rad] */
    double ku;        /* KT/(Ra r) [N m/V] */
    double Dd;        /* [N m] */
    double inv_eps;   /* 1/friction_eps [s/rad] */
    double dq_sat;    /* 20 friction_eps: tanh(dq/friction_eps) is +-1 beyond [rad/s] */
    double V_max;     /* [V] */
    /* angle-independent parts of the joint 2-4 inertia (model_accel) [kg m^2] */
    double m22;       /* A22 + Ja */
    double m11;       /* A11 + A22 + Ja */
    double m01;       /* A11 + A22 */
    double m00;       /* A00 + A11 + A22 + Ja */
} Derived;

void model_derive(const double *r, Derived *p);
void model_accel(const Derived *p, const double *x, const double *u, double *ddq);
void model_outputs(const Derived *p, ModelData *d);
void model_do_step(const Derived *p, ModelData *d, double h, double solver_step);
int model_check_parameter(int vr, double value, const char **why);

#endif

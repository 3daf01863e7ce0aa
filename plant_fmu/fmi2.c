/* FMI 2.0 Co-Simulation interface of the NmpcArm plant (the physics is in model.c).
 * The whole model state lives in the Instance struct: no globals, so several
 * instances run side by side. */
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include "fmi2Functions.h"
#include "model.h"

typedef enum { MODE_INSTANTIATED, MODE_INIT, MODE_STEP, MODE_TERMINATED, MODE_ERROR } Mode;
typedef enum { KIND_input, KIND_output, KIND_fixed, KIND_tunable } Kind;

#define KIND_OF_input_continuous KIND_input
#define KIND_OF_output_continuous KIND_output
#define KIND_OF_parameter_fixed KIND_fixed
#define KIND_OF_parameter_tunable KIND_tunable

#define NMPC_START(name, vr, caus, var, start, unit, desc) [vr] = start,
static const double start_values[N_VARS] = {NMPC_VARIABLES(NMPC_START)};
#undef NMPC_START
#define NMPC_KIND(name, vr, caus, var, start, unit, desc) [vr] = KIND_OF_##caus##_##var,
static const Kind var_kind[N_VARS] = {NMPC_VARIABLES(NMPC_KIND)};
#undef NMPC_KIND
#define NMPC_NAME(name, vr, caus, var, start, unit, desc) [vr] = #name,
static const char *const var_name[N_VARS] = {NMPC_VARIABLES(NMPC_NAME)};
#undef NMPC_NAME

typedef struct {
    ModelData d;
    Derived p;
    int mode;
    int derived_dirty;   /* a parameter changed since model_derive */
    int outputs_dirty;   /* an input or parameter changed since model_outputs */
    int logging_on;
    char *instance_name;
    fmi2CallbackFunctions cb;
} Instance;

#define STATE_MAGIC "NMPCARM1"
typedef struct {
    ModelData d;
    int mode;
} SavedState;

static void log_msg(Instance *c, fmi2Status status, const char *category, const char *fmt, ...)
{
    if (!c || !c->cb.logger) return;
    if (status == fmi2OK && !c->logging_on) return;
    char buf[512];
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(buf, sizeof buf, fmt, ap);
    va_end(ap);
    c->cb.logger(c->cb.componentEnvironment, c->instance_name, status, category, "%s", buf);
}

static fmi2Status fail(Instance *c, const char *fmt, const char *a, const char *b)
{
    log_msg(c, fmi2Error, "logStatusError", fmt, a, b);
    return fmi2Error;
}

static void refresh(Instance *c)
{
    if (c->derived_dirty) {
        model_derive(c->d.r, &c->p);
        c->derived_dirty = 0;
        c->outputs_dirty = 1;
    }
    if (c->outputs_dirty) {
        model_outputs(&c->p, &c->d);
        c->outputs_dirty = 0;
    }
}

static void set_start(Instance *c)
{
    memcpy(c->d.r, start_values, sizeof start_values);
    c->d.time = 0.0;
    for (int i = 0; i < 4; i++) {
        c->d.r[VR_q1 + i] = c->d.r[VR_q1_0 + i];
        c->d.r[VR_dq1 + i] = c->d.r[VR_dq1_0 + i];
    }
    c->mode = MODE_INSTANTIATED;
    c->derived_dirty = 1;
    c->outputs_dirty = 1;
}

/* ---- common functions ---------------------------------------------------- */

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories,
                               const fmi2String categories[])
{
    (void)nCategories; (void)categories;
    if (!c) return fmi2Error;
    ((Instance *)c)->logging_on = loggingOn ? 1 : 0;
    return fmi2OK;
}

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation,
                              const fmi2CallbackFunctions *functions, fmi2Boolean visible,
                              fmi2Boolean loggingOn)
{
    (void)fmuResourceLocation; (void)visible; (void)fmuGUID;
    if (!functions || fmuType != fmi2CoSimulation) return NULL;
    Instance *c = calloc(1, sizeof(Instance));
    if (!c) return NULL;
    c->cb = *functions;
    const char *name = instanceName ? instanceName : "NmpcArm";
    c->instance_name = malloc(strlen(name) + 1);
    if (!c->instance_name) { free(c); return NULL; }
    strcpy(c->instance_name, name);
    c->logging_on = loggingOn ? 1 : 0;
    set_start(c);
    return c;
}

void fmi2FreeInstance(fmi2Component c)
{
    if (!c) return;
    Instance *inst = c;
    free(inst->instance_name);
    free(inst);
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                               fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime)
{
    (void)toleranceDefined; (void)tolerance; (void)stopTimeDefined; (void)stopTime;
    if (!c) return fmi2Error;
    ((Instance *)c)->d.time = startTime;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c)
{
    if (!c) return fmi2Error;
    ((Instance *)c)->mode = MODE_INIT;
    return fmi2OK;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c)
{
    if (!c) return fmi2Error;
    Instance *inst = c;
    for (int i = 0; i < 4; i++) {
        inst->d.r[VR_q1 + i] = inst->d.r[VR_q1_0 + i];
        inst->d.r[VR_dq1 + i] = inst->d.r[VR_dq1_0 + i];
    }
    inst->derived_dirty = 1;
    refresh(inst);
    inst->mode = MODE_STEP;
    return fmi2OK;
}

fmi2Status fmi2Terminate(fmi2Component c)
{
    if (!c) return fmi2Error;
    ((Instance *)c)->mode = MODE_TERMINATED;
    return fmi2OK;
}

fmi2Status fmi2Reset(fmi2Component c)
{
    if (!c) return fmi2Error;
    set_start(c);
    return fmi2OK;
}

/* ---- get / set ----------------------------------------------------------- */

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[])
{
    if (!c) return fmi2Error;
    Instance *inst = c;
    if (nvr > 0 && (!vr || !value)) return fmi2Error;
    refresh(inst);
    for (size_t i = 0; i < nvr; i++) {
        if (vr[i] >= N_VARS) {
            log_msg(inst, fmi2Error, "logStatusError", "fmi2GetReal: unknown value reference %u",
                    (unsigned)vr[i]);
            return fmi2Error;
        }
        value[i] = inst->d.r[vr[i]];
    }
    return fmi2OK;
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Real value[])
{
    if (!c) return fmi2Error;
    Instance *inst = c;
    if (nvr > 0 && (!vr || !value)) return fmi2Error;
    for (size_t i = 0; i < nvr; i++) {
        if (vr[i] >= N_VARS) {
            log_msg(inst, fmi2Error, "logStatusError", "fmi2SetReal: unknown value reference %u",
                    (unsigned)vr[i]);
            return fmi2Error;
        }
        const fmi2ValueReference k = vr[i];
        const char *why = NULL;
        switch (var_kind[k]) {
        case KIND_output:
            return fail(inst, "fmi2SetReal: %s is an output and cannot be set%s", var_name[k], "");
        case KIND_fixed:
            if (inst->mode != MODE_INSTANTIATED && inst->mode != MODE_INIT)
                return fail(inst, "fmi2SetReal: %s is a fixed parameter%s", var_name[k],
                            " and can only be set before initialization ends");
            /* fall through */
        case KIND_tunable:
            if (model_check_parameter((int)k, value[i], &why))
                return fail(inst, "fmi2SetReal: parameter %s %s", var_name[k], why);
            inst->derived_dirty = 1;
            break;
        case KIND_input:
            if (!isfinite(value[i]))
                return fail(inst, "fmi2SetReal: input %s %s", var_name[k], "is not finite");
            inst->outputs_dirty = 1;
            break;
        }
        inst->d.r[k] = value[i];
    }
    return fmi2OK;
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Integer value[])
{
    (void)vr; (void)value;
    return (c && nvr == 0) ? fmi2OK : fmi2Error;
}

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Boolean value[])
{
    (void)vr; (void)value;
    return (c && nvr == 0) ? fmi2OK : fmi2Error;
}

fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2String value[])
{
    (void)vr; (void)value;
    return (c && nvr == 0) ? fmi2OK : fmi2Error;
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Integer value[])
{
    (void)vr; (void)value;
    return (c && nvr == 0) ? fmi2OK : fmi2Error;
}

fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Boolean value[])
{
    (void)vr; (void)value;
    return (c && nvr == 0) ? fmi2OK : fmi2Error;
}

fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2String value[])
{
    (void)vr; (void)value;
    return (c && nvr == 0) ? fmi2OK : fmi2Error;
}

/* ---- FMU state ------------------------------------------------------------ */

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *FMUstate)
{
    if (!c || !FMUstate) return fmi2Error;
    Instance *inst = c;
    SavedState *s = *FMUstate;
    if (!s) {
        s = inst->cb.allocateMemory(1, sizeof(SavedState));
        if (!s) return fail(inst, "fmi2GetFMUstate: %s%s", "out of memory", "");
        *FMUstate = s;
    }
    refresh(inst);
    s->d = inst->d;
    s->mode = inst->mode;
    return fmi2OK;
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate)
{
    if (!c) return fmi2Error;
    Instance *inst = c;
    if (!FMUstate) return fail(inst, "fmi2SetFMUstate: %s%s", "null state", "");
    const SavedState *s = FMUstate;
    inst->d = s->d;
    inst->mode = s->mode;
    inst->derived_dirty = 1;
    inst->outputs_dirty = 1;
    return fmi2OK;
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *FMUstate)
{
    if (!c) return fmi2Error;
    if (FMUstate && *FMUstate) {
        ((Instance *)c)->cb.freeMemory(*FMUstate);
        *FMUstate = NULL;
    }
    return fmi2OK;
}

/* Serialized layout: 8-byte magic, uint32 N_VARS, int32 mode, time, r[N_VARS] (native doubles). */
#define SER_SIZE (8 + 4 + 4 + sizeof(double) * (1 + N_VARS))

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t *size)
{
    if (!c || !FMUstate || !size) return fmi2Error;
    *size = SER_SIZE;
    return fmi2OK;
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate, fmi2Byte serializedState[], size_t size)
{
    if (!c || !FMUstate || !serializedState) return fmi2Error;
    Instance *inst = c;
    if (size < SER_SIZE) return fail(inst, "fmi2SerializeFMUstate: %s%s", "buffer too small", "");
    const SavedState *s = FMUstate;
    const unsigned int n = N_VARS;
    const int mode = s->mode;
    char *p = serializedState;
    memcpy(p, STATE_MAGIC, 8); p += 8;
    memcpy(p, &n, 4); p += 4;
    memcpy(p, &mode, 4); p += 4;
    memcpy(p, &s->d.time, sizeof(double)); p += sizeof(double);
    memcpy(p, s->d.r, sizeof(double) * N_VARS);
    return fmi2OK;
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serializedState[], size_t size,
                                   fmi2FMUstate *FMUstate)
{
    if (!c || !serializedState || !FMUstate) return fmi2Error;
    Instance *inst = c;
    unsigned int n = 0;
    int mode = 0;
    const char *p = serializedState;
    if (size != SER_SIZE || memcmp(p, STATE_MAGIC, 8) != 0)
        return fail(inst, "fmi2DeSerializeFMUstate: %s%s", "not a serialized NmpcArm state", "");
    memcpy(&n, p + 8, 4);
    memcpy(&mode, p + 12, 4);
    if (n != N_VARS || mode < MODE_INSTANTIATED || mode > MODE_ERROR)
        return fail(inst, "fmi2DeSerializeFMUstate: %s%s", "incompatible serialized state", "");
    SavedState *s = *FMUstate;
    if (!s) {
        s = inst->cb.allocateMemory(1, sizeof(SavedState));
        if (!s) return fail(inst, "fmi2DeSerializeFMUstate: %s%s", "out of memory", "");
        *FMUstate = s;
    }
    s->mode = mode;
    memcpy(&s->d.time, p + 16, sizeof(double));
    memcpy(s->d.r, p + 16 + sizeof(double), sizeof(double) * N_VARS);
    return fmi2OK;
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[],
                                        size_t nUnknown, const fmi2ValueReference vKnown_ref[],
                                        size_t nKnown, const fmi2Real dvKnown[], fmi2Real dvUnknown[])
{
    (void)vUnknown_ref; (void)nUnknown; (void)vKnown_ref; (void)nKnown; (void)dvKnown; (void)dvUnknown;
    return fail(c, "fmi2GetDirectionalDerivative: %s%s", "not provided", "");
}

/* ---- co-simulation -------------------------------------------------------- */

fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], const fmi2Real value[])
{
    (void)vr; (void)nvr; (void)order; (void)value;
    return fail(c, "fmi2SetRealInputDerivatives: %s%s", "not supported", "");
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                        const fmi2Integer order[], fmi2Real value[])
{
    (void)vr; (void)nvr; (void)order; (void)value;
    return fail(c, "fmi2GetRealOutputDerivatives: %s%s", "not supported", "");
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint,
                      fmi2Real communicationStepSize, fmi2Boolean noSetFMUStatePriorToCurrentPoint)
{
    (void)noSetFMUStatePriorToCurrentPoint;
    if (!c) return fmi2Error;
    Instance *inst = c;
    if (inst->mode != MODE_STEP)
        return fail(inst, "fmi2DoStep: %s%s", "the FMU is not initialized", "");
    if (!(communicationStepSize >= 0.0) || !isfinite(communicationStepSize)) {
        log_msg(inst, fmi2Error, "logStatusError",
                "fmi2DoStep: communication step size %g must be finite and >= 0",
                communicationStepSize);
        return fmi2Error;
    }
    if (communicationStepSize > 0.0) {
        inst->d.time = currentCommunicationPoint;
    }
    if (inst->derived_dirty) {
        model_derive(inst->d.r, &inst->p);
        inst->derived_dirty = 0;
    }
    model_do_step(&inst->p, &inst->d, communicationStepSize, inst->d.r[VR_solver_step]);
    inst->outputs_dirty = 0;
    return fmi2OK;
}

fmi2Status fmi2CancelStep(fmi2Component c) { (void)c; return fmi2Error; }

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value)
{
    (void)c; (void)s; (void)value;
    return fmi2Discard;
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value)
{
    if (!c || !value) return fmi2Error;
    if (s == fmi2LastSuccessfulTime) {
        *value = ((Instance *)c)->d.time;
        return fmi2OK;
    }
    return fmi2Discard;
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value)
{
    (void)c; (void)s; (void)value;
    return fmi2Discard;
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value)
{
    (void)c; (void)s; (void)value;
    return fmi2Discard;
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value)
{
    (void)c; (void)s; (void)value;
    return fmi2Discard;
}

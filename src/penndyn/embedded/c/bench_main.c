/* penndyn's measurement harness: PD_REPS torque evaluations on fixed inputs. Built once
 * with PD_REPS=1 and once with more; the difference is the cost of the extra runs. */
#include "penndyn_model.h"
#ifndef PD_REPS
#define PD_REPS 1
#endif
volatile float pd_in[3 * PENNDYN_DOF] = { PD_INPUTS };
volatile float pd_result[PENNDYN_DOF];

/* the result as hex text (little-endian bytes of each float), for the simulators to print */
char pd_hex[8 * PENNDYN_DOF + 2];
static void pd_to_hex(void) {
    const char *digits = "0123456789abcdef";
    const volatile unsigned char *b = (const volatile unsigned char *)pd_result;
    for (int i = 0; i < 4 * PENNDYN_DOF; ++i) {
        pd_hex[2 * i] = digits[b[i] >> 4];
        pd_hex[2 * i + 1] = digits[b[i] & 15];
    }
    pd_hex[8 * PENNDYN_DOF] = '\n';
    pd_hex[8 * PENNDYN_DOF + 1] = 0;
}

int pd_bench(void) {
    float q[PENNDYN_DOF], qd[PENNDYN_DOF], qdd[PENNDYN_DOF], tau[PENNDYN_DOF];
    for (int i = 0; i < PENNDYN_DOF; ++i) {
        q[i] = pd_in[i];
        qd[i] = pd_in[PENNDYN_DOF + i];
        qdd[i] = pd_in[2 * PENNDYN_DOF + i];
    }
    for (long r = 0; r < PD_REPS; ++r) penndyn_torque(q, qd, qdd, tau);
    for (int i = 0; i < PENNDYN_DOF; ++i) pd_result[i] = tau[i];
    pd_to_hex();
    return 0;
}

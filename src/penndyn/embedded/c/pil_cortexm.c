/* penndyn's processor-in-the-loop firmware for the STM32F4 (QEMU netduinoplus2).
 *
 * Loop: read one state over USART1 (3 n little-endian float32: q, qd, qdd), compute the
 * torque, send n float32 (tau) and one uint32: the SysTick ticks the torque took
 * (24-bit down-counter on the CPU clock; under QEMU's -icount each instruction is a
 * fixed slice of virtual time, so the ticks count instructions). It sends 'R' once the
 * receiver is on. */
#include <stdint.h>
#include "penndyn_model.h"
#include "cortexm_start.h"
#include "stm32f4_usart1.h"
#define SYST_CSR PD_REG(0xE000E010u)
#define SYST_RVR PD_REG(0xE000E014u)
#define SYST_CVR PD_REG(0xE000E018u)

static float get_float(void) {
    union { uint32_t u; float f; } v = {0};
    for (int i = 0; i < 4; ++i) v.u |= (uint32_t)pd_usart1_get() << (8 * i);
    return v.f;
}

static void put_word(uint32_t u) {
    for (int i = 0; i < 4; ++i) pd_usart1_put((uint8_t)(u >> (8 * i)));
}

static float q[PENNDYN_DOF], qd[PENNDYN_DOF], qdd[PENNDYN_DOF], tau[PENNDYN_DOF];

static void pd_pil(void) {
    pd_usart1_init();
    SYST_RVR = 0xFFFFFFu;
    SYST_CVR = 0;
    SYST_CSR = 5u; /* enabled, CPU clock */
    pd_usart1_put('R'); /* ready: QEMU drops what arrives before the receiver is enabled */
    for (;;) {
        for (int i = 0; i < PENNDYN_DOF; ++i) q[i] = get_float();
        for (int i = 0; i < PENNDYN_DOF; ++i) qd[i] = get_float();
        for (int i = 0; i < PENNDYN_DOF; ++i) qdd[i] = get_float();
        uint32_t start = SYST_CVR;
        penndyn_torque(q, qd, qdd, tau);
        uint32_t stop = SYST_CVR;
        for (int i = 0; i < PENNDYN_DOF; ++i) {
            union { float f; uint32_t u; } v = {tau[i]};
            put_word(v.u);
        }
        put_word((start - stop) & 0xFFFFFFu);
    }
}

void pd_reset(void) {
    pd_start_memory();
    pd_pil();
}

/* penndyn's processor-in-the-loop firmware for the MKR1000's Cortex-M0+ class, run on
 * QEMU's micro:bit (nRF51, Cortex-M0: the same ARMv6-M instruction set).
 *
 * Loop: read one state over the UART (3 n little-endian float32: q, qd, qdd), compute the
 * torque between the two markers the QEMU plugin times, send n float32 (tau). It sends
 * 'R' once the receiver is on. */
#include <stdint.h>
#include "penndyn_model.h"
#include "cortexm_start.h"
#include "nrf51_uart.h"
#include "pil_markers.h"

static float get_float(void) {
    union { uint32_t u; float f; } v = {0};
    for (int i = 0; i < 4; ++i) v.u |= (uint32_t)pd_nrf_uart_get() << (8 * i);
    return v.f;
}

static float q[PENNDYN_DOF], qd[PENNDYN_DOF], qdd[PENNDYN_DOF], tau[PENNDYN_DOF];

void pd_reset(void) {
    pd_start_memory();
    pd_nrf_uart_init();
    pd_nrf_uart_put('R');
    for (;;) {
        for (int i = 0; i < PENNDYN_DOF; ++i) q[i] = get_float();
        for (int i = 0; i < PENNDYN_DOF; ++i) qd[i] = get_float();
        for (int i = 0; i < PENNDYN_DOF; ++i) qdd[i] = get_float();
        pd_pil_start();
        penndyn_torque(q, qd, qdd, tau);
        pd_pil_stop();
        for (int i = 0; i < PENNDYN_DOF; ++i) {
            union { float f; uint32_t u; } v = {tau[i]};
            for (int k = 0; k < 4; ++k) pd_nrf_uart_put((uint8_t)(v.u >> (8 * k)));
        }
    }
}

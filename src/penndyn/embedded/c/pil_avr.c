/* penndyn's processor-in-the-loop firmware for the ATmega2560, run by penndyn's simavr
 * runner (simavr_pil.c), which shares memory with it: the runner writes the state into
 * pd_pil_io (3 n float32: q, qd, qdd) and clears pd_pil_mark; the firmware sets the mark
 * to 2 just before the torque and to 3 just after it (the runner reads the cycle counter
 * at these two stores), leaves tau after the state, and sets 1 when it waits again. */
#include <stdint.h>
#include "penndyn_model.h"

volatile uint8_t pd_pil_mark;
float pd_pil_io[4 * PENNDYN_DOF];

int main(void) {
    for (;;) {
        pd_pil_mark = 1;
        while (pd_pil_mark == 1) {}
        pd_pil_mark = 2;
        penndyn_torque(pd_pil_io, pd_pil_io + PENNDYN_DOF, pd_pil_io + 2 * PENNDYN_DOF,
                       pd_pil_io + 3 * PENNDYN_DOF);
        pd_pil_mark = 3;
    }
}

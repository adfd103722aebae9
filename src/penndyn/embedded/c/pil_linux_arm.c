/* penndyn's processor-in-the-loop program for the Raspberry Pi Zero's ARM1176, run in
 * qemu-arm (Linux user mode, no libc): read one state from fd 0 (3 n little-endian
 * float32: q, qd, qdd), compute the torque between the two markers the QEMU plugin
 * times, write n float32 (tau) to fd 1; exit 0 at the end of the input. */
#include <stdint.h>
#include "penndyn_model.h"
#include "pil_markers.h"

static long pd_syscall(long number, long a, long b, long c) {
    register long r0 __asm__("r0") = a;
    register long r1 __asm__("r1") = b;
    register long r2 __asm__("r2") = c;
    register long r7 __asm__("r7") = number;
    __asm__ volatile("svc #0" : "+r"(r0) : "r"(r1), "r"(r2), "r"(r7) : "memory");
    return r0;
}

static void pd_exit(int status) {
    pd_syscall(1, status, 0, 0);
    for (;;) {}
}

static float io[4 * PENNDYN_DOF]; /* q, qd, qdd, tau */

void _start(void) {
    char *in = (char *)io;
    for (;;) {
        long got = 0, want = (long)(3 * PENNDYN_DOF * sizeof(float));
        while (got < want) {
            long r = pd_syscall(3, 0, (long)(in + got), want - got); /* read */
            if (r <= 0) pd_exit(r == 0 && got == 0 ? 0 : 1);
            got += r;
        }
        pd_pil_start();
        penndyn_torque(io, io + PENNDYN_DOF, io + 2 * PENNDYN_DOF, io + 3 * PENNDYN_DOF);
        pd_pil_stop();
        const char *out = (const char *)(io + 3 * PENNDYN_DOF);
        long sent = 0, size = (long)(PENNDYN_DOF * sizeof(float));
        while (sent < size) {
            long r = pd_syscall(4, 1, (long)(out + sent), size - sent); /* write */
            if (r <= 0) pd_exit(1);
            sent += r;
        }
    }
}

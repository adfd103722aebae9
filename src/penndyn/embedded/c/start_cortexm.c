/* Cortex-M start-up for QEMU: vector table, .data/.bss set-up, FPU on, semihosting exit. */
#include "cortexm_start.h"
int pd_bench(void);
extern char pd_hex[];

static void pd_print(const char *text) {
    /* semihosting SYS_WRITE0 (0x04): a NUL-terminated string to the host's console */
    __asm__ volatile("movs r0, #0x04\n\tmov r1, %0\n\tbkpt 0xab" :: "r"(text) : "r0", "r1",
                     "memory");
}

static void pd_exit(void) {
    /* semihosting SYS_EXIT (0x18) with ADP_Stopped_ApplicationExit (0x20026) */
    __asm__ volatile("movs r0, #0x18\n\tldr r1, =0x20026\n\tbkpt 0xab" ::: "r0", "r1");
    for (;;) {}
}

void pd_reset(void) {
    pd_start_memory();
    pd_bench();
    pd_print(pd_hex);
    pd_exit();
}

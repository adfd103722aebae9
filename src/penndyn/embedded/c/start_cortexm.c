/* Cortex-M start-up for QEMU: vector table, .data/.bss set-up, FPU on, semihosting exit. */
#include <stdint.h>
extern uint32_t _sidata, _sdata, _edata, _sbss, _ebss, _estack;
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
    uint32_t *src = &_sidata, *dst = &_sdata;
    while (dst < &_edata) *dst++ = *src++;
    for (dst = &_sbss; dst < &_ebss;) *dst++ = 0;
#if defined(__ARM_FP)
    *(volatile uint32_t *)0xE000ED88u |= 0xFu << 20; /* CPACR: CP10, CP11 full access */
    __asm__ volatile("dsb\n\tisb");
#endif
    pd_bench();
    pd_print(pd_hex);
    pd_exit();
}

static void pd_fault(void) { for (;;) {} }

__attribute__((section(".vectors"), used))
const void *pd_vectors[16] = {
    &_estack, (void *)pd_reset, (void *)pd_fault, (void *)pd_fault, (void *)pd_fault,
    (void *)pd_fault, (void *)pd_fault, 0, 0, 0, 0, (void *)pd_fault, (void *)pd_fault, 0,
    (void *)pd_fault, (void *)pd_fault,
};

/* Cortex-M start-up shared by penndyn's firmware: .data/.bss set-up, FPU on, and the
 * vector table. The including file defines void pd_reset(void), which calls
 * pd_start_memory() first. Include it in one translation unit only. */
#ifndef PENNDYN_CORTEXM_START_H
#define PENNDYN_CORTEXM_START_H
#include <stdint.h>
extern uint32_t _sidata, _sdata, _edata, _sbss, _ebss, _estack;
void pd_reset(void);

static void pd_start_memory(void) {
    uint32_t *src = &_sidata, *dst = &_sdata;
    while (dst < &_edata) *dst++ = *src++;
    for (dst = &_sbss; dst < &_ebss;) *dst++ = 0;
#if defined(__ARM_FP)
    *(volatile uint32_t *)0xE000ED88u |= 0xFu << 20; /* CPACR: CP10, CP11 full access */
    __asm__ volatile("dsb\n\tisb");
#endif
}

static void pd_fault(void) { for (;;) {} }

__attribute__((section(".vectors"), used))
const void *pd_vectors[16] = {
    &_estack, (void *)pd_reset, (void *)pd_fault, (void *)pd_fault, (void *)pd_fault,
    (void *)pd_fault, (void *)pd_fault, 0, 0, 0, 0, (void *)pd_fault, (void *)pd_fault, 0,
    (void *)pd_fault, (void *)pd_fault,
};
#endif

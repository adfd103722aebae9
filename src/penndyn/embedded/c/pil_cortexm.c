/* penndyn's processor-in-the-loop firmware for the STM32F4 (QEMU netduinoplus2).
 *
 * Loop: read one state over USART1 (3 n little-endian float32: q, qd, qdd), compute the
 * torque, send n float32 (tau) and one uint32: the SysTick ticks the torque took
 * (24-bit down-counter on the CPU clock; under QEMU's -icount each instruction is a
 * fixed slice of virtual time, so the ticks count instructions). It sends 'R' once the
 * receiver is on. */
#include <stdint.h>
#include "penndyn_model.h"

#define REG(a) (*(volatile uint32_t *)(a))
#define RCC_AHB1ENR REG(0x40023830u)
#define RCC_APB2ENR REG(0x40023844u)
#define GPIOA_MODER REG(0x40020000u)
#define GPIOA_AFRH REG(0x40020024u)
#define USART1_SR REG(0x40011000u)
#define USART1_DR REG(0x40011004u)
#define USART1_BRR REG(0x40011008u)
#define USART1_CR1 REG(0x4001100Cu)
#define SYST_CSR REG(0xE000E010u)
#define SYST_RVR REG(0xE000E014u)
#define SYST_CVR REG(0xE000E018u)

extern uint32_t _sidata, _sdata, _edata, _sbss, _ebss, _estack;

static uint8_t get(void) {
    while (!(USART1_SR & (1u << 5))) {} /* RXNE */
    return (uint8_t)USART1_DR;
}

static void put(uint8_t c) {
    while (!(USART1_SR & (1u << 7))) {} /* TXE */
    USART1_DR = c;
}

static float get_float(void) {
    union { uint32_t u; float f; } v = {0};
    for (int i = 0; i < 4; ++i) v.u |= (uint32_t)get() << (8 * i);
    return v.f;
}

static void put_word(uint32_t u) {
    for (int i = 0; i < 4; ++i) put((uint8_t)(u >> (8 * i)));
}

static float q[PENNDYN_DOF], qd[PENNDYN_DOF], qdd[PENNDYN_DOF], tau[PENNDYN_DOF];

static void pd_pil(void) {
    RCC_AHB1ENR |= 1u << 0;
    RCC_APB2ENR |= 1u << 4;
    GPIOA_MODER = (GPIOA_MODER & ~(0xFu << 18)) | (0xAu << 18); /* PA9, PA10: AF */
    GPIOA_AFRH = (GPIOA_AFRH & ~0xFF0u) | 0x770u;              /* AF7: USART1 */
    USART1_BRR = 0x8Bu;
    USART1_CR1 = (1u << 13) | (1u << 3) | (1u << 2);            /* UE, TE, RE */
    SYST_RVR = 0xFFFFFFu;
    SYST_CVR = 0;
    SYST_CSR = 5u; /* enabled, CPU clock */
    put('R'); /* ready: QEMU drops what arrives before the receiver is enabled */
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
    uint32_t *src = &_sidata, *dst = &_sdata;
    while (dst < &_edata) *dst++ = *src++;
    for (dst = &_sbss; dst < &_ebss;) *dst++ = 0;
    *(volatile uint32_t *)0xE000ED88u |= 0xFu << 20; /* CPACR: CP10, CP11 full access */
    __asm__ volatile("dsb\n\tisb");
    pd_pil();
}

static void pd_fault(void) { for (;;) {} }

__attribute__((section(".vectors"), used))
const void *pd_vectors[16] = {
    &_estack, (void *)pd_reset, (void *)pd_fault, (void *)pd_fault, (void *)pd_fault,
    (void *)pd_fault, (void *)pd_fault, 0, 0, 0, 0, (void *)pd_fault, (void *)pd_fault, 0,
    (void *)pd_fault, (void *)pd_fault,
};

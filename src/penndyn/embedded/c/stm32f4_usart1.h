/* USART1 of the STM32F4 (PA9 TX, PA10 RX, AF7) at 115200 baud from the reset clock
 * (HSI 16 MHz), polled; QEMU's netduinoplus2 connects it to -serial. */
#ifndef PENNDYN_STM32F4_USART1_H
#define PENNDYN_STM32F4_USART1_H
#include <stdint.h>
#define PD_REG(a) (*(volatile uint32_t *)(a))
#define PD_RCC_AHB1ENR PD_REG(0x40023830u)
#define PD_RCC_APB2ENR PD_REG(0x40023844u)
#define PD_GPIOA_MODER PD_REG(0x40020000u)
#define PD_GPIOA_AFRH PD_REG(0x40020024u)
#define PD_USART1_SR PD_REG(0x40011000u)
#define PD_USART1_DR PD_REG(0x40011004u)
#define PD_USART1_BRR PD_REG(0x40011008u)
#define PD_USART1_CR1 PD_REG(0x4001100Cu)

static void pd_usart1_init(void) {
    PD_RCC_AHB1ENR |= 1u << 0;                                        /* GPIOA */
    PD_RCC_APB2ENR |= 1u << 4;                                        /* USART1 */
    PD_GPIOA_MODER = (PD_GPIOA_MODER & ~(0xFu << 18)) | (0xAu << 18); /* PA9, PA10: AF */
    PD_GPIOA_AFRH = (PD_GPIOA_AFRH & ~0xFF0u) | 0x770u;               /* AF7: USART1 */
    PD_USART1_BRR = 0x8Bu;                                            /* 16 MHz / 115200 */
    PD_USART1_CR1 = (1u << 13) | (1u << 3) | (1u << 2);               /* UE, TE, RE */
}

static void pd_usart1_put(uint8_t c) {
    while (!(PD_USART1_SR & (1u << 7))) {} /* TXE */
    PD_USART1_DR = c;
}

static uint8_t pd_usart1_get(void) {
    while (!(PD_USART1_SR & (1u << 5))) {} /* RXNE */
    return (uint8_t)PD_USART1_DR;
}
#endif

/* The UART of the nRF51 (QEMU's micro:bit connects it to -serial), polled. */
#ifndef PENNDYN_NRF51_UART_H
#define PENNDYN_NRF51_UART_H
#include <stdint.h>
#define PD_NRF_REG(o) (*(volatile uint32_t *)(0x40002000u + (o)))
#define PD_NRF_STARTRX PD_NRF_REG(0x000u)
#define PD_NRF_STARTTX PD_NRF_REG(0x008u)
#define PD_NRF_RXDRDY PD_NRF_REG(0x108u)
#define PD_NRF_TXDRDY PD_NRF_REG(0x11Cu)
#define PD_NRF_ENABLE PD_NRF_REG(0x500u)
#define PD_NRF_RXD PD_NRF_REG(0x518u)
#define PD_NRF_TXD PD_NRF_REG(0x51Cu)

static void pd_nrf_uart_init(void) {
    PD_NRF_ENABLE = 4u; /* UART on */
    PD_NRF_STARTTX = 1u;
    PD_NRF_STARTRX = 1u;
}

static void pd_nrf_uart_put(uint8_t c) {
    PD_NRF_TXDRDY = 0u;
    PD_NRF_TXD = c;
    while (!PD_NRF_TXDRDY) {}
}

static uint8_t pd_nrf_uart_get(void) {
    while (!PD_NRF_RXDRDY) {}
    PD_NRF_RXDRDY = 0u; /* cleared before the read: the read raises it again if more wait */
    return (uint8_t)PD_NRF_RXD;
}
#endif

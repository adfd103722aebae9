/* penndyn's simavr runner: run an AVR firmware to its final sleep and print the cycles.
 * The firmware ends with cli; sleep, which simavr reports as cpu_Done. */
#include <stdio.h>
#include <stdlib.h>
#include <simavr/sim_avr.h>
#include <simavr/sim_elf.h>

int main(int argc, char **argv) {
    if (argc != 6) {
        fprintf(stderr, "usage: %s MCU HZ FIRMWARE.elf RESULT_ADDRESS RESULT_BYTES\n", argv[0]);
        return 2;
    }
    elf_firmware_t fw = {0};
    if (elf_read_firmware(argv[3], &fw) != 0) { fprintf(stderr, "cannot read %s\n", argv[3]); return 2; }
    avr_t *avr = avr_make_mcu_by_name(argv[1]);
    if (!avr) { fprintf(stderr, "unknown MCU %s\n", argv[1]); return 2; }
    avr_init(avr);
    fw.frequency = (uint32_t)atol(argv[2]);
    avr_load_firmware(avr, &fw);
    avr->log = 0;
    int state = cpu_Running;
    while (state != cpu_Done && state != cpu_Crashed) state = avr_run(avr);
    if (state == cpu_Crashed) { fprintf(stderr, "firmware crashed at pc 0x%x\n", avr->pc); return 3; }
    printf("%llu\n", (unsigned long long)avr->cycle);
    unsigned long address = strtoul(argv[4], 0, 0), size = strtoul(argv[5], 0, 0);
    for (unsigned long i = 0; i < size; ++i) printf("%02x", avr->data[address + i]);
    printf("\n");
    return 0;
}

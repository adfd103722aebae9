/* penndyn's simavr runner for processor-in-the-loop control (see pil_avr.c).
 *
 * usage: penndyn-simavr-pil MCU HZ FIRMWARE.elf MARK_ADDRESS IO_ADDRESS DOF
 * Reads frames of 3 DOF float32 from stdin; for each, writes it into the firmware's
 * memory, runs the firmware through one torque and writes DOF float32 (tau) and one
 * uint64 (the cycles from the store that marks the start to the one that marks the end,
 * exact: simavr counts AVR cycles) to stdout. Exits 0 at the end of the input. simavr's
 * own messages ("Loaded ...") go to stderr, so that stdout carries frames only. */
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>
#include <simavr/sim_avr.h>
#include <simavr/sim_elf.h>

static avr_t *avr;
static unsigned long mark;

static int run_until(uint8_t value) {
    while (avr->data[mark] != value) {
        int state = avr_run(avr);
        if (state == cpu_Done || state == cpu_Crashed) {
            fprintf(stderr, "firmware stopped at pc 0x%x\n", avr->pc);
            return 0;
        }
    }
    return 1;
}

int main(int argc, char **argv) {
    if (argc != 7) {
        fprintf(stderr, "usage: %s MCU HZ FIRMWARE.elf MARK_ADDRESS IO_ADDRESS DOF\n", argv[0]);
        return 2;
    }
    FILE *out = fdopen(dup(1), "wb");
    if (!out || dup2(2, 1) < 0) { fprintf(stderr, "cannot set up stdout\n"); return 2; }
    elf_firmware_t fw = {0};
    if (elf_read_firmware(argv[3], &fw) != 0) { fprintf(stderr, "cannot read %s\n", argv[3]); return 2; }
    avr = avr_make_mcu_by_name(argv[1]);
    if (!avr) { fprintf(stderr, "unknown MCU %s\n", argv[1]); return 2; }
    avr_init(avr);
    fw.frequency = (uint32_t)atol(argv[2]);
    avr_load_firmware(avr, &fw);
    avr->log = 0;
    mark = strtoul(argv[4], 0, 0);
    unsigned long io = strtoul(argv[5], 0, 0);
    size_t dof = strtoul(argv[6], 0, 0), in_bytes = 12 * dof, out_bytes = 4 * dof;
    uint8_t frame[12 * 64];
    if (dof < 1 || dof > 64) { fprintf(stderr, "bad DOF\n"); return 2; }
    if (!run_until(1)) return 3;
    while (fread(frame, 1, in_bytes, stdin) == in_bytes) {
        memcpy(avr->data + io, frame, in_bytes);
        avr->data[mark] = 0;
        if (!run_until(2)) return 3;
        uint64_t start = avr->cycle;
        if (!run_until(3)) return 3;
        uint64_t cycles = avr->cycle - start;
        fwrite(avr->data + io + in_bytes, 1, out_bytes, out);
        fwrite(&cycles, sizeof cycles, 1, out);
        fflush(out);
        if (!run_until(1)) return 3;
    }
    return 0;
}

/* AVR: avr-libc's start-up runs main; the final cli; sleep ends the simavr run. */
int pd_bench(void);
int main(void) {
    pd_bench();
    __asm__ volatile("cli\n\tsleep");
    for (;;) {}
}

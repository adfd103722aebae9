/* ARM Linux user-mode start-up for qemu-arm (the Raspberry Pi Zero's ARM1176): the
 * loader sets the stack and zeroes .bss; _start runs the harness and calls exit(0). */
int pd_bench(void);
extern char pd_hex[];
void _start(void) {
    pd_bench();
    int n = 0;
    while (pd_hex[n]) ++n;
    register int r0 __asm__("r0") = 1;        /* write(1, pd_hex, n) */
    register const char *r1 __asm__("r1") = pd_hex;
    register int r2 __asm__("r2") = n;
    register int r7 __asm__("r7") = 4;
    __asm__ volatile("svc #0" : "+r"(r0) : "r"(r1), "r"(r2), "r"(r7) : "memory");
    __asm__ volatile("mov r0, #0\n\tmov r7, #1\n\tsvc #0" ::: "r0", "r7");
    for (;;) {}
}

/* ARM Linux user-mode start-up for qemu-arm (the Raspberry Pi Zero's ARM1176): the
 * loader sets the stack and zeroes .bss; _start runs the harness and calls exit(0). */
int pd_bench(void);
void _start(void) {
    pd_bench();
    __asm__ volatile("mov r0, #0\n\tmov r7, #1\n\tsvc #0" ::: "r0", "r7");
    for (;;) {}
}

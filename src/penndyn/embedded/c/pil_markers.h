/* Two empty functions that bracket each torque call of the processor-in-the-loop
 * firmware; penndyn's QEMU plugin counts the instructions executed from the first to the
 * second (its step mode), so the count includes the call and nothing of the channel. */
#ifndef PENNDYN_PIL_MARKERS_H
#define PENNDYN_PIL_MARKERS_H
__attribute__((noinline, used)) void pd_pil_start(void) { __asm__ volatile("" ::: "memory"); }
__attribute__((noinline, used)) void pd_pil_stop(void) { __asm__ volatile("" ::: "memory"); }
#endif

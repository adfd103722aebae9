/* penndyn's QEMU TCG plugin: how many times each guest instruction executed.
 *
 * Built against the installed QEMU's qemu-plugin.h (API version 1, QEMU 7.2). At exit it
 * writes one line per executed instruction address: "<count>\t<hex address>\t<disassembly>" to the
 * file given as outfile=PATH. Counting is inline (an add per executed instruction), so
 * counts are exact; QEMU models no timing, so these are instruction counts, not cycles.
 *
 * Step mode (start=ADDR,stop=ADDR,steps=PATH): one total counter instead, and at each
 * execution of the instruction at ``stop`` one line "<instructions since start>\n" is
 * written (and flushed) to PATH: the processor-in-the-loop runs time every call this way.
 */
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <qemu-plugin.h>

QEMU_PLUGIN_EXPORT int qemu_plugin_version = QEMU_PLUGIN_VERSION;

#define SLOTS (1u << 18)
typedef struct { uint64_t vaddr; uint64_t count; char *disas; int used; } slot_t;
static slot_t *slots;
static char outfile[4096] = "insn_counts.tsv";
static uint64_t total, start_vaddr = 1, stop_vaddr = 1, at_start;
static FILE *steps;

static void on_start(unsigned int vcpu, void *data) { at_start = total; }

static void on_stop(unsigned int vcpu, void *data) {
    fprintf(steps, "%llu\n", (unsigned long long)(total - at_start));
    fflush(steps);
}

static void on_translate_steps(qemu_plugin_id_t id, struct qemu_plugin_tb *tb) {
    size_t n = qemu_plugin_tb_n_insns(tb);
    for (size_t i = 0; i < n; ++i) {
        struct qemu_plugin_insn *insn = qemu_plugin_tb_get_insn(tb, i);
        uint64_t vaddr = qemu_plugin_insn_vaddr(insn);
        qemu_plugin_register_vcpu_insn_exec_inline(insn, QEMU_PLUGIN_INLINE_ADD_U64,
                                                   &total, 1);
        if (vaddr == start_vaddr)
            qemu_plugin_register_vcpu_insn_exec_cb(insn, on_start, QEMU_PLUGIN_CB_NO_REGS,
                                                   NULL);
        if (vaddr == stop_vaddr)
            qemu_plugin_register_vcpu_insn_exec_cb(insn, on_stop, QEMU_PLUGIN_CB_NO_REGS,
                                                   NULL);
    }
}

static slot_t *lookup(uint64_t vaddr) {
    uint64_t h = (vaddr * 0x9E3779B97F4A7C15ull) >> 46;
    for (uint32_t probe = 0; probe < SLOTS; ++probe) {
        slot_t *s = &slots[(h + probe) & (SLOTS - 1)];
        if (!s->used || s->vaddr == vaddr) return s;
    }
    return NULL;
}

static void on_translate(qemu_plugin_id_t id, struct qemu_plugin_tb *tb) {
    size_t n = qemu_plugin_tb_n_insns(tb);
    for (size_t i = 0; i < n; ++i) {
        struct qemu_plugin_insn *insn = qemu_plugin_tb_get_insn(tb, i);
        slot_t *s = lookup(qemu_plugin_insn_vaddr(insn));
        if (!s) continue;
        if (!s->used) {
            s->used = 1;
            s->vaddr = qemu_plugin_insn_vaddr(insn);
            s->disas = qemu_plugin_insn_disas(insn);
        }
        qemu_plugin_register_vcpu_insn_exec_inline(insn, QEMU_PLUGIN_INLINE_ADD_U64,
                                                   &s->count, 1);
    }
}

static void on_plugin_exit(qemu_plugin_id_t id, void *p) {
    FILE *f = fopen(outfile, "w");
    if (!f) return;
    for (uint32_t i = 0; i < SLOTS; ++i)
        if (slots[i].used && slots[i].count)
            fprintf(f, "%llu\t%llx\t%s\n", (unsigned long long)slots[i].count,
                    (unsigned long long)slots[i].vaddr,
                    slots[i].disas ? slots[i].disas : "?");
    fclose(f);
}

QEMU_PLUGIN_EXPORT int qemu_plugin_install(qemu_plugin_id_t id, const qemu_info_t *info,
                                           int argc, char **argv) {
    const char *steps_path = NULL;
    for (int i = 0; i < argc; ++i) {
        if (strncmp(argv[i], "outfile=", 8) == 0) strncpy(outfile, argv[i] + 8, sizeof outfile - 1);
        if (strncmp(argv[i], "start=", 6) == 0) start_vaddr = strtoull(argv[i] + 6, NULL, 0);
        if (strncmp(argv[i], "stop=", 5) == 0) stop_vaddr = strtoull(argv[i] + 5, NULL, 0);
        if (strncmp(argv[i], "steps=", 6) == 0) steps_path = argv[i] + 6;
    }
    if (steps_path) {
        steps = fopen(steps_path, "w");
        if (!steps) return -1;
        qemu_plugin_register_vcpu_tb_trans_cb(id, on_translate_steps);
        return 0;
    }
    slots = calloc(SLOTS, sizeof *slots);
    if (!slots) return -1;
    qemu_plugin_register_vcpu_tb_trans_cb(id, on_translate);
    qemu_plugin_register_atexit_cb(id, on_plugin_exit, NULL);
    return 0;
}

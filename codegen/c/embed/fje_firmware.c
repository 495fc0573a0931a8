/* A test firmware for the controller step (fracjoint embed): boots like a Cortex-M4F part
 * (vector table, .data copied from flash, .bss zeroed, FPU enabled), then runs fje_step over
 * a tape of recorded inputs and writes the outputs beside them. The tape stands for the
 * sensors and actuators: it lives in an external memory region (FJE_TAPE), outside the
 * firmware's flash and RAM. Tape: the sample count (uint32 at FJE_TAPE), the inputs
 * (FJE_NIN reals per sample, from FJE_TAPE + 16) and the outputs (FJE_NOUT reals per
 * sample, from FJE_TAPE_OUT). fje_halt marks the end of the run for the emulator.
 */
#include <stdint.h>

#include "fje.h"

#define FJE_TAPE 0x60000000u
#define FJE_TAPE_OUT 0x68000000u
#define FJE_CPACR (*(volatile uint32_t *)0xE000ED88u)

extern uint32_t _sidata, _sdata, _edata, _sbss, _ebss, _estack;

void fje_reset(void);
void fje_fault(void);
void fje_halt(void);
int main(void);

/* Initial stack pointer, reset and the fault handlers of the core. */
__attribute__((section(".vectors"), used)) void (*const fje_vectors[16])(void) = {
    (void (*)(void))&_estack, fje_reset, fje_fault, fje_fault, fje_fault, fje_fault,
    fje_fault, 0, 0, 0, 0, fje_fault, fje_fault, 0, fje_fault, fje_fault};

static fje_state fje_controller;

__attribute__((noinline)) void fje_halt(void)
{
    for (;;) {
    }
}

__attribute__((noinline)) void fje_fault(void)
{
    for (;;) {
    }
}

int main(void)
{
    const volatile uint32_t *count = (const volatile uint32_t *)FJE_TAPE;
    const fj_real *in = (const fj_real *)(FJE_TAPE + 16u);
    fj_real *out = (fj_real *)FJE_TAPE_OUT;
    uint32_t k, n = *count;
    fje_init(&fje_controller, in);
    for (k = 0; k < n; ++k) {
        if (fje_step(&fje_controller, in + k * FJE_NIN, out + k * FJE_NOUT)) break;
    }
    fje_halt();
    return 0;
}

void fje_reset(void)
{
    uint32_t *src = &_sidata, *dst;
    for (dst = &_sdata; dst < &_edata;) *dst++ = *src++;
    for (dst = &_sbss; dst < &_ebss;) *dst++ = 0;
    FJE_CPACR |= 0xFu << 20;  /* CP10 and CP11: full access to the FPU */
    __asm__ volatile("dsb\n\tisb" ::: "memory");
    main();
    fje_halt();
}

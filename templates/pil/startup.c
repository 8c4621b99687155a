/*
 * startup.c -- start-up code of the tiltgen processor-in-the-loop image (Cortex-M, bare metal).
 *
 * The reset handler enables the FPU (when the image is built for one), copies .data from flash,
 * zeroes .bss and paints the stack with PIL_STACK_PAINT, then calls main. pil_stack_high_water()
 * gives the deepest stack use since reset: the bytes below the top of the stack whose paint has
 * been overwritten. pil_exit() ends the emulation through semihosting (QEMU exits with 0 for a
 * normal exit, 1 otherwise); a fault ends it as a failure.
 */
#include <stdint.h>

#define PIL_STACK_PAINT 0x5AA5C33Cu
#define SCB_CPACR (*(volatile uint32_t *)0xE000ED88u)
#define SEMIHOSTING_SYS_EXIT 0x18u
#define ADP_STOPPED_APPLICATION_EXIT 0x20026u
#define ADP_STOPPED_INTERNAL_ERROR 0x20024u

/* Defined by the linker script. */
extern uint32_t __data_load[], __data_start[], __data_end[], __bss_start[], __bss_end[];
extern uint32_t __stack_bottom[], __stack_top[];

int main(void);
void pil_reset(void);
void pil_fault(void);
void pil_exit(int failed);
uint32_t pil_stack_high_water(void);

void pil_exit(int failed)
{
    register uint32_t op __asm__("r0") = SEMIHOSTING_SYS_EXIT;
    register uint32_t reason __asm__("r1") =
        failed ? ADP_STOPPED_INTERNAL_ERROR : ADP_STOPPED_APPLICATION_EXIT;
    __asm__ volatile("bkpt 0xab" : : "r"(op), "r"(reason) : "memory");
    for (;;) {
    }
}

void pil_fault(void)
{
    pil_exit(1);
}

void pil_reset(void)
{
#if defined(__ARM_FP)
    SCB_CPACR |= 0xFu << 20; /* CP10 and CP11: full access */
    __asm__ volatile("dsb\n\tisb" : : : "memory");
#endif
    const uint32_t *from = __data_load;
    for (uint32_t *to = __data_start; to < __data_end; ++to) {
        *to = *from++;
    }
    for (uint32_t *to = __bss_start; to < __bss_end; ++to) {
        *to = 0u;
    }
    uint32_t *sp;
    __asm__ volatile("mov %0, sp" : "=r"(sp));
    for (uint32_t *to = __stack_bottom; to < sp - 16; ++to) { /* below this frame */
        *to = PIL_STACK_PAINT;
    }
    (void)main();
    pil_exit(1);
}

uint32_t pil_stack_high_water(void)
{
    const uint32_t *p = __stack_bottom;
    while (p < __stack_top && *p == PIL_STACK_PAINT) {
        ++p;
    }
    return (uint32_t)((uintptr_t)__stack_top - (uintptr_t)p);
}

/* The initial stack pointer, reset, NMI, and the faults (hard, memory management, bus, usage). */
__attribute__((section(".vectors"), used)) static void (*const pil_vectors[7])(void) = {
    (void (*)(void))(uintptr_t)__stack_top, pil_reset, pil_fault, pil_fault,
    pil_fault, pil_fault, pil_fault,
};

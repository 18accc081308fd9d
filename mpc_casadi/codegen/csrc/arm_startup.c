/* Minimal Cortex-M4 startup for QEMU mps2-an386 (fixed source): vector table, reset handler that
 * enables the FPU (CPACR CP10/CP11 full access), copies .data, clears .bss, sets up semihosting
 * and calls main, then exit() (semihosting SYS_EXIT ends QEMU). */
#include <stdlib.h>

extern unsigned long _sidata, _sdata, _edata, _sbss, _ebss, _estack;
extern int main(void);
extern void initialise_monitor_handles(void);
extern void __libc_init_array(void);

void Reset_Handler(void);
void Default_Handler(void);
void _init(void);
void _fini(void);

/* -nostartfiles drops crti/crtn: empty _init/_fini for newlib's init/fini arrays. */
void _init(void)
{
}

void _fini(void)
{
}

void Default_Handler(void)
{
    exit(99);
}

typedef void (*vector_fn)(void);

__attribute__((section(".isr_vector"), used)) const vector_fn mpcg_vectors[16] = {
    (vector_fn)(unsigned long)&_estack, Reset_Handler, Default_Handler, Default_Handler,
    Default_Handler, Default_Handler, Default_Handler, 0, 0, 0, 0, Default_Handler,
    Default_Handler, 0, Default_Handler, Default_Handler,
};

void Reset_Handler(void)
{
    volatile unsigned long* cpacr = (volatile unsigned long*)0xE000ED88UL;
    unsigned long *src, *dst;
    *cpacr |= (0xFUL << 20);
    __asm__ volatile("dsb\n\tisb" ::: "memory");
    for (src = &_sidata, dst = &_sdata; dst < &_edata;) {
        *dst++ = *src++;
    }
    for (dst = &_sbss; dst < &_ebss;) {
        *dst++ = 0;
    }
    initialise_monitor_handles();
    __libc_init_array();
    exit(main());
}

/* Linker script of the fracjoint embed test firmware (a Cortex-M4F part: flash at
 * 0x08000000, SRAM at 0x20000000). @FLASH@ and @RAM@ are filled in by fracjoint embed. */
MEMORY
{
    FLASH (rx) : ORIGIN = 0x08000000, LENGTH = @FLASH@
    RAM (rwx)  : ORIGIN = 0x20000000, LENGTH = @RAM@
}

ENTRY(fje_reset)

SECTIONS
{
    .vectors : { KEEP(*(.vectors)) } > FLASH
    .text : { *(.text .text.*) } > FLASH
    .rodata : { *(.rodata .rodata.*) } > FLASH
    .ARM.exidx : { *(.ARM.exidx .ARM.exidx.* .gnu.linkonce.armexidx.*) } > FLASH
    .data : ALIGN(8) { _sdata = .; *(.data .data.*) . = ALIGN(4); _edata = .; } > RAM AT > FLASH
    _sidata = LOADADDR(.data);
    .bss (NOLOAD) : ALIGN(8) { _sbss = .; *(.bss .bss.* COMMON) . = ALIGN(4); _ebss = .; } > RAM
    _estack = ORIGIN(RAM) + LENGTH(RAM);
}

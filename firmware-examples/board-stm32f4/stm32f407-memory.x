/* STM32F407xG (e.g. STM32F4DISCOVERY): 1 MiB flash, 128 KiB SRAM1+SRAM2.
 * (64 KiB CCM RAM at 0x10000000 is not used.) Installed as OUT_DIR/memory.x by build.rs (fw-build). */
MEMORY
{
  FLASH : ORIGIN = 0x08000000, LENGTH = 1024K
  RAM   : ORIGIN = 0x20000000, LENGTH = 128K
}

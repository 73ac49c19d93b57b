/* Memory map of QEMU's mps2-an385 and mps2-an386 (QEMU 7.2, hw/arm/mps2.c;
 * confirmed with `info mtree` in the QEMU monitor).
 * Installed as OUT_DIR/memory.x by each MPS2 crate's build.rs (fw-build).
 * Deliberately NOT named memory.x here: a memory.x in the linker's working
 * directory would silently take precedence over the OUT_DIR copy. */
MEMORY
{
  /* ZBT SSRAM1: code. RAM in QEMU (loaded by -kernel), "flash" for the linker. */
  FLASH : ORIGIN = 0x00000000, LENGTH = 4M
  /* ZBT SSRAM2&3: .data, .bss, stack (grows down from 0x20400000). */
  RAM   : ORIGIN = 0x20000000, LENGTH = 4M
}

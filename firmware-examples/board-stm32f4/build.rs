//! Installs the STM32F407xG memory map as the linker's memory.x (see fw-build).
fn main() {
    fw_build::install_memory_x("stm32f407-memory.x");
}

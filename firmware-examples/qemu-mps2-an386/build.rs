//! Installs the MPS2 memory map as the linker's memory.x (see fw-build).
fn main() {
    fw_build::install_memory_x("../mps2-memory.x");
}
